"""``ogmbench leaderboard``: results JSONs -> leaderboard CSV and Markdown table."""
from __future__ import annotations

from pathlib import Path

import click

from ogmbench.cli._user_errors import user_errors


@click.command("leaderboard")
@click.argument("results", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), default=Path("leaderboard.csv"),
              show_default=True, help="CSV to write.")
@click.option("--markdown", type=click.Path(path_type=Path), default=None,
              help="Markdown table to write (default: the CSV path with .md).")
@click.option("--sort-by", default=None, help="Sort rows ascending by this column (e.g. IS_5->30).")
@click.option("--allow-mixed", is_flag=True,
              help="Tabulate runs of different protocols, windows or store builds (they are not "
                   "comparable; each difference is printed as a note). Never allows the same "
                   "run twice or two rows of one label.")
def leaderboard(results, out, markdown, sort_by, allow_mixed):
    """Gather RESULTS (from `ogmbench evaluate`) into the paper's table (one section per
    store when they come from several stores)."""
    from ogmbench.evaluation.leaderboard import write_leaderboard

    notes: list[str] = []
    with user_errors():
        csv_path, md_path = write_leaderboard(results, out, markdown, allow_mixed=allow_mixed,
                                              sort_by=sort_by, notes=notes.append)
    click.echo(md_path.read_text(), nl=False)
    for note in notes:
        click.echo(f"note: {note}", err=True)
    click.echo(f"leaderboard: {csv_path} and {md_path}")
