"""``ogmbench`` command group. Each sub-command lives in its own module and calls library code."""
from __future__ import annotations

import click

import ogmbench


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(ogmbench.__version__, prog_name="ogmbench")
def main() -> None:
    """LiDAR occupancy-grid-map prediction: build grids, train and evaluate forecasters."""


# Every sub-command: (module in ogmbench/cli/, click command object in it). One line each.
COMMANDS = (
    ("ogmbench.cli.simulate", "simulate"),
    ("ogmbench.cli.build_grids", "build_grids"),
    ("ogmbench.cli.build_grids", "info"),
    ("ogmbench.cli.visualize", "visualize"),
    ("ogmbench.cli.train", "train"),
    ("ogmbench.cli.evaluate", "evaluate"),
    ("ogmbench.cli.calibrate", "calibrate"),
    ("ogmbench.cli.merge", "merge"),
    ("ogmbench.cli.models", "models"),
    ("ogmbench.cli.leaderboard", "leaderboard"),
    ("ogmbench.cli.plot", "plot"),
    ("ogmbench.cli.demo", "demo"),
    ("ogmbench.cli.bench", "bench"),
    ("ogmbench.cli.selfcheck", "selfcheck"),
)


def _register() -> None:
    import importlib

    for module, attribute in COMMANDS:
        main.add_command(getattr(importlib.import_module(module), attribute))


_register()

if __name__ == "__main__":
    main()
