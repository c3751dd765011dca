"""cv-warp: the last observed grid moved by the ego's own extrapolated motion (0 parameters).

Every grid is ego-centric and heading-aligned, so most of what changes between frames is the
world sliding past a moving ego. cv-warp estimates the ego's speed ``v`` and yaw rate ``w`` from
the past poses (``ego_pose`` input), extrapolates the ego along a circular arc of curvature
``w / v``, and resamples the last past OGM into each predicted future ego frame: bilinear on
probabilities, and cells that come into view from outside the grid are 0.5 (unknown) by
default. ``fill="edge"`` gives them the value of the nearest edge cell of the last grid instead
(OpenCV's replicated border): a guess that the world at the edge goes on, which IS rewards at
3 s (docs/results.md, "What the bar of issue 10 asks for").

Motion models (``motion``), all moving along the arc and differing in how far the ego gets by
time ``tau`` after the last past frame (``g(tau)``: the elapsed "effective" time; arc length
``v * g``, heading ``w * g``):

- ``"static"``: ``g = 0`` (the last frame unchanged; equals ``last-frame``);
- ``"cv"``: straight line at constant speed, yaw rate ignored (``w = 0``, ``g = tau``);
- ``"ctrv"``: constant speed and turn rate (``g = tau``);
- ``"damped"``: speed and yaw rate decay as ``exp(-tau / damping_s)``
  (``g = damping_s * (1 - exp(-tau / damping_s))``);
- ``"ca"``: constant acceleration ``a`` along the arc (fitted over the past), stopping at zero
  speed (``g = tau + a tau^2 / (2 v)``, held once the speed reaches 0).

The default (``damped``, ``history=1``, ``damping_s=1.0``) was chosen on the val split by
measurement: the lowest IS_5->30 among the candidates whose IS_5->15 is below last-frame's (see
``docs/results.md``, "cv-warp", for every candidate's figures).
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from ogmbench.forecaster import ForecasterError
from ogmbench.grid import GridSpec

MOTION_MODELS = ("static", "cv", "ctrv", "damped", "ca")
FILLS = ("unknown", "edge")  # value of the cells that enter the grid: 0.5, or the nearest edge cell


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
        grid = self.grid if self.grid.shape == (h, w) else GridSpec(h, w, self.grid.resolution)
        tau = self.frame_period_s * np.arange(1, horizon + 1)
        out = np.empty((b, 1, horizon, h, w), np.float32)
        for i in range(b):
            future = future_poses(poses[i], stamps[i], tau, self.motion, self.history,
                                  self.damping_s)
            warp_into_frames(last[i], future, grid, out[i, 0], self.fill)
        return torch.from_numpy(out).to(batch["ogm"].device)


def estimate_motion(poses: np.ndarray, timestamp_us: np.ndarray, history: int
                    ) -> tuple[float, float, float]:
    """Speed, yaw rate and acceleration from past poses in the last past frame.

    Speed and yaw rate are those of the arc from pose ``P-1-n`` to the last pose
    (``n = min(history, P-1)``); acceleration is the change between the speeds of the first and
    second halves of the P-1 past steps (0 with fewer than 2 steps).

    :param poses: <np.float64: P, 3> (x, y, yaw), last row (0, 0, 0).
    :param timestamp_us: <np.int64: P>.
    :return: (v m/s, w rad/s, a m/s^2); v < 0 when the ego reverses.
    """
    p = len(poses)
    if p < 2:
        return 0.0, 0.0, 0.0
    n = min(history, p - 1)
    v, w = _arc_speed(poses[p - 1 - n], poses[p - 1], (timestamp_us[p - 1] - timestamp_us[p - 1 - n]) * 1e-6)
    a = 0.0
    if p >= 3:
        mid = (p - 1) // 2
        v0, _ = _arc_speed(poses[0], poses[mid], (timestamp_us[mid] - timestamp_us[0]) * 1e-6)
        v1, _ = _arc_speed(poses[mid], poses[p - 1], (timestamp_us[p - 1] - timestamp_us[mid]) * 1e-6)
        # the two speeds are means over their spans, whose centres lie half the total apart
        span = 0.5 * (timestamp_us[p - 1] - timestamp_us[0]) * 1e-6
        a = (v1 - v0) / span if span > 0 else 0.0
    return v, w, a


def _arc_speed(start: np.ndarray, end: np.ndarray, dt: float) -> tuple[float, float]:
    """Signed speed along, and yaw rate of, the circular arc from pose ``start`` to ``end``."""
    if dt <= 0:
        return 0.0, 0.0
    dx, dy = end[0] - start[0], end[1] - start[1]
    dyaw = math.atan2(math.sin(end[2] - start[2]), math.cos(end[2] - start[2]))
    chord = math.hypot(dx, dy)
    half = 0.5 * dyaw
    arc = chord if abs(half) < 1e-9 else chord * half / math.sin(half)  # arc length from chord
    heading = start[2] + half  # a chord points along the mean heading of its arc
    forward = dx * math.cos(heading) + dy * math.sin(heading)
    return math.copysign(arc, forward) / dt, dyaw / dt


def future_poses(poses: np.ndarray, timestamp_us: np.ndarray, tau: np.ndarray, motion: str,
                 history: int = 1, damping_s: float = 1.0) -> np.ndarray:
    """Extrapolated ego poses at times ``tau`` after the last past frame, in the last past frame.

    :param poses: <np.float64: P, 3>; timestamp_us <np.int64: P>; tau <np.float64: F> seconds.
    :return: <np.float64: F, 3> (x, y, yaw).
    """
    v, w, a = estimate_motion(poses, timestamp_us, history)
    tau = np.asarray(tau, dtype=np.float64)
    if motion == "static":
        g = np.zeros_like(tau)
    elif motion == "cv":
        g, w = tau, 0.0
    elif motion == "ctrv":
        g = tau
    elif motion == "damped":
        g = damping_s * (1.0 - np.exp(-tau / damping_s))
    elif motion == "ca":
        if abs(v) < 1e-6 or a * v >= 0:  # standing, or speeding up (no stop ahead)
            g = tau + (0.5 * a / v * tau ** 2 if abs(v) >= 1e-6 else 0.0)
        else:  # slowing down: stop when the speed reaches zero and stay there
            stop = -v / a
            t = np.minimum(tau, stop)
            g = t + 0.5 * a / v * t ** 2
    else:
        raise ValueError(f"unknown motion model {motion!r}")
    s, yaw = v * g, w * g  # arc length and heading change
    # position on the arc: s * (sin(yaw), 1 - cos(yaw)) / yaw, with the straight-line limit
    small = np.abs(yaw) < 1e-9
    safe = np.where(small, 1.0, yaw)
    x = np.where(small, s, s * np.sin(safe) / safe)
    y = np.where(small, 0.5 * s * yaw, s * (1.0 - np.cos(safe)) / safe)
    return np.stack([x, y, yaw], axis=1)


def warp_into_frames(ogm: np.ndarray, last_from_future: np.ndarray, grid: GridSpec,
                     out: np.ndarray, fill: str = "unknown") -> np.ndarray:
    """Resample one grid into several moved ego frames (bilinear; unseen cells 0.5 or the edge).

    Target cell (row, col) of frame t has its centre at ego-frame point q of frame t; the value
    is the source grid bilinearly interpolated at ``last_from_future[t] @ q``. An interpolation
    neighbour outside the source is 0.5 (``fill="unknown"``) or the source's nearest edge cell
    (``fill="edge"``). Same geometry as
    ``ogmbench.fusion.warp_bilinear`` (checked against it in the tests); OpenCV's warpAffine
    does the sampling because it is faster for this one-channel case (3.4x in one side-by-side
    run of ``ogmbench bench evaluation``; its sub-cell positions are quantised to 1/32 cell).

    :param ogm: <np.float32: H, W> probabilities.
    :param last_from_future: <np.float64: F, 3> poses (x, y, yaw) of the future frames in the
        frame of ``ogm``.
    :param out: <np.float32: F, H, W> written in place and returned.
    :param fill: One of ``FILLS``.
    """
    if fill not in FILLS:
        raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
    border = cv2.BORDER_CONSTANT if fill == "unknown" else cv2.BORDER_REPLICATE
    h, w = grid.shape
    cu, cv = w / 2 - 0.5, h / 2 - 0.5  # cell centres: x / res = col - cu, y / res = cv - row
    m = np.empty((2, 3), np.float64)
    for t, (x, y, yaw) in enumerate(last_from_future):
        c, s = math.cos(yaw), math.sin(yaw)
        tx, ty = x / grid.resolution, y / grid.resolution
        # target centre (u, v) = (col - cu, cv - row) -> last frame (c u - s v + tx, s u + c v + ty)
        # -> source (col', row') = (u' + cu, cv - v'): an affine map of (col, row)
        m[0, 0], m[0, 1], m[0, 2] = c, s, cu + tx - c * cu - s * cv
        m[1, 0], m[1, 1], m[1, 2] = -s, c, cv - ty + s * cu - c * cv
        cv2.warpAffine(ogm, m, (w, h), dst=out[t],
                       flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                       borderMode=border, borderValue=0.5)
    return out
