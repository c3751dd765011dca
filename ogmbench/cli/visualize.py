"""``ogmbench visualize``: a store's scene (OGM, camera, map) or a run's predictions."""
from __future__ import annotations

from pathlib import Path

import click

from ogmbench.cli._user_errors import user_errors


def _indices(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise click.BadParameter("use comma-separated integers, e.g. 0,10,42") from None


@click.command("visualize")
@click.argument("store", required=False, type=click.Path(path_type=Path))
@click.option("--scene", default=None, help="Scene of STORE to show.")
@click.option("--results", type=click.Path(path_type=Path), default=None,
              help="Results JSON: draw truth vs best and random samples of its windows.")
@click.option("--windows", default=None, callback=lambda c, p, v: _indices(v),
              help="Window indices of the run (comma-separated; default 3 spread over the run).")
@click.option("--frames", default=None, callback=lambda c, p, v: _indices(v),
              help="Scene frames to show (comma-separated; default all for GIF, 8 for PNG).")
@click.option("--seed", type=int, default=None,
              help="Seed for redrawn samples (default: the run's).")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="FILE.gif or FILE.png")
def visualize(store, scene, results, windows, frames, seed, out):
    """Show STORE --scene NAME, or --results RESULTS.json predictions, as a GIF or PNG."""
    from ogmbench.evaluation.figures import visualize_results, visualize_scene

    if (results is None) == (store is None):
        raise click.UsageError("give either STORE --scene NAME or --results RESULTS.json")
    if out.suffix.lower() not in (".gif", ".png"):
        raise click.UsageError(f"--out must end in .gif or .png, got {out}")
    with user_errors():
        if results is not None:
            path = visualize_results(results, out, windows=windows, seed=seed)
        else:
            if scene is None:
                raise click.UsageError("STORE needs --scene NAME")
            path = visualize_scene(store, scene, out, frames=frames)
    click.echo(f"figure: {path}")
