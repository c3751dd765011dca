"""The common evaluator (DESIGN.md §4): one protocol for every forecaster, one results JSON a run.

Protocol, exactly (see ``docs/evaluation.md``):

- windows of P = 5 past and F = 30 future frames of the asked split (``ogmbench.windows``), in
  their deterministic order, stride 1 unless asked; ``max_windows`` keeps the first n;
- the model sees ``batch["past"]`` only (OGMs, timestamps and, when it asks, camera/map of the
  past frames); the evaluator also checks every past timestamp precedes every future one;
- IS per future frame t = 1..F (``ogmbench.metrics.image_similarity``, batched);
  ``IS_5->15`` of a window is its mean over t = 1..15, ``IS_5->30`` over t = 1..30;
- ``Acc`` is ``ogmbench.metrics.occupied_accuracy`` at t = 30; a window whose truth at t = 30 has
  no occupied cell is left out of Acc's mean and counted;
- stochastic models draw K samples (default 10); per window the sample with the lowest mean IS
  over t = 1..F is the best-of-K sample, and all its metrics (IS curve, parts, Acc) are that
  sample's; the mean over the K samples of each per-window metric is reported beside it;
- reported: mean and standard error over windows (SE = sample std / sqrt(n)), per-frame curves,
  per-class IS parts, latency of ``predict`` per window (median, p90 over batches), parameters.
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, SequentialSampler
from tqdm import tqdm

import ogmbench
from ogmbench import metrics
from ogmbench.forecaster import (Checkpoint, Forecaster, ForecasterError, check_forecaster,
                                 count_parameters, load_forecaster)
from ogmbench.store import OgmStore
from ogmbench.windows import WindowConfig, WindowDataset

RESULTS_FORMAT = "ogmbench-results"
RESULTS_FORMAT_VERSION = 1
IS_CLASSES = metrics.CLASS_NAMES  # order of the per-class parts: occupied, occluded, free


@dataclass(frozen=True)
class EvalConfig:
    """Everything that defines an evaluation run besides the model and the store.

    :param split: Scene split to evaluate on.
    :param past: P, observed frames.
    :param future: F, predicted frames; best-of-K selects over frames 1..F.
    :param stride: Frames between window starts.
    :param samples: K, samples drawn from a stochastic model (deterministic ones give 1).
    :param batch_size: Windows per ``predict`` call.
    :param max_windows: Evaluate only the first n windows (None: all).
    :param seed: Seeds torch, numpy and Python's RNG before the first batch.
    :param is_horizons: Frames h of the ``IS_P->h`` means.
    :param acc_frame: Future frame (1-based) at which Acc is measured.
    :param occupied_threshold: p >= this is occupied (IS classes and Acc).
    :param free_threshold: p < this is free (IS classes).
    :param empty_class_rule: How IS scores a class missing from a grid (see metrics notes).
    :param device: torch device for the model.
    :param num_workers: DataLoader workers reading windows.
    :param label: Row name in the leaderboard (default: the model name).
    """

    split: str = "test"
    past: int = 5
    future: int = 30
    stride: int = 1
    samples: int = 10
    batch_size: int = 16
    max_windows: int | None = None
    seed: int = 0
    is_horizons: tuple[int, ...] = (15, 30)
    acc_frame: int = 30
    occupied_threshold: float = 0.85
    free_threshold: float = 0.20
    empty_class_rule: str = "reference"
    device: str = "cpu"
    num_workers: int = 0
    label: str | None = None

    def __post_init__(self) -> None:
        if self.samples < 1 or self.batch_size < 1:
            raise ValueError("samples and batch_size must be positive")
        bad = [h for h in self.is_horizons if not 1 <= h <= self.future]
        if bad or not 1 <= self.acc_frame <= self.future:
            raise ValueError(f"IS horizons {list(self.is_horizons)} and acc_frame {self.acc_frame} "
                             f"must lie in 1..future={self.future}")

    def metric_options(self) -> dict:
        return {"occupied_threshold": self.occupied_threshold,
                "free_threshold": self.free_threshold,
                "empty_class_rule": self.empty_class_rule}


def is_key(past: int, horizon: int) -> str:
    """Name of the IS mean over future frames 1..horizon, e.g. ``IS_5->30``."""
    return f"IS_{past}->{horizon}"


# --------------------------------------------------------------------------------------------
# Per-window scores
# --------------------------------------------------------------------------------------------

def frame_scores(pred: np.ndarray, truth: np.ndarray, config: EvalConfig
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IS per frame and class, and Acc at ``config.acc_frame``, for every sample.

    :param pred: <np.float32: B, K, F, H, W> predicted probabilities.
    :param truth: <np.float32: B, F, H, W> ground truth.
    :return: (is_total <np.float64: B, K, F>, is_parts <np.float64: B, K, F, 3> in
        ``IS_CLASSES`` order, acc <np.float64: B, K> NaN where truth has no occupied cell).
    """
    b, k, f, h, w = pred.shape
    opts = config.metric_options()
    truth_frames = np.ascontiguousarray(truth.reshape(b * f, h, w))
    totals = np.empty((b, k, f))
    parts = np.empty((b, k, f, len(IS_CLASSES)))
    for s in range(k):  # one sample at a time keeps memory at one (B*F, H, W) stack
        total, by_class = _image_similarity_parts(
            np.ascontiguousarray(pred[:, s].reshape(b * f, h, w)), truth_frames, opts)
        totals[:, s] = total.reshape(b, f)
        parts[:, s] = by_class.reshape(b, f, len(IS_CLASSES))
    t = config.acc_frame - 1
    acc_pred = np.ascontiguousarray(pred[:, :, t].reshape(b * k, h, w))
    acc_truth = np.ascontiguousarray(np.repeat(truth[:, t], k, axis=0))
    acc = np.asarray(metrics.occupied_accuracy(acc_pred, acc_truth,
                                               occupied_threshold=config.occupied_threshold),
                     dtype=np.float64).reshape(b, k)
    return totals, parts, acc


def _image_similarity_parts(pred: np.ndarray, truth: np.ndarray, opts: dict
                            ) -> tuple[np.ndarray, np.ndarray]:
    """``metrics.image_similarity(per_class=True)`` of two stacks.

    :return: (total <np.float64: N>, parts <np.float64: N, 3> in ``IS_CLASSES`` order).
    """
    total, parts = metrics.image_similarity(pred, truth, per_class=True, **opts)
    parts = np.asarray(parts, dtype=np.float64).reshape(len(pred), len(IS_CLASSES))
    return np.asarray(total, dtype=np.float64).reshape(len(pred)), parts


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
    acc_best: list = field(default_factory=list)
    acc_mean: list = field(default_factory=list)

    def add(self, scenes, starts, is_total, is_parts, acc) -> None:
        """:param is_total: <B, K, F>; is_parts: <B, K, F, 3>; acc: <B, K>."""
        scores = is_total.mean(axis=2)  # (B, K): the best-of-K criterion
        best = np.argmin(scores, axis=1)  # first minimum on ties
        rows = np.arange(len(best))
        self.scene += list(scenes)
        self.start += [int(s) for s in starts]
        self.best_sample += best.tolist()
        self.sample_scores += list(scores)
        self.is_best += list(is_total[rows, best])
        self.is_mean += list(is_total.mean(axis=1))
        self.parts_best += list(is_parts[rows, best])
        self.parts_mean += list(is_parts.mean(axis=1))
        self.acc_best += acc[rows, best].tolist()
        # NaN truth-side for every sample at once, so the mean stays NaN exactly there.
        self.acc_mean += acc.mean(axis=1).tolist()


def mean_and_se(values: np.ndarray) -> dict:
    """Mean and standard error (std with ddof=1 over sqrt(n)) over windows; NaNs left out.

    :return: {"mean", "se", "n"}; None where undefined (n = 0, or n = 1 for se).
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    n = int(v.size)
    mean = float(v.mean()) if n else None
    se = float(v.std(ddof=1) / math.sqrt(n)) if n > 1 else None
    return {"mean": mean, "se": se, "n": n}


def summarize(is_frames: np.ndarray, is_parts: np.ndarray, acc: np.ndarray,
              config: EvalConfig) -> dict:
    """Summary of one selection (best-of-K or mean over samples).

    :param is_frames: <np.float64: N, F>; is_parts: <N, F, 3>; acc: <N> (NaN = left out).
    """
    out: dict[str, Any] = {}
    for h in config.is_horizons:
        out[is_key(config.past, h)] = mean_and_se(is_frames[:, :h].mean(axis=1))
    acc_stats = mean_and_se(acc)
    acc_stats["left_out"] = int(np.sum(~np.isfinite(acc)))
    acc_stats["frame"] = config.acc_frame
    out["Acc"] = acc_stats
    out["IS_parts"] = {
        name: {is_key(config.past, h): mean_and_se(is_parts[:, :h, c].mean(axis=1))
               for h in config.is_horizons}
        for c, name in enumerate(IS_CLASSES)}
    out["IS_per_frame"] = {
        "frame": list(range(1, is_frames.shape[1] + 1)),
        "seconds": [round(0.1 * t, 1) for t in range(1, is_frames.shape[1] + 1)],
        "mean": is_frames.mean(axis=0).tolist(),
        "se": (is_frames.std(axis=0, ddof=1) / math.sqrt(len(is_frames))).tolist()
        if len(is_frames) > 1 else None,
    }
    out["IS_parts_per_frame"] = {name: is_parts[:, :, c].mean(axis=0).tolist()
                                 for c, name in enumerate(IS_CLASSES)}
    return out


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
    arr = pred.detach().cpu().numpy()
    lo, hi = float(arr.min()), float(arr.max())  # NaN propagates into both
    if not (-1e-6 <= lo and hi <= 1 + 1e-6):
        raise ForecasterError(f"{model.name}.predict returned values outside [0, 1] or not finite "
                              f"(min {lo}, max {hi})")
    return np.clip(arr, 0.0, 1.0) if lo < 0 or hi > 1 else arr


def _machine(device: str) -> dict:
    info = {"platform": platform.platform(), "machine": platform.machine(),
            "processor": platform.processor(), "cpu_count": os.cpu_count(),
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


def evaluate(model: Forecaster, store: OgmStore | str | Path, config: EvalConfig | None = None,
             *, out: str | Path | None = None, checkpoint: Checkpoint | None = None,
             model_config: dict | None = None, progress: bool = True,
             command: list[str] | None = None) -> dict:
    """Run the protocol for ``model`` on a store; return the results dict (written to ``out``).

    :param model: Any object following the ``Forecaster`` protocol.
    :param checkpoint: The checkpoint loaded into ``model``, recorded (path, SHA-256).
    :param model_config: Constructor keywords, recorded.
    :return: The results dict (see ``docs/evaluation.md``, "Results JSON").
    """
    config = config or EvalConfig()
    check_forecaster(model)
    store = store if isinstance(store, OgmStore) else OgmStore.open(store)
    wcfg = WindowConfig(past=config.past, future=config.future, stride=config.stride,
                        camera="camera" in model.inputs, map="map" in model.inputs)
    dataset = WindowDataset(store, config.split, wcfg, max_windows=config.max_windows)
    # Batches are built whole by the dataset (numpy, zero-copy to torch): see
    # WindowDataset.__getitem__ for why not torch's collate.
    loader = DataLoader(dataset, batch_size=None, num_workers=config.num_workers,
                        sampler=BatchSampler(SequentialSampler(dataset), config.batch_size,
                                             drop_last=False))
    k = config.samples if model.stochastic else 1
    hw = store.grid.shape
    if isinstance(model, torch.nn.Module):
        model.to(config.device).eval()
    torch.manual_seed(config.seed)
    np.random.seed(config.seed % 2**32)

    gathered = _Accumulator()
    latencies_ms, predict_s, metric_s = [], 0.0, 0.0
    t_run = time.perf_counter()
    with tqdm(total=len(dataset), unit="window", desc=f"evaluate {model.name}",
              disable=not progress, file=sys.stderr) as bar:
        for batch in loader:
            past = batch["past"]
            future_ts = batch["future"]["timestamp_us"]
            # The model gets past frames only; a window whose past reaches its future is a bug.
            past_end = past["timestamp_us"].max(dim=1).values
            if not bool((past_end < future_ts.min(dim=1).values).all()):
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
            is_total, is_parts, acc = frame_scores(pred, batch["future"]["ogm"].numpy(), config)
            metric_s += time.perf_counter() - t0
            gathered.add(batch["scene"], batch["start"].tolist(), is_total, is_parts, acc)
            bar.update(b)
    total_s = time.perf_counter() - t_run

    n = len(gathered.scene)
    is_best, is_mean = np.stack(gathered.is_best), np.stack(gathered.is_mean)
    parts_best, parts_mean = np.stack(gathered.parts_best), np.stack(gathered.parts_mean)
    acc_best, acc_mean = np.asarray(gathered.acc_best), np.asarray(gathered.acc_mean)
    # The first batch carries one-off costs (allocation, JIT, cudnn autotune): left out when
    # there are others.
    timed = latencies_ms[1:] if len(latencies_ms) > 1 else latencies_ms
    windows = [[s, st] for s, st in zip(gathered.scene, gathered.start)]
    windows_sha = hashlib.sha256(json.dumps(windows).encode()).hexdigest()
    store_path = str(Path(store.path).resolve())
    label = config.label or model.name

    results = {
        "format": RESULTS_FORMAT,
        "format_version": RESULTS_FORMAT_VERSION,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "label": label,
        "model": {
            "name": model.name, "stochastic": bool(model.stochastic),
            "inputs": list(model.inputs), "parameters": count_parameters(model),
            "config": {k_: _jsonable(v) for k_, v in (model_config or {}).items()},
            "checkpoint": str(Path(checkpoint.path).resolve()) if checkpoint else None,
            "checkpoint_sha256": checkpoint.sha256 if checkpoint else None,
        },
        "store": {"path": store_path, "attrs": _jsonable(store.attrs),
                  "grid": store.grid.to_dict(), "scenes": list(dataset.scene_order)},
        "split": config.split,
        "protocol": {
            "past": config.past, "future": config.future, "stride": config.stride,
            "is_horizons": list(config.is_horizons), "acc_frame": config.acc_frame,
            "samples_requested": config.samples, "K": k,
            "selection": f"best-of-K: per window the sample with the lowest mean IS over future "
                         f"frames 1..{config.future}",
            "occupied_threshold": config.occupied_threshold,
            "free_threshold": config.free_threshold,
            "empty_class_rule": config.empty_class_rule,
            "max_windows": config.max_windows, "batch_size": config.batch_size,
            "seed": config.seed,
        },
        "windows": {"count": n, "sha256": windows_sha,
                    "acc_counted": int(np.isfinite(acc_best).sum()),
                    "acc_left_out": int((~np.isfinite(acc_best)).sum())},
        "metrics": {
            "best_of_k": summarize(is_best, parts_best, acc_best, config),
            "sample_mean": summarize(is_mean, parts_mean, acc_mean, config),
        },
        "latency_ms_per_window": {
            "median": float(np.median(timed)), "p90": float(np.percentile(timed, 90)),
            "batches_timed": len(timed), "first_batch_excluded": len(latencies_ms) > 1,
            "batch_size": config.batch_size, "device": config.device,
            "note": "predict() wall time of a batch divided by its windows",
        },
        "timing": {"total_s": total_s, "predict_s": predict_s, "metric_s": metric_s,
                   "windows_per_s": n / total_s if total_s > 0 else None},
        "per_window": {
            "scene": gathered.scene, "start": gathered.start, "best_sample": gathered.best_sample,
            **{is_key(config.past, h) + "_best": is_best[:, :h].mean(axis=1).tolist()
               for h in config.is_horizons},
            **{is_key(config.past, h) + "_sample_mean": is_mean[:, :h].mean(axis=1).tolist()
               for h in config.is_horizons},
            "Acc_best": _nan_to_none(acc_best), "Acc_sample_mean": _nan_to_none(acc_mean),
            "sample_scores": [np.asarray(s).tolist() for s in gathered.sample_scores],
        },
        "ogmbench_version": ogmbench.__version__,
        "machine": _machine(config.device),
        "command": command,
    }
    results = _finite_json(results)
    if out is not None:
        write_results(results, out)
    return results


def _nan_to_none(values: np.ndarray) -> list:
    return [None if not math.isfinite(v) else float(v) for v in np.asarray(values, dtype=float)]


def _finite_json(value: Any) -> Any:
    """Replace NaN/inf floats by None: strict JSON has no NaN."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_json(v) for v in value]
    return value


def write_results(results: dict, path: str | Path) -> Path:
    """Write a results dict as JSON (atomically: a crash never leaves half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(results, indent=1, allow_nan=False))
    tmp.replace(path)
    return path


class ResultsFormatError(ValueError):
    """A results file that is not ogmbench results of the format this version reads."""


def read_results(path: str | Path) -> dict:
    """Load a results JSON and check its format version.

    :raises ResultsFormatError: one line naming the file and what is wrong.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ResultsFormatError(f"{path}: results file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResultsFormatError(f"{path}: not a JSON results file ({type(exc).__name__})") \
            from None
    if not isinstance(data, dict) or data.get("format") != RESULTS_FORMAT:
        raise ResultsFormatError(f"{path}: not an ogmbench results file (no "
                                 f"'format': {RESULTS_FORMAT!r})")
    version = data.get("format_version")
    if version != RESULTS_FORMAT_VERSION:
        raise ResultsFormatError(f"{path}: results format version {version!r}; this ogmbench "
                                 f"{ogmbench.__version__} reads version {RESULTS_FORMAT_VERSION} "
                                 "(re-run `ogmbench evaluate`)")
    return data


def evaluate_model(name: str, store: str | Path, config: EvalConfig | None = None, *,
                   checkpoint: str | Path | None = None, out: str | Path = "results.json",
                   model_config: dict | None = None, progress: bool = True,
                   command: list[str] | None = None) -> Path:
    """Evaluate the installed forecaster ``name`` (optionally from ``checkpoint``) on ``store``.

    :return: Path of the results JSON written.
    """
    config = config or EvalConfig()
    store_obj = OgmStore.open(store)
    model, ckpt = load_forecaster(name, grid=store_obj.grid, checkpoint=checkpoint,
                                  **(model_config or {}))
    recorded = {**(ckpt.config if ckpt else {}), **(model_config or {})}
    evaluate(model, store_obj, config, out=out, checkpoint=ckpt, model_config=recorded,
             progress=progress, command=command)
    return Path(out)
