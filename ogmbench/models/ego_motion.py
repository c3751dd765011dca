"""The ego's own motion: extrapolated from its past poses, and grids resampled into moved frames.

Used by the warping baselines (cv-warp: the last grid moved by the extrapolated motion;
flow-warp, cv-agents, motionnet) and by the shared ``frame="last_past"`` protocol path of
every model (``ogmbench.models.frames``). Poses are planar (x, y, yaw) in metres and radians,
in the frame of the last past frame unless said otherwise.

Motion models (``future_poses``), all moving along a circular arc of curvature ``w / v`` and
differing in how far the ego gets by time ``tau`` after the last past frame (``g(tau)``: the
elapsed "effective" time; arc length ``v * g``, heading ``w * g``):

- ``"static"``: ``g = 0``;
- ``"cv"``: straight line at constant speed, yaw rate ignored (``w = 0``, ``g = tau``);
- ``"ctrv"``: constant speed and turn rate (``g = tau``);
- ``"damped"``: speed and yaw rate decay as ``exp(-tau / damping_s)``
  (``g = damping_s * (1 - exp(-tau / damping_s))``);
- ``"ca"``: constant acceleration ``a`` along the arc (fitted over the past), stopping at zero
  speed (``g = tau + a tau^2 / (2 v)``, held once the speed reaches 0).

Fills (``FILLS``) of the cells that come into view from outside the source grid: ``"unknown"``
(0.5) or ``"edge"`` (the source's nearest edge cell, OpenCV's replicated border: a guess that
the world at the edge goes on).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from ogmbench import libm
from ogmbench.grid import GridSpec

MOTION_MODELS = ("static", "cv", "ctrv", "damped", "ca")
FILLS = ("unknown", "edge")


def invert_poses(poses: np.ndarray) -> np.ndarray:
    """Planar poses of frame A in frame B -> poses of B in A.

    :param poses: <np.float: N, 3> (x, y, yaw).
    :return: <np.float64: N, 3>.
    """
    p = np.asarray(poses, dtype=np.float64)
    c, s = libm.cos(p[:, 2]), libm.sin(p[:, 2])
    x = -(c * p[:, 0] + s * p[:, 1])
    y = s * p[:, 0] - c * p[:, 1]
    return np.stack([x, y, -p[:, 2]], axis=1)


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
        g = damping_s * (1.0 - libm.exp(-tau / damping_s))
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
    x = np.where(small, s, s * libm.sin(safe) / safe)
    y = np.where(small, 0.5 * s * yaw, s * (1.0 - libm.cos(safe)) / safe)
    return np.stack([x, y, yaw], axis=1)


def _source_from_target_affine(pose, grid: GridSpec) -> np.ndarray:
    """<np.float64: 2, 3>: (col, row) of a target cell -> (col, row) in the source grid, for
    the target frame at ``pose`` (x, y, yaw) in the source frame."""
    h, w = grid.shape
    cu, cv = w / 2 - 0.5, h / 2 - 0.5  # cell centres: x / res = col - cu, y / res = cv - row
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    tx, ty = x / grid.resolution, y / grid.resolution
    # target centre (u, v) = (col - cu, cv - row) -> source (c u - s v + tx, s u + c v + ty)
    # -> source (col', row') = (u' + cu, cv - v'): an affine map of (col, row)
    return np.array([[c, s, cu + tx - c * cu - s * cv],
                     [-s, c, cv - ty + s * cu - c * cv]], np.float64)


def warp_frames(frames: np.ndarray, source_from_target: np.ndarray, grid: GridSpec,
                out: np.ndarray, fill: str = "unknown") -> np.ndarray:
    """Resample grid t of ``frames`` into the frame at pose t (bilinear), for every t.

    Target cell (row, col) of frame t has its centre at point q of its frame; the value is
    ``frames[t]`` bilinearly interpolated at ``source_from_target[t] @ q``. An interpolation
    neighbour outside the source is 0.5 (``fill="unknown"``) or the source's nearest edge cell
    (``fill="edge"``). Same geometry as ``ogmbench.data.fusion.warp_bilinear`` (checked against it
    in the tests); OpenCV's warpAffine samples because it is faster for this one-channel case
    (3.4x in one side-by-side run of ``ogmbench bench evaluation``; its sub-cell positions are
    quantised to 1/32 cell).

    :param frames: <np.float32: F, H, W> probabilities (F = 1: one source for every pose).
    :param source_from_target: <np.float64: F, 3> poses (x, y, yaw) of the target frames in
        the frames of their sources.
    :param out: <np.float32: F, H, W> written in place and returned.
    :param fill: One of ``FILLS``.
    """
    if fill not in FILLS:
        raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
    border = cv2.BORDER_CONSTANT if fill == "unknown" else cv2.BORDER_REPLICATE
    h, w = grid.shape
    for t, pose in enumerate(source_from_target):
        cv2.warpAffine(frames[t if len(frames) > 1 else 0], _source_from_target_affine(pose, grid),
                       (w, h), dst=out[t], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                       borderMode=border, borderValue=0.5)
    return out


def into_future_frames(frames: np.ndarray, poses: np.ndarray, timestamp_us: np.ndarray,
                       tau: np.ndarray, grid: GridSpec, out: np.ndarray, motion: str,
                       history: int = 1, damping_s: float = 1.0,
                       fill: str = "unknown") -> np.ndarray:
    """Grids in the last past ego frame, each resampled into the ego frame extrapolated to its
    time (:func:`future_poses`, then :func:`warp_frames`).

    :param frames: <np.float32: F, H, W> (one per time of ``tau``) or <np.float32: 1, H, W>
        (one for every time). :param poses, timestamp_us: the window's past poses (x, y, yaw in
        the last past frame) and times. :param tau: <np.float64: F> seconds after the last past
        frame. :param out: <np.float32: F, H, W> written in place and returned.
    """
    ego = future_poses(poses, timestamp_us, tau, motion, history, damping_s)
    return warp_frames(frames, ego, grid, out, fill)


def warp_into_frames(ogm: np.ndarray, last_from_future: np.ndarray, grid: GridSpec,
                     out: np.ndarray, fill: str = "unknown") -> np.ndarray:
    """One grid resampled into several moved frames: :func:`warp_frames` with one source.

    :param ogm: <np.float32: H, W> probabilities.
    :param last_from_future: <np.float64: F, 3> poses (x, y, yaw) of the future frames in the
        frame of ``ogm``.
    :param out: <np.float32: F, H, W> written in place and returned.
    """
    return warp_frames(ogm[None], last_from_future, grid, out, fill)


def into_last_past_frame(ogm: np.ndarray, poses: np.ndarray, grid: GridSpec, out: np.ndarray,
                         fill: str = "unknown") -> np.ndarray:
    """A window's past grids, each resampled into the last past ego frame (so that what still
    moves between them is the other road users, not the ego).

    :param ogm: <np.float32: P, H, W>. :param poses: <np.float: P, 3> the past poses (x, y,
        yaw) in the last past frame (the ``ego_pose`` input). :param out: <np.float32: P, H, W>
        written in place and returned (its last frame is ``ogm``'s, resampled at zero motion).
    """
    return warp_frames(ogm, invert_poses(poses), grid, out, fill)
