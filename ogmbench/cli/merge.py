"""``ogmbench merge``: the results files of a run's shards -> one results file."""
from __future__ import annotations

import sys
from pathlib import Path

import click

from ogmbench.cli._user_errors import user_errors


@click.command("merge")
@click.argument("shards", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), required=True,
              help="Results JSON of the whole run.")
def merge(shards, out):
    """Merge the results of every shard of one run (`ogmbench evaluate --shard I/N`): the same
    figures as one process would give."""
    from ogmbench.outputs import check_output
    from ogmbench.evaluation.shards import merge_shards

    with user_errors():
        check_output(out, "results", inputs=tuple(shards))
        merged = merge_shards(shards, command=sys.argv)
        merged.to_json(out)
    stats = merged.metrics.best_of_k.IS
    click.echo(f"{merged.label}: {len(shards)} shards, {merged.windows.count} windows of "
               f"{merged.windows.scenes} scenes; "
               + ", ".join(f"{k} {v.mean:.3f}" for k, v in stats.items()) + f" -> {out}")
