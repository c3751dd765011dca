"""cv-warp: the last observed grid moved by the ego's own extrapolated motion (0 parameters).

Every grid is ego-centric and heading-aligned, so most of what changes between frames is the
world sliding past a moving ego. cv-warp estimates the ego's speed ``v`` and yaw rate ``w`` from
the past poses (``ego_pose`` input), extrapolates the ego along a circular arc of curvature
``w / v``, and resamples the last past OGM into each predicted future ego frame: bilinear on
probabilities, and cells that come into view from outside the grid are 0.5 (unknown) by
default. ``fill="edge"`` gives them the value of the nearest edge cell of the last grid instead
(OpenCV's replicated border): a guess that the world at the edge goes on, which IS rewards at
3 s (docs/results.md, "Reference: the last frame moved by the ego's motion").

Motion models (``motion``) and fills (``fill``) are those of ``ogmbench.models.ego_motion``.

The default (``damped``, ``history=1``, ``damping_s=1.0``) was chosen on the val split by
measurement: the lowest IS_5->30 among the candidates whose IS_5->15 is below last-frame's.
"""
from __future__ import annotations

import numpy as np
import torch

from ogmbench.grid import GridSpec
from ogmbench.models.ego_motion import (FILLS, MOTION_MODELS, estimate_motion, future_poses,
                                        into_future_frames, warp_into_frames)
from ogmbench.models.registry import ForecasterError

__all__ = ["CvWarp", "FILLS", "MOTION_MODELS", "estimate_motion", "future_poses",
           "warp_into_frames"]


class CvWarp(torch.nn.Module):
    """Last past OGM warped into each future ego frame by extrapolated ego motion.

    :param grid: Grid of the store (its resolution converts metres to cells).
    :param motion: One of ``MOTION_MODELS`` (see the module docstring).
    :param history: Past steps the speed and yaw rate are estimated over (1..P-1).
    :param damping_s: Time constant of ``"damped"``, seconds.
    :param frame_period_s: Time between future frames (the windows are 10 Hz).
    :param fill: One of ``FILLS``: what the cells that come into view from outside the grid hold.
    """

    name = "cv-warp"
    stochastic = False
    inputs = ("ogm", "ego_pose")

    def __init__(self, grid: GridSpec | None = None, motion: str = "damped", history: int = 1,
                 damping_s: float = 1.0, frame_period_s: float = 0.1, fill: str = "unknown"):
        super().__init__()
        if motion not in MOTION_MODELS:
            raise ForecasterError(f"cv-warp motion must be one of {MOTION_MODELS}, got {motion!r}")
        if fill not in FILLS:
            raise ForecasterError(f"cv-warp fill must be one of {FILLS}, got {fill!r}")
        if int(history) < 1 or not damping_s > 0 or not frame_period_s > 0:
            raise ForecasterError("cv-warp needs history >= 1, damping_s > 0 and frame_period_s > 0")
        self.grid = grid or GridSpec()
        self.motion = motion
        self.history = int(history)
        self.damping_s = float(damping_s)
        self.frame_period_s = float(frame_period_s)
        self.fill = fill

    def predict(self, batch: dict[str, torch.Tensor], horizon: int,
                num_samples: int = 1) -> torch.Tensor:
        """:param batch: ``ogm`` <torch.float32: B, P, H, W>, ``ego_pose`` <torch.float32: B, P, 3>
            (past poses in the last past ego frame), ``timestamp_us`` <torch.int64: B, P>.
        :return: <torch.float32: B, 1, horizon, H, W>."""
        last = batch["ogm"][:, -1].detach().cpu().numpy().astype(np.float32, copy=False)
        poses = batch["ego_pose"].detach().cpu().numpy().astype(np.float64)
        stamps = batch["timestamp_us"].detach().cpu().numpy()
        b, h, w = last.shape
        grid = self.grid.with_shape(h, w)
        tau = self.frame_period_s * np.arange(1, horizon + 1)
        out = np.empty((b, 1, horizon, h, w), np.float32)
        for i in range(b):
            into_future_frames(last[i][None], poses[i], stamps[i], tau, grid, out[i, 0],
                               self.motion, self.history, self.damping_s, self.fill)
        return torch.from_numpy(out).to(batch["ogm"].device)
