"""``ogmbench plot``: IS against prediction horizon for several runs (PNG)."""
from __future__ import annotations

from pathlib import Path

import click

from ogmbench.cli._user_errors import user_errors


@click.command("plot")
@click.argument("results", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), default=Path("is_vs_horizon.png"),
              show_default=True)
@click.option("--selection", type=click.Choice(["best_of_k", "sample_mean"]),
              default="best_of_k", show_default=True)
@click.option("--title", default=None)
@click.option("--metric", default="IS", show_default=True,
              help="IS, or an agent metric (moving_recall, recall_slow, recall_fast, "
                   "recall_static, agent_cell_recall, static_cell_recall)")
def plot(results, out, selection, title, metric):
    """Plot mean IS (or an agent metric) per future frame of RESULTS files."""
    from ogmbench.evaluation.figures import plot_agent_recall_vs_horizon, plot_is_vs_horizon

    with user_errors():
        if metric == "IS":
            path = plot_is_vs_horizon(results, out, selection=selection, title=title)
        else:
            path = plot_agent_recall_vs_horizon(results, out, selection=selection,
                                                metric=metric, title=title)
    click.echo(f"plot: {path}")
