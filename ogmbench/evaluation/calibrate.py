"""Calibration on val: the per-frame sharpness of any forecaster's probabilities.

``ogmbench calibrate --model M [--checkpoint C] [--protocol P] --store S --out C2`` predicts the
val windows of ``S`` once (stride 5, best of K as the evaluator does), scores the forecast under
each candidate logit temperature (``ogmbench.models.frames.sharpen``, applied in the model's own
frame before the move into the future ego frames, as evaluation applies it), and writes ``C2``:
the same weights and protocol, with the sharpness of the lowest val IS_5->F in its config and
the whole sweep in its metadata (``extra["calibration"]``). Candidates are every constant and
every rising line (start, end): frame 1 at ``start``, linear to ``end`` at frame F
(``ogmbench.models.frames.sharpness_schedule``). 1 (no sharpening) is always a candidate.

Only val windows are read: a window of another split that reaches the sweep stops it.

Why: a model unsure of a cell returns a value between 0 and 1, and IS counts a cell as
occupied only at p >= 0.85. LOPR's decoder, trained under L1, and grid-space models trained
under cross-entropy both blur along a rollout; the same temperature, chosen the same way, is
offered to every model.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from ogmbench.data.store import OgmStore, open_for_reading
from ogmbench.errors import OgmbenchError
from ogmbench.evaluation.evaluate import TruthTransforms, best_of_k, frame_scores, make_loader
from ogmbench.evaluation.protocol import EvalConfig
from ogmbench.models.frames import (PROTOCOLS, ProtocolForecaster, sharpness_schedule,
                                    split_config)
from ogmbench.outputs import check_output
from ogmbench.models.registry import (constructor_keywords, forecaster_class, load_forecaster,
                                      resolve_checkpoint, save_checkpoint)

CANDIDATES = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)
CALIBRATION_SPLIT = "val"


class CalibrationError(OgmbenchError):
    """A calibration that cannot run, or that would read outside val."""


def schedule_candidates(values=CANDIDATES) -> list:
    """Every (start, end) pair of ``values`` with end > start (blur grows along a rollout),
    and each value alone (a constant)."""
    return [a if a == b else (a, b) for a in values for b in values if b >= a]


def _pairs(candidates) -> list[tuple[float, float | None]]:
    pairs = [(float(c), None) if np.isscalar(c) else (float(c[0]), float(c[1]))
             for c in candidates]
    if any(not (a > 0 and (b is None or b > 0)) for a, b in pairs):
        raise CalibrationError("sharpness candidates must all be > 0")
    return pairs if (1.0, None) in pairs else [(1.0, None), *pairs]


@torch.no_grad()
def sweep_sharpness(model: ProtocolForecaster, store: OgmStore, config: EvalConfig,
                    candidates=CANDIDATES) -> list[dict]:
    """Best-of-K val scores of ``model``'s forecast under each sharpness candidate.

    The model predicts once, seeded as ``ogmbench.evaluation.evaluate.evaluate`` seeds it, so
    each row equals an evaluator run at that sharpness. Per window the sample with the lowest
    mean IS over frames 1..F is kept.

    :param candidates: floats (one sharpness for every frame), or (start, end) pairs.
    :return: [{"sharpness", "sharpness_end", "IS_5->15", "IS_5->F", "Acc", "windows"}], one
        per candidate (``sharpness_end`` None for a constant).
    :raises CalibrationError: ``config.split`` is not val, or a window of another split
        reached the sweep.
    """
    if config.split != CALIBRATION_SPLIT:
        raise CalibrationError(f"calibrate: chooses on {CALIBRATION_SPLIT} only, not on "
                               f"{config.split!r}")
    pairs = _pairs(candidates)
    allowed = set(store.scene_names(CALIBRATION_SPLIT))
    k = config.samples if model.stochastic else 1
    _, loader = make_loader(model, store, config)
    model.to(config.device).eval()
    torch.manual_seed(config.seed)
    np.random.seed(config.seed % 2**32)
    rows = {c: {"is_short": [], "is_long": [], "acc": []} for c in pairs}
    short = min(15, config.future)
    truth_cache = TruthTransforms(config)   # the truth side is the same for every candidate
    for batch in loader:
        outside = sorted(set(batch["scene"]) - allowed)
        if outside:  # never score a choice on a window that is not val
            raise CalibrationError(f"calibrate: window of scene {outside[0]!r} is not in the "
                                   f"{CALIBRATION_SPLIT} split; calibration reads val only")
        past = {key: value.to(config.device) for key, value in batch["past"].items()}
        raw = model.predict_in_model_frame(past, config.future, k).cpu()
        truth = batch["future"]["ogm"].numpy()
        truth_t = truth_cache.for_batch(truth, batch["scene"], batch["start"].tolist())
        for start, end in pairs:
            a = sharpness_schedule(start, end, config.future, config.future)
            total, _, acc = frame_scores(model.finish(raw, past, k, a).numpy(), truth, config,
                                         truth_transforms=truth_t)
            best = best_of_k(total)                                   # (B,)
            pick = np.arange(len(best))
            row = rows[(start, end)]
            row["is_short"] += list(total[pick, best, :short].mean(axis=1))
            row["is_long"] += list(total[pick, best].mean(axis=1))
            row["acc"] += list(acc[pick, best])
    return [{"sharpness": start, "sharpness_end": end,
             f"IS_{config.past}->{short}": float(np.mean(r["is_short"])),
             f"IS_{config.past}->{config.future}": float(np.mean(r["is_long"])),
             "Acc": float(np.nanmean(r["acc"])), "windows": len(r["is_long"])}
            for (start, end), r in rows.items()]


def setting(row: dict):
    """A sweep row's sharpness as the record names it: a float, or [start, end]."""
    return row["sharpness"] if row["sharpness_end"] is None else \
        [row["sharpness"], row["sharpness_end"]]


def calibrate(name: str, store: str | Path, out: str | Path, *,
              checkpoint: str | Path | None = None, protocol: str | None = None,
              candidates=None, config: EvalConfig | None = None,
              model_config: dict | None = None) -> dict:
    """Sweep ``candidates`` on val (:func:`sweep_sharpness`) and write ``out``: the checkpoint
    (or, for a model without weights, a weightless checkpoint of its config) with the best
    sharpness (lowest IS_P->F) in its config and the sweep in its metadata.

    :param checkpoint: default: the model's shipped one (a learned model needs one).
    :param protocol: a name of ``PROTOCOLS``: without ``checkpoint``, the model's checkpoint
        shipped for it; a model without weights is calibrated under it. Trained weights are
        calibrated under the protocol they declare (another is refused).
    :param model_config: the model's own constructor keywords over the checkpoint's (e.g.
        ``fill="edge"`` for cv-warp), written into ``out``'s config.
    :return: the calibration record written into the checkpoint.
    """
    config = config or EvalConfig(split=CALIBRATION_SPLIT, stride=5, agent_metrics=False)
    if config.split != CALIBRATION_SPLIT:
        raise CalibrationError(f"calibrate: chooses on {CALIBRATION_SPLIT} only, not on "
                               f"{config.split!r}")
    if protocol is not None and protocol not in PROTOCOLS:
        raise CalibrationError(f"--protocol: one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    path, _ = resolve_checkpoint(name, checkpoint, protocol if checkpoint is None else None)
    # fail before the sweep, not after it: never over the store, the checkpoint or a shipped file
    check_output(out, "checkpoint", inputs=(store, path))
    with open_for_reading(store) as store_obj:
        if not store_obj.scene_names(config.split):
            raise CalibrationError(f"{store}: no {config.split} scenes to calibrate on")
        model, ckpt = load_forecaster(name, grid=store_obj.grid, checkpoint=path,
                                      **(model_config or {}))
        own_config, declared = split_config(
            {**(ckpt.config if ckpt else {}), **(model_config or {})},
            constructor_keywords(forecaster_class(name)))
        trained = ckpt is not None and bool(ckpt.state_dict)
        if protocol is not None and trained and declared.name != protocol:
            raise CalibrationError(f"--protocol {protocol}: {path} was trained under the "
                                   f"{declared.name} protocol; calibrate it under its own (leave "
                                   f"--protocol out)")
        # weights keep the protocol they were trained under (its speeds and map frame too);
        # a model without weights takes the asked one
        base = declared if protocol is None or trained else PROTOCOLS[protocol]
        base = dataclasses.replace(base, sharpness=1.0, sharpness_end=None)
        inner = model.model if isinstance(model, ProtocolForecaster) else model
        framed = ProtocolForecaster(inner, base, store_obj.grid)
        return _sweep_and_write(framed, store_obj, out, own_config, ckpt, candidates, config)


def _sweep_and_write(framed: ProtocolForecaster, store_obj: OgmStore, out, own_config: dict,
                     ckpt, candidates, config: EvalConfig) -> dict:
    """The sweep of ``framed`` (calibrated at 1) on val, and ``out`` written with its choice."""
    pairs = schedule_candidates() if candidates is None else candidates
    rows = sweep_sharpness(framed, store_obj, config, pairs)
    base = framed.protocol
    key = f"IS_{config.past}->{config.future}"
    best = min(rows, key=lambda r: r[key])
    chosen = base.with_calibration(best["sharpness"], best["sharpness_end"], config.future)
    record = {"split": config.split, "stride": config.stride, "samples": config.samples,
              "store": str(store_obj.path), "criterion": key, "chosen": setting(best),
              "protocol": chosen.name,
              "calibrated_from": None if ckpt is None else {"path": str(ckpt.path),
                                                            "sha256": ckpt.sha256},
              "sweep": rows}
    save_checkpoint(out, framed.model, store_obj.grid, config={**own_config, **chosen.to_config()},
                    extra={**(ckpt.extra if ckpt else {}), "calibration": record})
    return record

