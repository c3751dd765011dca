"""Prediction latency of any forecaster through the common evaluator (``ogmbench bench latency``).

Two evaluator runs with batch size 1 on a few windows: (a) one 15-frame prediction, one sample;
(b) one best-of-10 30-frame prediction (a stochastic model batches its K = 10 samples in one
pass; a deterministic one predicts once). The evaluator times ``predict`` per batch and leaves
the first batch (one-off allocation) out.
"""
from __future__ import annotations

import json
from pathlib import Path

from ogmbench.evaluation.evaluate import EvalConfig, evaluate_model, read_results


def measure_latency(model: str, store: str | Path, out: str | Path, checkpoint: str | None = None,
                    windows: int = 11, stride: int = 25, command: list | None = None) -> dict:
    """Run both latency configurations; write ``out/latency_<model>_<run>.json`` (the results
    files) and ``out/latency_<model>.json`` (the summary). :return: the summary, per run
    ``{"median_ms", "p90_ms", "batches_timed", "results"}``."""
    out = Path(out)
    runs = {
        "15_frames_1_sample": EvalConfig(future=15, is_horizons=(15,), acc_frame=15, samples=1,
                                         batch_size=1, max_windows=windows, stride=stride),
        "30_frames_best_of_10": EvalConfig(future=30, samples=10, batch_size=1,
                                           max_windows=windows, stride=stride),
    }
    summary = {}
    for key, cfg in runs.items():
        path = evaluate_model(model, store, cfg, checkpoint=checkpoint,
                              out=out / f"latency_{model}_{key}.json", progress=False,
                              command=command)
        lat = read_results(path)["latency_ms_per_window"]
        summary[key] = {"median_ms": lat["median"], "p90_ms": lat["p90"],
                        "batches_timed": lat["batches_timed"], "results": str(path)}
    (out / f"latency_{model}.json").write_text(json.dumps(summary, indent=1))
    return summary
