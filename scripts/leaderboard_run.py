"""Score every installed forecaster on one store's split, one model at a time, and tabulate.

``python scripts/leaderboard_run.py --store S --out DIR [--stride 5] [--samples 10]
[--checkpoints CKPT_DIR] [--model NAME ...]``

Each model is run through ``ogmbench.evaluation.evaluate.evaluate_model`` on the same windows (the split's
windows at ``--stride``), with its weights from ``CKPT_DIR/<model>.safetensors`` if given, else
the checkpoint shipped with it; a learned model with neither is refused by the evaluator and
listed as skipped. Writes ``DIR/<model>.json`` (results), ``DIR/leaderboard.csv`` / ``.md`` and
``DIR/runs.json``: per model the wall seconds and the machine's 1-minute load average before and
after, so a table quoted from it can say how loaded the machine was.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from ogmbench.demo import find_checkpoints
from ogmbench.evaluation.evaluate import EvalConfig, evaluate_model
from ogmbench.evaluation.leaderboard import write_leaderboard
from ogmbench.models.registry import ForecasterError, available_forecasters


def run_leaderboard(store: str, out: str | Path, *, split: str = "test", stride: int = 5,
                    samples: int = 10, checkpoints: str | None = None,
                    models: list[str] | None = None, progress: bool = True) -> dict:
    """Evaluate ``models`` (default: every installed one) and write the leaderboard."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    given = find_checkpoints(checkpoints)
    config = EvalConfig(split=split, stride=stride, samples=samples)
    command = ["python", "scripts/leaderboard_run.py", *sys.argv[1:]]
    runs, results = {}, []
    # last-frame first: the reference row every other row is read against
    for name in sorted(models or available_forecasters(), key=lambda n: (n != "last-frame", n)):
        load_before = os.getloadavg()[0]
        started = time.perf_counter()
        try:
            path = evaluate_model(name, store, config, checkpoint=given.get(name),
                                  out=out / f"{name}.json", progress=progress, command=command)
        except ForecasterError as exc:
            runs[name] = {"skipped": str(exc)}
            continue
        results.append(path)
        runs[name] = {"results": path.name, "checkpoint": str(given.get(name, "shipped/none")),
                      "wall_s": round(time.perf_counter() - started, 1),
                      "load_1min_before": round(load_before, 2),
                      "load_1min_after": round(os.getloadavg()[0], 2)}
        print(json.dumps({name: runs[name]}), flush=True)
    csv, md = write_leaderboard(results, out / "leaderboard.csv") if results else (None, None)
    summary = {"store": str(store), "split": split, "stride": stride, "samples": samples,
               "command": command, "runs": runs,
               "leaderboard": None if csv is None else str(csv)}
    (out / "runs.json").write_text(json.dumps(summary, indent=1))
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
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    run_leaderboard(args.store, args.out, split=args.split, stride=args.stride,
                    samples=args.samples, checkpoints=args.checkpoints, models=args.model,
                    progress=not args.no_progress)


if __name__ == "__main__":
    main()
