"""``ogmbench calibrate``: the per-frame sharpness of a forecaster, chosen on val."""
from __future__ import annotations

from pathlib import Path

import click

from ogmbench.cli._user_errors import user_errors


@click.command("calibrate")
@click.option("--model", "model_name", required=True,
              help="Installed forecaster name (see `ogmbench models`).")
@click.option("--store", required=True, type=click.Path(path_type=Path),
              help="Store whose val split the choice is made on.")
@click.option("--out", required=True, type=click.Path(path_type=Path),
              help="The calibrated checkpoint (.safetensors) to write.")
@click.option("--checkpoint", type=click.Path(path_type=Path), default=None,
              help="Checkpoint to calibrate (default: the model's shipped one; none for a "
                   "model without weights).")
@click.option("--protocol", "protocol_name", type=click.Choice(["paper", "compensated"]),
              default=None, help="Calibrate under this protocol's frame set-up (default: the "
                                 "checkpoint's own; paper for a model without one).")
@click.option("--model-option", "model_options", multiple=True, metavar="KEY=VALUE",
              help="Constructor keyword of the model, repeatable (e.g. fill=edge for cv-warp); "
                   "written into the calibrated checkpoint.")
@click.option("--candidates", type=float, multiple=True,
              help="Sharpness values to try, repeatable (default 1 1.5 2 3 4 6 8); every "
                   "rising (start, end) line of them is tried too unless --constant.")
@click.option("--constant", is_flag=True, help="Only one sharpness for every frame.")
@click.option("--stride", type=click.IntRange(min=1), default=5, show_default=True,
              help="Frames between val window starts.")
@click.option("--samples", "-k", type=click.IntRange(min=1), default=10, show_default=True,
              help="Samples K (best-of-K, as the evaluator).")
def calibrate(model_name, store, out, checkpoint, protocol_name, model_options, candidates,
              constant, stride, samples):
    """Choose MODEL's per-frame sharpness on STORE's val split and write it into a checkpoint
    (the lowest val IS over the 30 future frames; test is never read)."""
    from ogmbench.evaluation.calibrate import (CANDIDATES, calibrate as run_calibration,
                                               schedule_candidates, setting)
    from ogmbench.cli.evaluate import parse_model_options
    from ogmbench.evaluation.protocol import EvalConfig

    values = tuple(candidates) or CANDIDATES
    if any(not v > 0 for v in values):
        raise click.BadParameter("must all be > 0", param_hint="--candidates")
    tried = list(values) if constant else schedule_candidates(values)
    with user_errors():
        record = run_calibration(model_name, store, out, checkpoint=checkpoint,
                                 protocol=protocol_name, candidates=tried,
                                 model_config=parse_model_options(model_options) or None,
                                 config=EvalConfig(split="val", stride=stride, samples=samples,
                                                   agent_metrics=False))
    key = record["criterion"]
    for row in record["sweep"]:
        mark = "  <- chosen" if setting(row) == record["chosen"] else ""
        click.echo(f"sharpness {setting(row)}: {key} {row[key]:.3f}, Acc {row['Acc']:.3f}{mark}")
    click.echo(f"{model_name} ({record['protocol']} protocol): sharpness {record['chosen']} "
               f"chosen on {record['sweep'][0]['windows']} val windows -> {out}")
