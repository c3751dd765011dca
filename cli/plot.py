"""``ogmbench plot``: IS against prediction horizon for several runs (PNG)."""
from __future__ import annotations

from pathlib import Path

import click

from cli._user_errors import user_errors


@click.command("plot")
@click.argument("results", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), default=Path("is_vs_horizon.png"),
              show_default=True)
@click.option("--selection", type=click.Choice(["best_of_k", "sample_mean"]),
              default="best_of_k", show_default=True)
@click.option("--title", default=None)
def plot(results, out, selection, title):
    """Plot mean IS per future frame of RESULTS files."""
    from ogmbench.figures import plot_is_vs_horizon

    with user_errors():
        path = plot_is_vs_horizon(results, out, selection=selection, title=title)
    click.echo(f"plot: {path}")
