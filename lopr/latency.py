"""Latency of LOPR predictions, measured by the common evaluator on CPU.

``python -m lopr.latency --store S --checkpoint C --out DIR`` runs ``ogmbench.evaluation.evaluate`` twice
with batch size 1: (a) one 15-frame prediction, one sample (``lopr`` or ``lopr-det``); (b) one
best-of-10 30-frame prediction (the K = 10 samples batched in one pass). The evaluator times
``predict`` per batch and leaves the first batch (one-off allocation) out.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from ogmbench.evaluation.evaluate import EvalConfig, evaluate_model, read_results


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--model", default="lopr")
    ap.add_argument("--windows", type=int, default=11)
    ap.add_argument("--stride", type=int, default=25)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = Path(args.out)
    runs = {
        "15_frames_1_sample": EvalConfig(future=15, is_horizons=(15,), acc_frame=15, samples=1,
                                         batch_size=1, max_windows=args.windows,
                                         stride=args.stride),
        "30_frames_best_of_10": EvalConfig(future=30, samples=10, batch_size=1,
                                           max_windows=args.windows, stride=args.stride),
    }
    summary = {}
    for key, cfg in runs.items():
        path = evaluate_model(args.model, args.store, cfg, checkpoint=args.checkpoint,
                              out=out / f"latency_{args.model}_{key}.json", progress=False,
                              command=["python", "-m", "lopr.latency", *(argv or [])])
        lat = read_results(path)["latency_ms_per_window"]
        summary[key] = {"median_ms": lat["median"], "p90_ms": lat["p90"],
                        "batches_timed": lat["batches_timed"], "results": str(path)}
        print(key, json.dumps(summary[key]))
    (out / f"latency_{args.model}.json").write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
