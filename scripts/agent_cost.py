"""What the agent metrics add to an evaluation, measured side by side in one process.

``python scripts/agent_cost.py --store S [--split test] [--stride 1] [--pairs 3]``

Evaluates ``last-frame`` (the cheapest model, so the metrics' share is the largest) on the
same windows with ``EvalConfig(agent_metrics=False)`` and ``True``, alternating, ``--pairs``
times after one untimed warm-up of each (numba compilation, chunk cache), and prints each
run's total evaluate seconds, the per-pair ratios and the mean added share, with the load.
"""
from __future__ import annotations

import argparse
import json
import os
import time

from ogmbench.data.store import OgmStore
from ogmbench.evaluation.evaluate import EvalConfig, evaluate
from ogmbench.models.registry import create_forecaster


def agent_metric_cost(store: str, split: str = "test", stride: int = 1, pairs: int = 3) -> dict:
    store_obj = OgmStore.open(store)
    model = create_forecaster("last-frame")

    def run(agents: bool) -> float:
        config = EvalConfig(split=split, stride=stride, agent_metrics=agents)
        started = time.perf_counter()
        evaluate(model, store_obj, config, progress=False)
        return time.perf_counter() - started

    run(False), run(True)  # warm-up
    load_before = os.getloadavg()[0]
    off, on = [], []
    for _ in range(pairs):
        off.append(run(False))
        on.append(run(True))
    ratios = [b / a - 1 for a, b in zip(off, on)]
    return {"store": str(store), "split": split, "stride": stride,
            "off_s": [round(x, 3) for x in off], "on_s": [round(x, 3) for x in on],
            "added_per_pair": [round(r, 3) for r in ratios],
            "added_mean": round(sum(on) / sum(off) - 1, 3),
            "load_1min_before": round(load_before, 2),
            "load_1min_after": round(os.getloadavg()[0], 2)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--pairs", type=int, default=3)
    args = ap.parse_args(argv)
    print(json.dumps(agent_metric_cost(args.store, args.split, args.stride, args.pairs),
                     indent=1))


if __name__ == "__main__":
    main()
