"""``ogmbench demo``: simulate, build, evaluate, leaderboard and figures in one folder."""
from __future__ import annotations

import time

import click

from ogmbench.cli._user_errors import user_errors


@click.command()
@click.option("--out", default="ogmbench-demo", show_default=True, type=click.Path(),
              help="Folder for everything the demo writes (replaced if it holds a demo).")
@click.option("--scenes", default=8, show_default=True, type=click.IntRange(min=2))
@click.option("--seconds", default=15.0, show_default=True, type=click.FloatRange(min=4.0))
@click.option("--seed", default=10, show_default=True, type=click.IntRange(min=0))
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=1))
@click.option("--checkpoints", default=None, type=click.Path(file_okay=False),
              help="Folder of <model>.safetensors checkpoints (used instead of the shipped ones).")
@click.option("--max-windows", default=None, type=click.IntRange(min=1),
              help="Evaluate only this many test windows per model.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def demo(out, scenes, seconds, seed, workers, checkpoints, max_windows, progress):
    """Run the whole main job on the built-in simulated world and print where it all is."""
    from ogmbench.demo import DemoConfig, run_demo

    start = time.perf_counter()
    with user_errors():
        result = run_demo(DemoConfig(out=out, scenes=scenes, seconds=seconds, seed=seed,
                                     workers=workers, checkpoints=checkpoints,
                                     max_windows=max_windows, progress=progress))
    click.echo("")
    click.echo(result.leaderboard_md.read_text())
    for note in result.notes:
        click.echo(f"note: {note}")
    click.echo(f"raw data (nuScenes format): {result.dataroot}")
    click.echo(f"grids: {result.store}")
    for path in result.results:
        click.echo(f"results: {path}")
    click.echo(f"leaderboard: {result.leaderboard_csv} and {result.leaderboard_md}")
    for path in result.figures:
        click.echo(f"figure: {path}")
    steps = ", ".join(f"{k} {v:.0f} s" for k, v in result.seconds.items())
    wall = time.perf_counter() - start
    click.echo(f"done in {wall:.0f} s ({steps})")
    click.echo(result.compile_line(wall))
