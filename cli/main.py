"""``ogmbench`` command group. Each sub-command lives in its own module and calls library code."""
from __future__ import annotations

import click

import ogmbench


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(ogmbench.__version__, prog_name="ogmbench")
def main() -> None:
    """LiDAR occupancy-grid-map prediction: build grids, train and evaluate forecasters."""


def _register() -> None:
    # Imported here, not at module top, so `ogmbench --help` stays fast and a broken optional
    # sub-command cannot take the whole CLI down with an import error.
    from cli.bench import bench
    from cli.build_grids import build_grids, info
    from cli.demo import demo
    from cli.selfcheck import selfcheck
    from cli.train import train

    main.add_command(bench)
    main.add_command(build_grids)
    main.add_command(demo)
    main.add_command(info)
    main.add_command(selfcheck)
    main.add_command(train)
    from cli.evaluate import evaluate; main.add_command(evaluate)  # noqa: E702
    from cli.models import models; main.add_command(models)  # noqa: E702
    from cli.leaderboard import leaderboard; main.add_command(leaderboard)  # noqa: E702
    from cli.plot import plot; main.add_command(plot)  # noqa: E702
    from cli.visualize import visualize; main.add_command(visualize)  # noqa: E702
    from cli.simulate import simulate; main.add_command(simulate)  # noqa: E702


_register()

if __name__ == "__main__":
    main()
