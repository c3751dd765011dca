"""Seconds per training step of the learned baselines, measured on this machine.

``python scripts/step_time.py --store S [--model prednet ...] [--config cpu|file.json]``

Times what one optimizer step of ``ogmbench train`` does (the model's teacher mask, forward
over P + F frames, the shared loss and the model's extra losses, backward, gradient clipping
and AdamW) on real train windows of ``S``, after two warm-up steps, and prints one JSON line
per model: parameters, median seconds per step and windows and frames per second, and apart
from them the median seconds spent fetching a batch from the loader. A real run costs more per
step than the sum (Lightning's logging, checkpoints, validation): docs/baselines.md gives both
the probe's figures and the runs' own. Used to size the ``cpu`` presets to their time budget;
run it on an otherwise idle machine and note the load.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time

import torch

from ogmbench.models.training import TrainRequest
from ogmbench.models.windows import WindowConfig, WindowDataset
from baselines.configs import PRESETS
from baselines.train import BaselineModule, manual_step, resolve_preset, train_loader


def step_seconds(model: str, store: str, config: str = "cpu", steps: int = 6,
                 threads: int | None = None, seed: int = 0) -> dict:
    """Median wall seconds of one training step of ``model`` under ``config``."""
    with tempfile.TemporaryDirectory() as tmp:
        preset = resolve_preset(TrainRequest(model=model, store=store, out=tmp, config=config))
    t = preset.train
    torch.set_num_threads(threads or t.num_threads or torch.get_num_threads())
    data = WindowDataset(store, "train", WindowConfig(past=t.past, future=t.future,
                                                      stride=t.train_stride))
    module = BaselineModule(model, preset, data.grid, seed=seed)
    opt = torch.optim.AdamW(module.model.parameters(), lr=t.lr)
    batches = iter(train_loader(data, preset, seed))
    times, data_times = [], []
    for i in range(steps + 2):
        fetched = time.perf_counter()
        batch = next(batches)
        started = time.perf_counter()
        # a step late in the schedule: the sampling schedules feed no true frame then
        manual_step(module, opt, batch, t.max_steps - 1)
        if i >= 2:
            times.append(time.perf_counter() - started)
            data_times.append(started - fetched)
    sec = statistics.median(times)
    return {"model": model, "config": config,
            "parameters": sum(p.numel() for p in module.model.parameters()),
            "batch_size": t.batch_size, "threads": torch.get_num_threads(),
            "s_per_step": round(sec, 4),
            "data_s_per_step": round(statistics.median(data_times), 4),
            "windows_per_s": round(t.batch_size / sec, 2),
            "frames_per_s": round(t.batch_size * (t.past + t.future) / sec, 1),
            "steps_timed": len(times), "planned_steps": t.max_steps,
            "planned_train_min": round(t.max_steps * sec / 60, 1),
            "load_1min": round(os.getloadavg()[0], 2)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", required=True)
    parser.add_argument("--model", action="append", choices=sorted(PRESETS),
                        help="repeatable; default: every baseline")
    parser.add_argument("--config", default="cpu")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    for model in args.model or sorted(PRESETS):
        print(json.dumps(step_seconds(model, args.store, args.config, args.steps,
                                      args.threads)), flush=True)


if __name__ == "__main__":
    main()
