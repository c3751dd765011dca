"""What defines an evaluation run besides the model and the store (:class:`EvalConfig`), and the
names of its figures (``IS_5->30``, ``5->30``).

The protocol itself, exactly, is in ``docs/evaluation.md`` and :mod:`ogmbench.evaluation.evaluate`.
"""
from __future__ import annotations

from dataclasses import dataclass

from ogmbench.data.agent_boxes import FAST_SPEED, MOVING_SPEED
from ogmbench.evaluation import agent_metrics, metrics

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
    :param seed: Seeds torch, numpy and Python's RNG before the first batch, and the bootstrap.
    :param is_horizons: Frames h of the ``IS_P->h`` means.
    :param acc_frame: Future frame (1-based) at which Acc is measured.
    :param occupied_threshold: p >= this is occupied (IS classes and Acc).
    :param free_threshold: p < this is free (IS classes).
    :param empty_class_rule: How IS scores a class missing from a grid (see metrics notes).
    :param bootstrap_resamples: Scene resamples of the block-bootstrap standard errors.
    :param device: torch device for the model.
    :param num_workers: DataLoader workers reading windows.
    :param label: Row name in the leaderboard (default: the model name).
    :param agent_metrics: Score the agent metrics when the store has ground-truth boxes (off:
        the run is as before format 3, e.g. to time what they cost).
    :param motion_metrics: Score the displacement errors of the model's motion field at
        ``motion_horizon_s`` (``ogmbench.models.motion``) when the model exposes one
        (``motion_field``) and the store has boxes.
    :param motion_horizon_s: Seconds after the last past frame (a whole number of frames
        within ``future``).
    :param shard: ``(i, n)``: score only the i-th of n contiguous blocks of the split's scenes
        (1-based; ``ogmbench.evaluation.shards``); the results file then carries what a merge needs.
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
    bootstrap_resamples: int = 1000
    device: str = "cpu"
    num_workers: int = 0
    label: str | None = None
    agent_metrics: bool = True
    motion_metrics: bool = True
    motion_horizon_s: float = 1.0
    shard: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.shard is not None:
            i, n = self.shard
            if not (isinstance(i, int) and isinstance(n, int) and 1 <= i <= n):
                raise ValueError(f"shard must be (i, n) with 1 <= i <= n, got {self.shard!r}")
            if self.max_windows is not None:
                raise ValueError("a shard scores whole scenes: max_windows cannot be combined "
                                 "with shard")
        if self.samples < 1 or self.batch_size < 1 or self.bootstrap_resamples < 2:
            raise ValueError("samples and batch_size must be positive, bootstrap_resamples >= 2")
        bad = [h for h in self.is_horizons if not 1 <= h <= self.future]
        if bad or not 1 <= self.acc_frame <= self.future:
            raise ValueError(f"IS horizons {list(self.is_horizons)} and acc_frame {self.acc_frame} "
                             f"must lie in 1..future={self.future}")
        frames = self.motion_horizon_s * 10
        if abs(frames - round(frames)) > 1e-9 or not 1 <= round(frames) <= self.future:
            raise ValueError(f"motion_horizon_s {self.motion_horizon_s} must be a whole number "
                             f"of 0.1 s frames within future={self.future}")

    @property
    def motion_frames(self) -> int:
        """Frames after the last past frame of ``motion_horizon_s``."""
        return int(round(self.motion_horizon_s * 10))

    def metric_options(self) -> dict:
        return {"occupied_threshold": self.occupied_threshold,
                "free_threshold": self.free_threshold,
                "empty_class_rule": self.empty_class_rule}


def is_key(past: int, horizon: int) -> str:
    """Name of the IS mean over future frames 1..horizon, e.g. ``IS_5->30``."""
    return f"IS_{past}->{horizon}"


def horizon_key(past: int, horizon: int) -> str:
    """Name of a mean over future frames 1..horizon of another metric, e.g. ``5->30``."""
    return f"{past}->{horizon}"


AGENT_THRESHOLDS = {
    "moving_speed_m_s": MOVING_SPEED, "fast_speed_m_s": FAST_SPEED,
    "keep_share": agent_metrics.KEEP_SHARE, "box_margin_cells": agent_metrics.BOX_MARGIN_CELLS,
    "visible": "at least one truth-occupied cell inside the box",
    "box_cells": "cells whose centre lies inside the box footprint grown by box_margin_cells "
                 "cells on every side (else the centre's cell)"}
