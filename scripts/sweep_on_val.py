"""Choose a model's options on the val split: evaluate every combination of the given option
values (a learned model: from ``--checkpoint``, its weights fixed) and write one small record of
all of them, best first.

The rule: the highest moving-agent recall at 3 s (MAR 5->30); candidates within ``--tie`` of the
best are ranked by the lower IS_5->30. Only val windows are read.

    python scripts/sweep_on_val.py --model cv-agents --store /work/bench/bench.zarr \\
        --option fill=edge,unknown --option vacated=free,unknown --option yaw_rate=false,true \\
        --out docs/records/choose-cv-agents.json
    python scripts/sweep_on_val.py --model motionnet --checkpoint runs/motionnet/motionnet.safetensors \
        --store /work/bench/bench.zarr --option moving_threshold=0.3,0.5 --out choose-motionnet.json
"""
from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

from ogmbench.data.store import open_for_reading
from ogmbench.evaluation.evaluate import EvalConfig, evaluate
from ogmbench.models.registry import create_forecaster, load_forecaster


def parse_option(text: str) -> tuple[str, list]:
    key, _, values = text.partition("=")
    parsed = []
    for value in values.split(","):
        try:
            parsed.append(json.loads(value))
        except json.JSONDecodeError:
            parsed.append(value)
    return key, parsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--store", required=True)
    parser.add_argument("--stride", type=int, default=5)
    parser.add_argument("--option", action="append", default=[], metavar="KEY=V1,V2,...")
    parser.add_argument("--checkpoint", default=None, help="weights of a learned model")
    parser.add_argument("--tie", type=float, default=0.01)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    options = dict(parse_option(o) for o in args.option)
    rows = []
    with open_for_reading(args.store) as store:
        for values in itertools.product(*options.values()):
            chosen = dict(zip(options, values))
            if args.checkpoint:
                model, _ = load_forecaster(args.model, grid=store.grid,
                                           checkpoint=args.checkpoint, **chosen)
            else:
                model = create_forecaster(args.model, grid=store.grid, **chosen)
            t0 = time.perf_counter()
            res = evaluate(model, store, EvalConfig(split="val", stride=args.stride,
                                                    bootstrap_resamples=100), progress=False)
            best = res.metrics.best_of_k
            mar = best.agents.horizons["moving_recall"] if best.agents else {}
            row = {"options": chosen,
                   "IS_5->15": best.IS["IS_5->15"].mean, "IS_5->30": best.IS["IS_5->30"].mean,
                   "MAR_5->30": mar["5->30"].mean if mar else None,
                   "MAR_fast_5->30": best.agents.horizons["recall_fast"]["5->30"].mean
                   if best.agents else None,
                   "Acc": best.Acc.mean, "windows": res.windows.count,
                   "motion_error_1s_mean": None if res.motion is None else
                   {g: res.motion["model"][g]["mean"] for g in ("static", "slow", "fast")},
                   "seconds": round(time.perf_counter() - t0, 1)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    top = max(r["MAR_5->30"] for r in rows)
    rows.sort(key=lambda r: (r["MAR_5->30"] < top - args.tie, r["IS_5->30"]))
    record = {"model": args.model, "checkpoint": args.checkpoint,
              "store": str(Path(args.store).resolve()), "split": "val",
              "stride": args.stride,
              "rule": f"highest MAR_5->30; within {args.tie} of it, the lowest IS_5->30",
              "chosen": rows[0]["options"], "candidates": rows}
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"chosen: {rows[0]['options']}")


if __name__ == "__main__":
    main()
