"""Score every installed forecaster, under each protocol it ships, and the reference rows, on one
store's split, one row at a time, and tabulate.

``python scripts/leaderboard_run.py --store S --out DIR [--stride 5] [--samples 10]
[--checkpoints CKPT_DIR] [--model NAME ...] [--references] [--calibrate-on VAL_STORE]
[--references-dir DIR] [--resume]``

Rows (:func:`plan_rows`), all on the same windows (the split's windows at ``--stride``), each
through ``ogmbench.evaluation.evaluate.evaluate_model``:

- every installed model with its default weights: ``CKPT_DIR/<model>.safetensors`` if given,
  else the checkpoint shipped with it (a learned model with neither is refused by the evaluator
  and listed as skipped), and one more row per other protocol it ships a checkpoint of
  (``simvp (paper)``);
- with ``--references``, the rows that isolate what is learned, under the compensated protocol
  the models use: ``last-frame (compensated)`` (the last grid moved at the ten ego speeds),
  ``cv-warp-edge`` (the same at the extrapolated speed alone), ``copy-last`` (LOPR's own
  autoencoder with a predictor that copies the last latent, ``scripts/copy_last.py``), each also
  ``... calibrated``: its sharpness chosen by ``ogmbench calibrate`` on the val split of
  ``--calibrate-on`` (default: ``--store``). The calibrated checkpoints go to
  ``--references-dir`` (default ``DIR/references/``); ones already there are reused, so a second
  store's run can share the first's calibrations.

With ``--resume``, a row whose ``DIR/<label>.json`` exists is not evaluated again.

Writes ``DIR/<label>.json`` (results), ``DIR/leaderboard.csv`` / ``.md`` and ``DIR/runs.json``:
per row the wall seconds and the machine's 1-minute load average before and after, so a table
quoted from it can say how loaded the machine was.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from ogmbench.demo import find_checkpoints
from ogmbench.evaluation.calibrate import calibrate
from ogmbench.evaluation.evaluate import EvalConfig, choose_protocol, evaluate_model
from ogmbench.evaluation.leaderboard import write_leaderboard
from ogmbench.models.frames import PROTOCOLS
from ogmbench.models.registry import ForecasterError, available_forecasters, shipped_checkpoint


@dataclass(frozen=True)
class Row:
    """One leaderboard row: a model, and which weights, protocol and options it runs with."""

    label: str
    model: str
    checkpoint: Path | None = None
    protocol: str | None = None          # a shipped variant, or a protocol applied to it
    options: dict = field(default_factory=dict)


def plan_rows(models: list[str], given: dict[str, Path]) -> list[Row]:
    """Each model's default row, then one per other protocol it ships; last-frame first (the
    reference every other row is read against)."""
    rows = []
    for name in sorted(models, key=lambda n: (n != "last-frame", n)):
        rows.append(Row(name, name, checkpoint=given.get(name)))
        default = shipped_checkpoint(name)
        for protocol in PROTOCOLS:
            other = shipped_checkpoint(name, protocol)
            if other is not None and default is not None and other.path != default.path:
                rows.append(Row(f"{name} ({protocol})", name, protocol=protocol))
    return rows


def reference_rows(calibrate_store: str, folder: Path, config: EvalConfig) -> list[Row]:
    """The references under the compensated protocol, uncalibrated and calibrated on val."""
    from copy_last import write_copy_last

    folder.mkdir(parents=True, exist_ok=True)
    val = replace(config, split="val", agent_metrics=False, label=None)
    compensated = PROTOCOLS["compensated"].to_config()
    edge = {"fill": "edge", "motion": "cv"}
    copy_last = folder / "copy-last.safetensors"
    if not copy_last.exists():
        write_copy_last(str(shipped_checkpoint("lopr-det").path), calibrate_store, str(copy_last))
    rows = [Row("last-frame (compensated)", "last-frame", options=compensated),
            Row("cv-warp-edge", "cv-warp", options=edge),
            Row("copy-last", "lopr-det", checkpoint=copy_last)]
    out = []
    for row in rows:
        calibrated = folder / f"{_slug(row.label)}-calibrated.safetensors"
        if not calibrated.exists():
            calibrate(row.model, calibrate_store, calibrated, checkpoint=row.checkpoint,
                      config=val, model_config=row.options)
        out += [row, Row(f"{row.label} calibrated", row.model, checkpoint=calibrated)]
    return out


def _slug(label: str) -> str:
    return re.sub(r"[^a-z0-9.-]+", "-", label.lower()).strip("-")


def run_leaderboard(store: str, out: str | Path, *, split: str = "test", stride: int = 5,
                    samples: int = 10, checkpoints: str | None = None,
                    models: list[str] | None = None, references: bool = False,
                    calibrate_on: str | None = None, references_dir: str | None = None,
                    resume: bool = False, progress: bool = True) -> dict:
    """Evaluate the rows (:func:`plan_rows`, and the references if asked) and write the
    leaderboard."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = EvalConfig(split=split, stride=stride, samples=samples)
    command = ["python", "scripts/leaderboard_run.py", *sys.argv[1:]]
    rows = plan_rows(models or available_forecasters(), find_checkpoints(checkpoints))
    if references:
        rows += reference_rows(calibrate_on or store,
                               Path(references_dir) if references_dir else out / "references",
                               config)
    runs, results = {}, []
    previous = json.loads((out / "runs.json").read_text())["runs"] \
        if resume and (out / "runs.json").exists() else {}
    for row in rows:
        done = out / f"{_slug(row.label)}.json"
        if resume and done.exists() and "results" in previous.get(row.label, {}):
            runs[row.label] = previous[row.label]
            results.append(done)
            continue
        load_before = os.getloadavg()[0]
        started = time.perf_counter()
        try:
            checkpoint, options = row.checkpoint, dict(row.options)
            if row.protocol is not None:
                checkpoint, options = choose_protocol(row.model, row.protocol, None, options)
            path = evaluate_model(row.model, store, replace(config, label=row.label),
                                  checkpoint=checkpoint, model_config=options or None,
                                  out=done, progress=progress,
                                  command=command)
        except ForecasterError as exc:
            runs[row.label] = {"skipped": str(exc)}
            continue
        results.append(path)
        runs[row.label] = {"results": path.name, "model": row.model,
                           "checkpoint": str(checkpoint or "shipped/none"),
                           "options": options, "wall_s": round(time.perf_counter() - started, 1),
                           "load_1min_before": round(load_before, 2),
                           "load_1min_after": round(os.getloadavg()[0], 2)}
        print(json.dumps({row.label: runs[row.label]}, default=str), flush=True)
        _write_runs(out, store, split, stride, samples, command, runs, None)
    csv, md = write_leaderboard(results, out / "leaderboard.csv") if results else (None, None)
    return _write_runs(out, store, split, stride, samples, command, runs, csv)


def _write_runs(out: Path, store, split, stride, samples, command, runs, csv) -> dict:
    """``DIR/runs.json``, rewritten after every row so that ``--resume`` can pick up."""
    summary = {"store": str(store), "split": split, "stride": stride, "samples": samples,
               "command": command, "runs": runs,
               "leaderboard": None if csv is None else str(csv)}
    (out / "runs.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--stride", type=int, default=5)
    parser.add_argument("--samples", type=int, default=10)
    parser.add_argument("--checkpoints", default=None,
                        help="folder of <model>.safetensors (default: shipped checkpoints)")
    parser.add_argument("--model", action="append", help="repeatable; default: every model")
    parser.add_argument("--references", action="store_true",
                        help="add the reference rows (calibrated on --calibrate-on's val split)")
    parser.add_argument("--calibrate-on", default=None,
                        help="store whose val split calibrates the references (default: --store)")
    parser.add_argument("--references-dir", default=None,
                        help="where the references' checkpoints go and are reused from")
    parser.add_argument("--resume", action="store_true",
                        help="skip rows whose results JSON is already in --out")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    run_leaderboard(args.store, args.out, split=args.split, stride=args.stride,
                    samples=args.samples, checkpoints=args.checkpoints, models=args.model,
                    references=args.references, calibrate_on=args.calibrate_on,
                    references_dir=args.references_dir, resume=args.resume,
                    progress=not args.no_progress)


if __name__ == "__main__":
    main()
