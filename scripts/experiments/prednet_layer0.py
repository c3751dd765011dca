"""How fast PredNet variants learn to emit occupied cells (p >= 0.85): the probe behind the
`cpu` preset's 8-channel layer-0 representation (docs/baselines.md, "PredNet's layer-0
representation").

``python scripts/experiments/prednet_layer0.py --store S.zarr --steps 160
--variant r0_1='{}' --variant r0_8='{"r_stack_sizes": [8, 16, 32, 64]}'``

Each variant is a JSON object of config fields over the ``cpu`` preset, trained from the same
seed on train windows of 5 + ``--future`` frames at ``--batch``; four times a run it prints
the loss, the share of truly occupied future cells predicted at p >= 0.85, the share of
predicted frames holding any such cell, the share of truly free cells predicted free (p < 0.20),
and the largest p, all on the batch of that step.
"""
from __future__ import annotations

import argparse
import json
import time

import torch

from ogmbench.evaluation.evaluate import EvalConfig
from ogmbench.models.windows import WindowConfig, WindowDataset
from baselines.configs import preset_from_fields
from baselines.train import BaselineModule, manual_step, train_loader


OCCUPIED, FREE = EvalConfig().occupied_threshold, EvalConfig().free_threshold


def learning_curve(store: str, fields: dict, steps: int, future: int = 5, batch: int = 4,
                   seed: int = 0, reports: int = 4) -> dict:
    """Train PredNet ``fields`` (over ``cpu``) for ``steps`` steps; the probe's figures."""
    torch.manual_seed(seed)
    preset = preset_from_fields("prednet", {"preset": "cpu", "future": future, "val_frames": future,
                                            "batch_size": batch, **fields}, "variant")
    t = preset.train
    data = WindowDataset(store, "train", WindowConfig(past=t.past, future=t.future,
                                                      stride=t.train_stride))
    module = BaselineModule("prednet", preset, data.grid, seed=seed)
    opt = torch.optim.AdamW(module.model.parameters(), lr=t.lr)
    batches = iter(train_loader(data, preset, seed))
    started, curve = time.perf_counter(), []
    for step in range(1, steps + 1):
        batch_ = next(batches)
        loss = manual_step(module, opt, batch_, t.max_steps - 1)
        if step % max(1, steps // reports) == 0:
            with torch.no_grad():
                p = module.model(batch_["past"]["ogm"].float(), t.future)["logits"].sigmoid()
            y = batch_["future"]["ogm"].float()
            said_occupied = p >= OCCUPIED
            curve.append({
                "step": step, "loss": round(float(loss), 4),
                "occupied_hit": round(float(said_occupied[y >= OCCUPIED].float().mean()), 4),
                "frames_with_occupied": round(float(said_occupied.flatten(2).any(-1)
                                                    .float().mean()), 3),
                "free_hit": round(float((p < FREE)[y < FREE].float().mean()), 3),
                "max_p": round(float(p.max()), 3)})
    return {"s_per_step": round((time.perf_counter() - started) / steps, 3), "curve": curve}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--steps", type=int, default=160)
    ap.add_argument("--future", type=int, default=5)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--variant", action="append", required=True, metavar="NAME=JSON")
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    for spec in args.variant:
        name, _, fields = spec.partition("=")
        result = learning_curve(args.store, json.loads(fields or "{}"), args.steps,
                                args.future, args.batch)
        print(json.dumps({"variant": name, **result}), flush=True)


if __name__ == "__main__":
    main()
