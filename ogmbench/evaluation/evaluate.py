"""The common evaluator: one protocol for every forecaster, one results file a run.

Protocol, exactly (see ``docs/evaluation.md``):

- windows of P = 5 past and F = 30 future frames of the asked split
  (``ogmbench.models.windows``), in their deterministic order, stride 1 unless asked;
  ``max_windows`` keeps the first n;
- the model sees ``batch["past"]`` only (OGMs, timestamps and, when it asks, camera/map/ego pose
  of the past frames); the evaluator also checks every past timestamp precedes every future one;
- IS per future frame t = 1..F (``ogmbench.evaluation.metrics.image_similarity``, batched);
  ``IS_5->15`` of a window is its mean over t = 1..15, ``IS_5->30`` over t = 1..30;
- ``Acc`` is ``ogmbench.evaluation.metrics.occupied_accuracy`` at t = 30; a window whose truth
  at t = 30 has no occupied cell is left out of Acc's mean and counted;
- stochastic models draw K samples (default 10); per window the sample with the lowest mean IS
  over t = 1..F is the best-of-K sample, and all its metrics (IS curve, parts, Acc, missing
  classes) are that sample's; the mean over the K samples of each per-window metric is reported
  beside it;
- agent metrics (stores with ground-truth boxes; ``ogmbench.evaluation.agent_metrics``): per
  future frame the moving agents the prediction keeps (overall and by speed group) and the
  occupied cells it recalls on the moving agents and on the static rest; best-of-K takes the
  best-IS sample's;
- reported: mean over windows with a scene-level (block) bootstrap standard error (and the
  per-window i.i.d. one beside it), per-frame curves, per-class IS parts, the missing-class rate
  of the predictions, latency of ``predict`` per window (median, p90 over batches), parameters.

The run is four steps: :func:`make_loader` (windows), :func:`score_batches` (predict and score,
batch by batch), :func:`~ogmbench.evaluation.summary.summarize` (means and errors) and
:func:`build_results` (the :class:`~ogmbench.evaluation.results.Results` record).
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, SequentialSampler
from tqdm import tqdm

import ogmbench
from ogmbench.data.store import OgmStore, open_for_reading
from ogmbench.evaluation import agent_metrics, metrics
from ogmbench.evaluation.protocol import (AGENT_THRESHOLDS, IS_CLASSES, EvalConfig, horizon_key,
                                          is_key)
from ogmbench.evaluation.results import (RESULTS_FORMAT, RESULTS_FORMAT_VERSION, Latency, Metrics,
                                         ModelInfo, Protocol, Results, ResultsFormatError,
                                         StoreInfo, Timing, WindowsInfo)
from ogmbench.evaluation.summary import agent_window_values, scene_bootstrap_se, summarize
from ogmbench.machine import cpu_model
from ogmbench.models.frames import ProtocolForecaster, describe_protocol
from ogmbench.models.motion import DisplacementErrors, window_motion
from ogmbench.models.registry import (Checkpoint, Forecaster, ForecasterError, check_forecaster,
                                      count_parameters, load_forecaster, resolve_checkpoint)
from ogmbench.models.windows import WindowConfig, WindowDataset
from ogmbench.outputs import check_output

# EvalConfig, is_key, summarize and scene_bootstrap_se are defined in protocol.py and
# summary.py; they are named here too, as the evaluator's public names.
__all__ = ["EvalConfig", "FrameScores", "evaluate", "evaluate_model", "best_of_k", "frame_scores",
           "score_frames", "missing_classes", "TruthTransforms",
           "scene_bootstrap_se", "summarize", "is_key", "load_results", "read_results",
           "write_results", "Results", "ResultsFormatError", "RESULTS_FORMAT",
           "RESULTS_FORMAT_VERSION"]


# --------------------------------------------------------------------------------------------
# Per-window scores
# --------------------------------------------------------------------------------------------

PRED_TOLERANCE = 1e-6   # how far beyond [0, 1] a predicted value may round


@dataclass(frozen=True)
class FrameScores:
    """The scores of one batch, and what the same pass found of the prediction.

    :param is_total: <np.float64: B, K, F> IS per frame.
    :param is_parts: <np.float64: B, K, F, 3> per class, in ``IS_CLASSES`` order.
    :param acc: <np.float64: B, K> Acc at ``config.acc_frame``, NaN where truth has no occupied
        cell.
    :param missing: <np.bool_: B, K, F, 3> True where a class has no cell in a predicted frame
        (:func:`missing_classes`).
    :param pred_invalid: predicted values that are not finite or lie outside the
        ``valid_range`` of :func:`score_frames`.
    """

    is_total: np.ndarray
    is_parts: np.ndarray
    acc: np.ndarray
    missing: np.ndarray
    pred_invalid: int


def score_frames(pred: np.ndarray, truth: np.ndarray, config: EvalConfig,
                 valid_range: tuple[float, float] = (-PRED_TOLERANCE, 1.0 + PRED_TOLERANCE),
                 truth_transforms: metrics.LaneTransforms | None = None) -> FrameScores:
    """IS per frame and class, and Acc at ``config.acc_frame``, for every sample; the missing
    classes and the range of the prediction come from the IS pass itself (its classification
    visits every predicted cell), so the prediction is read once.

    :param pred: <np.float32: B, K, F, H, W> predicted probabilities.
    :param truth: <np.float32 | np.uint8: B, F, H, W> ground truth (uint8: the store's
        encoding, p = q / 255, classed exactly as those probabilities).
    :param valid_range: predicted values outside it (or NaN) count in ``pred_invalid``.
    :param truth_transforms: the lane transforms of ``truth.reshape(B * F, H, W)`` made with
        ``config``'s thresholds (:class:`TruthTransforms`, which keeps them across batches);
        the prediction's are then made once per distinct grid too (a deterministic model
        repeats one grid over the frames). None: every pair is scored by ``image_similarity``
        afresh. Both give the same numbers bit for bit.
    """
    b, k, f, h, w = pred.shape
    opts = config.metric_options()
    truth_frames = np.ascontiguousarray(truth.reshape(b * f, h, w))
    totals = np.empty((b, k, f))
    parts = np.empty((b, k, f, len(IS_CLASSES)))
    missing = np.empty((b, k, f, len(IS_CLASSES)), bool)
    invalid = 0
    for s in range(k):  # one sample at a time keeps memory at one (B*F, H, W) stack
        frames = pred[:, s]
        if truth_transforms is None:
            sample = np.ascontiguousarray(frames.reshape(b * f, h, w))
            total, by_class, stats = metrics.image_similarity(
                sample, truth_frames, per_class=True, pred_stats=True, valid_range=valid_range,
                **opts)
        else:
            # A forecast broadcast over its frames (stride 0, e.g. last-frame's expand) is one
            # grid per window: transform that grid, without copying or comparing the repeats.
            broadcast = f > 1 and frames.strides[1] == 0
            sample = (frames[:, 0] if broadcast
                      else np.ascontiguousarray(frames.reshape(b * f, h, w)))
            pred_transforms = metrics.lane_transforms(
                sample, occupied_threshold=config.occupied_threshold,
                free_threshold=config.free_threshold, valid_range=valid_range,
                share_repeats=True)
            if broadcast:
                pred_transforms = replace(pred_transforms,
                                          index=np.repeat(pred_transforms.index, f))
            total, by_class, stats = metrics.image_similarity_of_transforms(
                pred_transforms, truth_transforms, per_class=True, pred_stats=True,
                empty_class_rule=config.empty_class_rule)
        totals[:, s] = np.asarray(total, dtype=np.float64).reshape(b, f)
        parts[:, s] = np.asarray(by_class, dtype=np.float64).reshape(b, f, len(IS_CLASSES))
        missing[:, s] = (stats.class_counts == 0).reshape(b, f, len(IS_CLASSES))
        invalid += int(stats.invalid.sum())
    if invalid:   # no Acc (its kernel would raise on NaN): the caller refuses the prediction
        return FrameScores(totals, parts, np.full((b, k), np.nan), missing, invalid)
    t = config.acc_frame - 1
    acc_pred = np.ascontiguousarray(pred[:, :, t].reshape(b * k, h, w))
    acc_truth = np.ascontiguousarray(np.repeat(truth[:, t], k, axis=0))
    acc = np.asarray(metrics.occupied_accuracy(acc_pred, acc_truth,
                                               occupied_threshold=config.occupied_threshold),
                     dtype=np.float64).reshape(b, k)
    return FrameScores(totals, parts, acc, missing, invalid)


def frame_scores(pred: np.ndarray, truth: np.ndarray, config: EvalConfig,
                 truth_transforms: metrics.LaneTransforms | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(is_total, is_parts, acc) of :func:`score_frames`; values out of [0, 1] are scored by
    their class, NaN or infinite ones raise ``ValueError`` (as the metrics do).
    ``truth_transforms`` as in :func:`score_frames`."""
    finite = float(np.finfo(np.float64).max)
    scores = score_frames(pred, truth, config, valid_range=(-finite, finite),
                          truth_transforms=truth_transforms)
    if scores.pred_invalid:
        raise ValueError("pred contains NaN or infinite values")
    return scores.is_total, scores.is_parts, scores.acc


def best_of_k(is_total: np.ndarray) -> np.ndarray:
    """The best-of-K pick: per window, the sample with the lowest mean IS over frames 1..F
    (the first on ties). <np.float: B, K, F> -> <np.int: B>."""
    return np.argmin(is_total.mean(axis=2), axis=1)


def missing_classes(pred: np.ndarray, config: EvalConfig) -> np.ndarray:
    """Which IS classes have no cell in each predicted frame.

    :param pred: <np.float32: B, K, F, H, W>.
    :return: <np.bool_: B, K, F, 3> in ``IS_CLASSES`` order (occupied ``p >= occupied_threshold``,
        free ``p < free_threshold``, occluded otherwise), True where the class is absent.
    """
    flat = pred.reshape(*pred.shape[:3], -1)
    occ = np.float32(config.occupied_threshold)
    free = np.float32(config.free_threshold)
    has_occupied = (flat >= occ).any(axis=-1)
    has_free = (flat < free).any(axis=-1)
    has_occluded = ((flat >= free) & (flat < occ)).any(axis=-1)
    return ~np.stack([has_occupied, has_occluded, has_free], axis=-1)


class TruthTransforms:
    """The lane transforms of the truth frames (``metrics.lane_transforms``), each made once and
    kept while a later window can still score against it.

    A truth frame is (scene, store frame index): window (scene, start) scores frames
    ``start + P .. start + P + F - 1``, so at stride s < F a frame is in the future of up to
    F / s windows. Windows come ordered by scene, then start (``WindowDataset``): after a batch
    whose last window is (scene, start), the next window's first future frame is at least
    ``start + s + P`` of that scene or in a later scene, so every other frame is dropped and
    at most F - s frames are held between batches. Windows in another order would only be
    transformed again, never scored wrong: a frame's transform depends on its values alone,
    and the store is unchanged through a run (``OgmStore.check_unchanged``).
    """

    def __init__(self, config: EvalConfig):
        self.past, self.stride = config.past, config.stride
        self.thresholds = (float(config.occupied_threshold), float(config.free_threshold))
        # (scene, frame) -> (<lane: W, H*4> transform, values not finite)
        self.held: dict[tuple[str, int], tuple[np.ndarray, int]] = {}

    def for_batch(self, truth: np.ndarray, scenes: list, starts: list) -> metrics.LaneTransforms:
        """The transforms of a batch's truth frames, made for the frames not held yet.

        :param truth: <np.float32 | np.uint8: B, F, H, W> the batch's ``future["ogm"]``.
        :param scenes: B scene names; ``starts``: B start frames, of the batch's windows.
        :return: ``LaneTransforms`` of ``truth.reshape(B * F, H, W)``, one row per distinct frame.
        """
        b, f, h, w = truth.shape
        keys = [(scene, int(start) + self.past + t) for scene, start in zip(scenes, starts)
                for t in range(f)]
        first_at: dict[tuple[str, int], int] = {}   # each distinct frame, in order, at its first
        for n, key in enumerate(keys):              # position in the batch
            first_at.setdefault(key, n)
        new = [key for key in first_at if key not in self.held]
        if new:
            occupied, free = self.thresholds
            grids = truth.reshape(b * f, h, w)[[first_at[key] for key in new]]
            made = metrics.lane_transforms(grids, occupied_threshold=occupied, free_threshold=free)
            for key, dist_t, bad in zip(new, made.dist_t, made.invalid.tolist()):
                self.held[key] = (dist_t.copy(), bad)   # its own memory, freed when dropped
        row = {key: m for m, key in enumerate(first_at)}
        batch = metrics.LaneTransforms(
            dist_t=np.stack([self.held[key][0] for key in first_at]),
            index=np.array([row[key] for key in keys], dtype=np.intp),
            invalid=np.array([self.held[key][1] for key in first_at], dtype=np.int64),
            thresholds=self.thresholds)
        self._drop_unreachable(scenes[-1], int(starts[-1]))
        return batch

    def _drop_unreachable(self, scene: str, start: int) -> None:
        first = start + self.stride + self.past   # the next window's first future frame
        for key in [key for key in self.held if key[0] != scene or key[1] < first]:
            del self.held[key]


@dataclass
class _Accumulator:
    """Per-window results gathered batch by batch."""

    scene: list = field(default_factory=list)
    start: list = field(default_factory=list)
    best_sample: list = field(default_factory=list)
    sample_scores: list = field(default_factory=list)  # (K,) mean IS over 1..F of each sample
    is_best: list = field(default_factory=list)  # (F,)
    is_mean: list = field(default_factory=list)
    parts_best: list = field(default_factory=list)  # (F, 3)
    parts_mean: list = field(default_factory=list)
    missing_best: list = field(default_factory=list)  # (F, 3) 0/1
    missing_mean: list = field(default_factory=list)  # (F, 3) fraction of the K samples
    acc_best: list = field(default_factory=list)
    acc_mean: list = field(default_factory=list)
    agents_best: list = field(default_factory=list)  # (F, 10) counts (agent_metrics.COUNT_NAMES)
    agents_mean: list = field(default_factory=list)

    def add(self, scenes, starts, is_total, is_parts, acc, missing, agents=None) -> None:
        """:param is_total: <B, K, F>; is_parts: <B, K, F, 3>; acc: <B, K>; missing <B, K, F, 3>;
        agents: <B, K, F, 10> agent counts or None."""
        scores = is_total.mean(axis=2)  # (B, K): the best-of-K criterion
        best = best_of_k(is_total)
        rows = np.arange(len(best))
        self.scene += list(scenes)
        self.start += [int(s) for s in starts]
        self.best_sample += best.tolist()
        self.sample_scores += list(scores)
        self.is_best += list(is_total[rows, best])
        self.is_mean += list(is_total.mean(axis=1))
        self.parts_best += list(is_parts[rows, best])
        self.parts_mean += list(is_parts.mean(axis=1))
        self.missing_best += list(missing[rows, best].astype(np.float64))
        self.missing_mean += list(missing.mean(axis=1, dtype=np.float64))
        self.acc_best += acc[rows, best].tolist()
        # NaN truth-side for every sample at once, so the mean stays NaN exactly there.
        self.acc_mean += acc.mean(axis=1).tolist()
        if agents is not None:
            # The truth-side counts are the same for every sample, so the mean of the counts
            # over samples gives the mean over samples of each per-frame ratio.
            self.agents_best += list(agents[rows, best])
            self.agents_mean += list(agents.mean(axis=1))


@dataclass
class _Scored:
    """What :func:`score_batches` returns: per-window arrays plus timings."""

    gathered: _Accumulator
    latencies_ms: list
    predict_s: float
    metric_s: float
    total_s: float
    k: int
    motion: DisplacementErrors | None = None


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------

def _check_prediction(pred: Any, model: Forecaster, b: int, k: int, f: int,
                      hw: tuple) -> np.ndarray:
    if not isinstance(pred, torch.Tensor):
        raise ForecasterError(f"{model.name}.predict returned {type(pred).__name__}, not a tensor")
    want = (b, k, f, *hw)
    if tuple(pred.shape) != want:
        raise ForecasterError(f"{model.name}.predict returned shape {tuple(pred.shape)}, "
                              f"expected (B, K, horizon, H, W) = {want}")
    if pred.dtype != torch.float32:
        raise ForecasterError(f"{model.name}.predict returned {pred.dtype}, expected float32")
    out = pred.detach().cpu().numpy()
    out.flags.writeable = False   # the model's memory (and maybe a broadcast view): never written
    return out


def _check_range(scores: FrameScores, pred: np.ndarray, model: Forecaster) -> None:
    """Values within ``PRED_TOLERANCE`` of [0, 1] pass: they class as 0 and 1 would, so no
    score changes. The range itself is computed only for the message."""
    if scores.pred_invalid:
        raise ForecasterError(f"{model.name}.predict returned values outside [0, 1] or not finite "
                              f"(min {float(pred.min())}, max {float(pred.max())})")


def _machine(device: str) -> dict:
    info = {"platform": platform.platform(), "machine": platform.machine(),
            "processor": platform.processor(), "cpu_model": cpu_model(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "numpy": np.__version__,
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "device": device}
    if device.startswith("cuda") and torch.cuda.is_available():
        info["device_name"] = torch.cuda.get_device_name(torch.device(device))
    return info


def _jsonable(value: Any) -> Any:
    try:
        json.dumps(value)
        return value
    except TypeError:
        if hasattr(value, "to_dict"):
            return value.to_dict()
        return repr(value)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def make_loader(model: Forecaster, store: OgmStore, config: EvalConfig,
                future_uint8: bool = True) -> tuple[WindowDataset, DataLoader]:
    """The protocol's windows of ``config.split``, reading only the modalities ``model`` asks for.

    Batches are built whole by the dataset (numpy, zero-copy to torch): see
    ``WindowDataset.__getitem__`` for why not torch's collate. The future grids come in the
    store's uint8 encoding (``future_uint8``, the same scores as float32 bit for bit): only the
    frames not scored before are transformed, so decoding all of them would be wasted work.
    """
    wcfg = WindowConfig.for_inputs(model.inputs, past=config.past, future=config.future,
                                   stride=config.stride, future_uint8=future_uint8)
    scenes = None
    if config.shard is not None:
        from ogmbench.evaluation.shards import shard_scenes
        scenes = shard_scenes(store, config.split, *config.shard)
    dataset = WindowDataset(store, config.split, wcfg, scenes=scenes,
                            max_windows=config.max_windows)
    loader = DataLoader(dataset, batch_size=None, num_workers=config.num_workers,
                        sampler=BatchSampler(SequentialSampler(dataset), config.batch_size,
                                             drop_last=False))
    return dataset, loader


def score_batches(model: Forecaster, loader: DataLoader, n_windows: int, hw: tuple,
                  config: EvalConfig, progress: bool = True, reuse_transforms: bool = True
                  ) -> _Scored:
    """Predict every batch (past frames only) and score it against its future.

    :param reuse_transforms: make each truth frame's distance transforms once for all the
        windows that score it (:class:`TruthTransforms`); False: every pair afresh, as before.
        The scores are the same bit for bit.
    """
    k = config.samples if model.stochastic else 1
    gathered = _Accumulator()
    truth_cache = TruthTransforms(config) if reuse_transforms else None
    dataset = loader.dataset
    scorer = (agent_metrics.AgentScorer(dataset, config.occupied_threshold) if config.agent_metrics
              and getattr(dataset, "has_boxes", False) else None)
    motion = (DisplacementErrors(config.motion_horizon_s, config.occupied_threshold)
              if config.motion_metrics and hasattr(model, "motion_field") and scorer is not None
              else None)
    latencies_ms, predict_s, metric_s = [], 0.0, 0.0
    t_run = time.perf_counter()
    with tqdm(total=n_windows, unit="window", desc=f"evaluate {model.name}",
              disable=not progress, file=sys.stderr) as bar:
        for batch in loader:
            past = batch["past"]
            future_ts = batch["future"]["timestamp_us"]
            # The model gets past frames only; a window whose past reaches its future is a bug.
            # (numpy: a torch reduction here wakes torch's thread pool against numba's.)
            past_end = past["timestamp_us"].numpy().max(axis=1)
            if not bool((past_end < future_ts.numpy().min(axis=1)).all()):
                raise RuntimeError("window past overlaps its future; refusing to evaluate")
            model_input = {key: value.to(config.device) for key, value in past.items()}
            b = past["ogm"].shape[0]
            t0 = time.perf_counter()
            with torch.inference_mode():
                pred = model.predict(model_input, config.future, k)
                _sync(config.device)
            dt = time.perf_counter() - t0
            predict_s += dt
            latencies_ms.append(1000.0 * dt / b)
            pred = _check_prediction(pred, model, b, k, config.future, hw)
            t0 = time.perf_counter()
            truth = batch["future"]["ogm"].numpy()
            truth_t = (None if truth_cache is None else
                       truth_cache.for_batch(truth, batch["scene"], batch["start"].tolist()))
            scores = score_frames(pred, truth, config, truth_transforms=truth_t)
            _check_range(scores, pred, model)
            is_total, is_parts, acc, missing = (scores.is_total, scores.is_parts, scores.acc,
                                                scores.missing)
            # Future boxes are read only now, after predict, and never reach the model.
            agents = None if scorer is None else scorer.counts(batch["index"].tolist(), pred)
            metric_s += time.perf_counter() - t0
            if motion is not None:   # the field, then its truth (future boxes and poses)
                with torch.inference_mode():
                    field_m = model.motion_field(model_input, config.motion_horizon_s)
                field_m = field_m.detach().cpu().numpy()
                last = past["ogm"][:, -1].numpy()
                for j, i in enumerate(batch["index"].tolist()):
                    motion.add(field_m[j], window_motion(dataset, i, [config.motion_frames]),
                               last[j])
            gathered.add(batch["scene"], batch["start"].tolist(), is_total, is_parts, acc, missing,
                          agents)
            bar.update(b)
    return _Scored(gathered, latencies_ms, predict_s, metric_s, time.perf_counter() - t_run, k,
                   motion)


def build_results(model: Forecaster, store: OgmStore, dataset: WindowDataset, scored: _Scored,
                  config: EvalConfig, *, checkpoint: Checkpoint | None = None,
                  model_config: dict | None = None, command: list[str] | None = None) -> Results:
    """The :class:`Results` record of a scored run."""
    parts = scored_parts(scored, config)
    return Results(
        created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        label=config.label or model.name,
        model=ModelInfo(
            name=model.name, stochastic=bool(model.stochastic), inputs=list(model.inputs),
            parameters=count_parameters(model),
            config={k_: _jsonable(v) for k_, v in (model_config or {}).items()},
            checkpoint=str(Path(checkpoint.path).resolve()) if checkpoint else None,
            checkpoint_sha256=checkpoint.sha256 if checkpoint else None,
            forecast_protocol=_forecast_protocol(model, checkpoint)),
        store=StoreInfo(path=str(Path(store.path).resolve()), attrs=_jsonable(store.attrs),
                        grid=store.grid.to_dict(), scenes=list(dataset.scene_order)),
        split=config.split,
        protocol=run_protocol(config, scored.k, parts.pop("agents_computed")),
        **parts,
        ogmbench_version=ogmbench.__version__,
        machine=_machine(config.device),
        command=list(command) if command is not None else None)


def _forecast_protocol(model: Forecaster, checkpoint: Checkpoint | None) -> dict:
    """``describe_protocol(model)``, with ``calibrated_on`` (where and by what the sharpness was
    chosen) when the checkpoint records a calibration whose choice is the sharpness this run
    applies: a calibration that chose no sharpening reads ``none`` otherwise, as if none had
    been tried. A record whose choice is not applied (one left from before the checkpoint's
    protocol changed) says nothing of this run."""
    described = describe_protocol(model)
    calibration = checkpoint.extra.get("calibration") if checkpoint is not None else None
    if isinstance(calibration, dict) and _choice_applied(calibration.get("chosen"), described):
        described["calibrated_on"] = {key: calibration.get(key) for key in
                                      ("split", "stride", "samples", "store", "criterion")}
    return described


def _choice_applied(chosen, described: dict) -> bool:
    """Whether a calibration record's ``chosen`` (a constant sharpness, or [start, end] of a
    line) is the sharpness ``described`` (:func:`describe_protocol`) applies."""
    wanted = tuple(chosen) if isinstance(chosen, (list, tuple)) else (chosen, None)
    applied = (described["sharpness"], described.get("sharpness_end"))
    return len(wanted) == 2 and all(
        (w is None) == (a is None) and (w is None or math.isclose(float(w), float(a)))
        for w, a in zip(wanted, applied))


def run_protocol(config: EvalConfig, k: int, agents_computed: bool) -> Protocol:
    """The ``protocol`` record of a run with ``config`` and K = ``k``."""
    return Protocol(
        past=config.past, future=config.future, stride=config.stride,
        is_horizons=list(config.is_horizons), acc_frame=config.acc_frame,
        samples_requested=config.samples, K=k,
        selection=f"best-of-K: per window the sample with the lowest mean IS over future "
                  f"frames 1..{config.future}",
        occupied_threshold=config.occupied_threshold, free_threshold=config.free_threshold,
        empty_class_rule=config.empty_class_rule, max_windows=config.max_windows,
        batch_size=config.batch_size, seed=config.seed,
        bootstrap_resamples=config.bootstrap_resamples,
        agent_metrics=dict(AGENT_THRESHOLDS) if agents_computed else None)


def scored_parts(scored: _Scored, config: EvalConfig) -> dict:
    """What a results record derives from the scored windows (``windows``, ``metrics``,
    ``latency_ms_per_window``, ``timing``, ``per_window``, ``motion``, and ``agents_computed``):
    the part a merge of shards recomputes (``ogmbench.evaluation.shards``)."""
    g = scored.gathered
    n = len(g.scene)
    is_best, is_mean = np.stack(g.is_best), np.stack(g.is_mean)
    parts_best, parts_mean = np.stack(g.parts_best), np.stack(g.parts_mean)
    missing_best, missing_mean = np.stack(g.missing_best), np.stack(g.missing_mean)
    acc_best, acc_mean = np.asarray(g.acc_best), np.asarray(g.acc_mean)
    agents_best = np.stack(g.agents_best) if g.agents_best else None
    agents_mean = np.stack(g.agents_mean) if g.agents_mean else None
    # The first batch carries one-off costs (allocation, JIT, cudnn autotune): left out when
    # there are others.
    lat = scored.latencies_ms
    timed = lat[1:] if len(lat) > 1 else lat
    windows = [[s, st] for s, st in zip(g.scene, g.start)]
    windows_sha = hashlib.sha256(json.dumps(windows).encode()).hexdigest()
    past = config.past
    return dict(
        windows=WindowsInfo(count=n, scenes=len(set(g.scene)), sha256=windows_sha,
                            acc_counted=int(np.isfinite(acc_best).sum()),
                            acc_left_out=int((~np.isfinite(acc_best)).sum())),
        metrics=Metrics(
            best_of_k=summarize(is_best, parts_best, acc_best, missing_best, g.scene, config,
                                agents_best),
            sample_mean=summarize(is_mean, parts_mean, acc_mean, missing_mean, g.scene, config,
                                  agents_mean)),
        latency_ms_per_window=Latency(
            median=float(np.median(timed)), p90=float(np.percentile(timed, 90)),
            batches_timed=len(timed), first_batch_excluded=len(lat) > 1,
            batch_size=config.batch_size, device=config.device),
        timing=Timing(total_s=scored.total_s, predict_s=scored.predict_s,
                      metric_s=scored.metric_s,
                      windows_per_s=n / scored.total_s if scored.total_s > 0 else None),
        per_window={
            "scene": g.scene, "start": g.start, "best_sample": g.best_sample,
            **{is_key(past, h) + "_best": is_best[:, :h].mean(axis=1).tolist()
               for h in config.is_horizons},
            **{is_key(past, h) + "_sample_mean": is_mean[:, :h].mean(axis=1).tolist()
               for h in config.is_horizons},
            "Acc_best": _nan_to_none(acc_best), "Acc_sample_mean": _nan_to_none(acc_mean),
            "sample_scores": [np.asarray(s).tolist() for s in g.sample_scores],
            **({} if agents_best is None else {
                f"{m}_{horizon_key(past, h)}_best": _nan_to_none(v[m])
                for h in config.is_horizons
                for v in [agent_window_values(agents_best, h)]
                for m in agent_metrics.AGENT_METRICS}),
        },
        motion=None if scored.motion is None else scored.motion.summary(),
        agents_computed=agents_best is not None)


def evaluate(model: Forecaster, store: OgmStore | str | Path, config: EvalConfig | None = None,
             *, out: str | Path | None = None, checkpoint: Checkpoint | None = None,
             model_config: dict | None = None, progress: bool = True,
             command: list[str] | None = None, wait: bool = False) -> Results:
    """Run the protocol for ``model`` on a store; return the results (written to ``out``).

    The store is read under its shared lock (a build cannot start meanwhile, and a build in
    progress is refused, or awaited with ``wait``), and the results are written only if the
    store is still the build that was opened when scoring ends.

    :param model: Any object following the ``Forecaster`` protocol.
    :param checkpoint: The checkpoint loaded into ``model``, recorded (path, SHA-256).
    :param model_config: Constructor keywords, recorded.
    """
    config = config or EvalConfig()
    check_forecaster(model)
    path = store.path if isinstance(store, OgmStore) else store
    with open_for_reading(path, wait=wait) as opened:
        store = store if isinstance(store, OgmStore) else opened
        if out is not None:  # fail before the run, not after it; never over an input or a stranger
            check_output(out, "results",
                         inputs=(store.path, checkpoint.path if checkpoint else None))
        dataset, loader = make_loader(model, store, config)
        if isinstance(model, ProtocolForecaster) and model.grid is None:
            model.grid = store.grid   # the frame path warps at the store's resolution
        if hasattr(model, "to"):      # a torch module, or a protocol wrapper around one
            model.to(config.device)
        if hasattr(model, "eval"):
            model.eval()
        torch.manual_seed(config.seed)
        np.random.seed(config.seed % 2**32)
        scored = score_batches(model, loader, len(dataset), store.grid.shape, config, progress)
        store.check_unchanged()
        results = build_results(model, store, dataset, scored, config, checkpoint=checkpoint,
                                model_config=model_config, command=command)
        if config.shard is not None:
            from ogmbench.evaluation.shards import shard_record
            results = replace(results, shard=shard_record(store, config, scored))
    if out is not None:
        results.to_json(out)
    return results


def _nan_to_none(values: np.ndarray) -> list:
    return [None if not math.isfinite(v) else float(v) for v in np.asarray(values, dtype=float)]


def write_results(results: Results, path: str | Path) -> Path:
    """Write results as JSON (atomically: a crash never leaves half a file)."""
    return results.to_json(path)


def load_results(path: str | Path) -> Results:
    """Read and check a results file (:meth:`Results.from_json`)."""
    return Results.from_json(path)


def read_results(path: str | Path) -> dict:
    """A results file as a plain dict, after the same checks as :func:`load_results`.

    :raises ResultsFormatError: one line naming the file and what is wrong.
    """
    return load_results(path).to_dict()


def choose_protocol(name: str, protocol: str, checkpoint: str | Path | None = None,
                    model_config: dict | None = None) -> tuple[Path | None, dict]:
    """(checkpoint, model config) of forecaster ``name`` under the named ``protocol``
    (``ogmbench.models.frames.PROTOCOLS``): the checkpoint shipped for it under that protocol;
    for a model without weights, the protocol's fields as its config (uncalibrated).

    :raises ForecasterError: unknown protocol, or a ``checkpoint`` given too (a checkpoint
        declares its own protocol), or a model that moves its own forecast.
    :raises CheckpointError: a learned model with no checkpoint shipped under ``protocol``.
    """
    from ogmbench.models.frames import PROTOCOLS
    from ogmbench.models.registry import create_forecaster, shipped_checkpoint

    if protocol not in PROTOCOLS:
        raise ForecasterError(f"--protocol: one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    if checkpoint is not None:
        raise ForecasterError("--protocol picks a shipped checkpoint; a --checkpoint declares "
                              "its own protocol (give one of the two)")
    shipped = shipped_checkpoint(name, protocol)
    if shipped is not None:
        return resolve_checkpoint(name, None, protocol)[0], dict(model_config or {})
    config = {**PROTOCOLS[protocol].to_config(), **(model_config or {})}
    create_forecaster(name, **config)  # refuses a learned model (no weights) below, a double move here
    resolve_checkpoint(name, None, protocol)
    return None, config


def evaluate_model(name: str, store: str | Path, config: EvalConfig | None = None, *,
                   checkpoint: str | Path | None = None, out: str | Path = "results.json",
                   model_config: dict | None = None, progress: bool = True,
                   command: list[str] | None = None, wait: bool = False) -> Path:
    """Evaluate the installed forecaster ``name`` on ``store``: from ``checkpoint`` if given,
    else from the checkpoint shipped with the model; a learned model with neither is refused
    (``CheckpointError``, see ``ogmbench.models.registry.resolve_checkpoint``).

    :param wait: wait for a build that holds the store instead of failing at once.
    :return: Path of the results JSON written.
    """
    config = config or EvalConfig()
    with open_for_reading(store, wait=wait) as store_obj:
        checkpoint, _ = resolve_checkpoint(name, checkpoint)
        model, ckpt = load_forecaster(name, grid=store_obj.grid, checkpoint=checkpoint,
                                      **(model_config or {}))
        recorded = {**(ckpt.config if ckpt else {}), **(model_config or {})}
        evaluate(model, store_obj, config, out=out, checkpoint=ckpt, model_config=recorded,
                 progress=progress, command=command)
    return Path(out)
