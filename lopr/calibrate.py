"""The `cpu` recipe's last stage (ours): choose a LOPR checkpoint's ``sharpness`` on val.

``python -m lopr.calibrate --model lopr --checkpoint C --store S --out C2`` predicts the val
windows of ``S`` once (stride 5, best of K as the evaluator does), scores the decoded
probabilities under each candidate logit temperature (:func:`lopr.forecaster.sharpen`), and
writes ``C2``: the same weights, with the sharpness of the lowest val IS_5->F in its config and
the whole sweep in its metadata (``extra["calibration"]``). Only val is read; test never is.
With ``--schedule`` the candidates also include every rising line (start, end): predicted
frame 1 at ``start``, linear to ``end`` at frame F (``lopr.forecaster.sharpness_schedule``),
chosen on the same criterion.

Why: the OGM decoder regresses occupancy under L1, so an uncertain latent decodes to values
between 0 and 1. IS counts a cell as occupied only at p >= 0.85, and most of what LOPR loses to
last-frame is in the occupied part of IS (docs/leaderboard.md, the per-class diagnostics).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from ogmbench.data.store import OgmStore
from ogmbench.errors import OgmbenchError
from ogmbench.evaluation.evaluate import EvalConfig, best_of_k, frame_scores, make_loader
from ogmbench.models.registry import load_forecaster, save_checkpoint
from lopr.forecaster import sharpen, sharpness_schedule

CANDIDATES = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)


@torch.no_grad()
def sweep_sharpness(model, store: OgmStore, config: EvalConfig,
                    candidates=CANDIDATES) -> list[dict]:
    """Best-of-K scores of ``model``'s predictions on ``config.split`` under each sharpness.

    The model predicts once (at sharpness 1; its own values are restored after), seeded as
    ``ogmbench.evaluation.evaluate.evaluate`` seeds it, so each row equals an evaluator run of the model at
    that sharpness. Per window the sample with the lowest mean IS over frames 1..F is kept.

    :param candidates: floats (one sharpness for every frame), or (start, end) pairs: frame 1
        at ``start`` rising linearly to ``end`` at frame F (``lopr.forecaster.sharpness_schedule``).
    :return: [{"sharpness", "sharpness_end", "IS_5->15", "IS_5->F", "Acc", "windows"}], one
        per candidate (``sharpness_end`` None for a float).
    """
    if not hasattr(model, "sharpness"):
        raise OgmbenchError(f"{model.name}: has no sharpness to calibrate (LOPR models do)")
    pairs = [(float(c), None) if np.isscalar(c) else (float(c[0]), float(c[1]))
             for c in candidates]
    own = (model.sharpness, model.sharpness_end)
    model.sharpness, model.sharpness_end = 1.0, None
    k = config.samples if model.stochastic else 1
    _, loader = make_loader(model, store, config)
    model.to(config.device).eval()      # then seeded as ogmbench.evaluation.evaluate.evaluate seeds it
    torch.manual_seed(config.seed)
    np.random.seed(config.seed % 2**32)
    rows = {c: {"is_short": [], "is_long": [], "acc": []} for c in pairs}
    short = min(15, config.future)
    try:
        for batch in loader:
            past = {key: value.to(config.device) for key, value in batch["past"].items()}
            pred = model.predict(past, config.future, k).cpu()
            truth = batch["future"]["ogm"].numpy()
            for start, end in pairs:
                a = sharpness_schedule(start, end, config.future, config.future)
                total, _, acc = frame_scores(sharpen(pred, a).numpy(), truth, config)
                best = best_of_k(total)                                   # (B,)
                pick = np.arange(len(best))
                row = rows[(start, end)]
                row["is_short"] += list(total[pick, best, :short].mean(axis=1))
                row["is_long"] += list(total[pick, best].mean(axis=1))
                row["acc"] += list(acc[pick, best])
    finally:
        model.sharpness, model.sharpness_end = own
    return [{"sharpness": start, "sharpness_end": end,
             f"IS_{config.past}->{short}": float(np.mean(r["is_short"])),
             f"IS_{config.past}->{config.future}": float(np.mean(r["is_long"])),
             "Acc": float(np.nanmean(r["acc"])), "windows": len(r["is_long"])}
            for (start, end), r in rows.items()]


def schedule_candidates(values=CANDIDATES) -> list:
    """Every (start, end) pair of ``values`` with end > start (blur grows along a rollout),
    and each value alone (a constant schedule)."""
    return [a if a == b else (a, b) for a in values for b in values if b >= a]


def _setting(row: dict):
    """A sweep row's sharpness as the record names it: a float, or [start, end]."""
    return row["sharpness"] if row["sharpness_end"] is None else \
        [row["sharpness"], row["sharpness_end"]]


def calibrate(name: str, checkpoint: str | Path, store: str | Path, out: str | Path,
              candidates=CANDIDATES, config: EvalConfig | None = None) -> dict:
    """Sweep ``candidates`` on val (:func:`sweep_sharpness`) and write ``out``: the checkpoint
    with the best sharpness (lowest IS_P->F) in its config and the sweep in its metadata.

    :return: the calibration record written into the checkpoint."""
    config = config or EvalConfig(split="val", stride=5, agent_metrics=False)
    if config.split == "test":
        raise OgmbenchError("lopr.calibrate: choose on val, never on the test split")
    if Path(out).is_dir():  # fail before the sweep, not after it
        raise OgmbenchError(f"--out {out}: is a folder; give the checkpoint file to write")
    store_obj = OgmStore.open(store)
    if not store_obj.scene_names(config.split):
        raise OgmbenchError(f"{store}: no {config.split} scenes to calibrate on")
    model, ckpt = load_forecaster(name, grid=store_obj.grid, checkpoint=checkpoint)
    rows = sweep_sharpness(model, store_obj, config, candidates)
    key = f"IS_{config.past}->{config.future}"
    best = min(rows, key=lambda r: r[key])
    chosen = _setting(best)
    record = {"split": config.split, "stride": config.stride, "samples": config.samples,
              "store": str(store_obj.path), "criterion": key, "chosen": chosen,
              "calibrated_from": {"path": str(ckpt.path), "sha256": ckpt.sha256},
              "sweep": rows}
    settings = {"sharpness": best["sharpness"], "sharpness_end": best["sharpness_end"],
                "sharpness_frames": config.future}
    for field, value in settings.items():
        setattr(model, field, value)
    save_checkpoint(out, model, store_obj.grid, config={**ckpt.config, **settings},
                    extra={**ckpt.extra, "calibration": record})
    return record


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="lopr-det, lopr or lopr-all")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--store", required=True)
    ap.add_argument("--out", required=True, help="the calibrated checkpoint to write")
    ap.add_argument("--candidates", type=float, nargs="+", default=list(CANDIDATES))
    ap.add_argument("--schedule", action="store_true",
                    help="also try every rising (start, end) pair of the candidates: frame 1 at "
                         "start, linear to end at the last frame")
    ap.add_argument("--stride", type=int, default=5)
    args = ap.parse_args(argv)
    if any(not a > 0 for a in args.candidates):
        sys.exit("lopr.calibrate: --candidates must all be > 0")
    candidates = schedule_candidates(args.candidates) if args.schedule else tuple(args.candidates)
    try:
        record = calibrate(args.model, args.checkpoint, args.store, args.out, candidates,
                           EvalConfig(split="val", stride=args.stride, agent_metrics=False))
    except (OgmbenchError, OSError) as err:
        sys.exit(f"lopr.calibrate: {err}")
    for row in record["sweep"]:
        mark = "  <- chosen" if _setting(row) == record["chosen"] else ""
        print("  ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                        for k, v in row.items() if v is not None) + mark)
    print(f"wrote {args.out} (sharpness {record['chosen']})")


if __name__ == "__main__":
    main()
