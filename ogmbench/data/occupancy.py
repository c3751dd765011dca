"""One sweep to one measurement grid: clean, segment ground, move to the ego frame, ray cast.

The per-sweep half of the L-OGM pipeline (the other half, over time, is
:class:`ogmbench.data.fusion.OccupancyFilter`). Source adapters hand in points in the sensor frame and
the ``ego_from_sensor`` calibration; everything after that is the same for every dataset.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numba as nb
import numpy as np

from ogmbench.data.ground import GroundParams, segment_ground
from ogmbench.data.raycast import RayCastParams, ray_cast_sweep
from ogmbench.data.stages import stage
from ogmbench.grid import GridSpec
from ogmbench.validation import as_points, as_transform


@dataclass(frozen=True)
class OccupancyParams:
    """Per-sweep options.

    :param min_range: returns closer than this (horizontal metres from the sensor) are dropped:
        they are the ego vehicle's own body, as nuScenes' ``remove_close(1.0)`` assumes.
    :param ego_body: (x_min, x_max, y_min, y_max) in the ego frame; returns inside are the ego
        vehicle's own roof and hood and are dropped (else every ray would stop in the ego's
        cells). Default: the nuScenes Renault Zoe (4.1 x 1.73 m, rear axle 0.66 m from the back)
        plus 15 cm. None keeps them.
    :param ground_origin_height: height of the sensor above the ground; None takes it from
        ``ego_from_sensor`` (nuScenes and Waymo put the ego origin on the ground plane).
    """

    ground: GroundParams = field(default_factory=GroundParams)
    raycast: RayCastParams = field(default_factory=RayCastParams)
    min_range: float = 1.0
    ego_body: tuple[float, float, float, float] | None = (-0.85, 3.6, -1.05, 1.05)
    ground_origin_height: float | None = None


@dataclass
class SweepStats:
    """What happened to the returns of one sweep."""

    n_points: int = 0
    n_nonfinite: int = 0
    n_close: int = 0
    n_ego_body: int = 0
    n_ground: int = 0


@nb.njit(cache=True)
def select_returns(points, ego_from_sensor, min_range, body, use_body):
    """Usable returns of a sweep, in the sensor and the ego frame.

    NumPy equivalent::

        finite = isfinite(points[:3]).all(0)
        x, y = points[0].astype(float64), points[1].astype(float64)
        close = x * x + y * y < min_range * min_range   # not hypot: it rounds otherwise
        ego = ego_from_sensor[:3, :3] @ points[:3] + ego_from_sensor[:3, 3:]
        on_body = use_body & (body[0] <= ego[0] <= body[1]) & (body[2] <= ego[1] <= body[3])
        keep = finite & ~close & ~on_body
        return (points[:3, keep], ego[:, keep], flatnonzero(keep), (~finite).sum(),
                (finite & close).sum(), (finite & ~close & on_body).sum())
    """
    n = points.shape[1]
    sensor = np.empty((3, n), dtype=np.float64)
    ego = np.empty((3, n), dtype=np.float64)
    kept = np.empty(n, dtype=np.int64)
    m = ego_from_sensor
    r2 = min_range * min_range
    n_nonfinite = 0
    n_close = 0
    n_body = 0
    k = 0
    for i in range(n):
        x = np.float64(points[0, i])
        y = np.float64(points[1, i])
        z = np.float64(points[2, i])
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            n_nonfinite += 1
            continue
        if x * x + y * y < r2:
            n_close += 1
            continue
        ex = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]
        ey = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]
        if use_body and body[0] <= ex <= body[1] and body[2] <= ey <= body[3]:
            n_body += 1
            continue
        sensor[0, k] = x
        sensor[1, k] = y
        sensor[2, k] = z
        ego[0, k] = ex
        ego[1, k] = ey
        ego[2, k] = m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3]
        kept[k] = i
        k += 1
    return sensor[:, :k], ego[:, :k], kept[:k], n_nonfinite, n_close, n_body


def sweep_measurement(points_sensor: np.ndarray, ego_from_sensor: np.ndarray,
                      grid: GridSpec = GridSpec(), params: OccupancyParams = OccupancyParams()
                      ) -> tuple[np.ndarray, SweepStats]:
    """Measurement grid of one sweep.

    NaN/Inf returns, returns within ``min_range`` of the sensor and returns on the ego body are
    dropped and counted; the rest are segmented (ground or not) in the sensor frame and ray cast
    in the ego frame. Under a build's clock the three parts count as the stages ``select``,
    ``ground`` and ``ray cast`` (:mod:`ogmbench.data.stages`).

    :param points_sensor: <np.float: 3+, n> returns in the sensor frame (x, y, z, ...).
    :param ego_from_sensor: <np.float64: 4, 4> the sensor's calibration.
    :return: (state <np.uint8: H, W> with UNKNOWN/FREE/OCCUPIED, stats).
    """
    with stage("select"):
        ego_from_sensor = as_transform(ego_from_sensor, "ego_from_sensor")
        points = np.asarray(points_sensor)
        if points.dtype not in (np.float32, np.float64):
            points = as_points(points, "points_sensor")
        elif points.ndim != 2 or points.shape[0] < 3:
            raise ValueError(f"points_sensor must have shape (3+, n), got {points.shape}")
        body = np.asarray(params.ego_body if params.ego_body is not None else (0.0, 0.0, 0.0, 0.0),
                          dtype=np.float64)
        sensor, ego, _, n_nonfinite, n_close, n_body = select_returns(
            points, ego_from_sensor, float(params.min_range), body, params.ego_body is not None)
    stats = SweepStats(n_points=points.shape[1], n_nonfinite=n_nonfinite, n_close=n_close,
                       n_ego_body=n_body)
    height = params.ground_origin_height
    if height is None:
        height = float(ego_from_sensor[2, 3])
    ground_params = params.ground if params.ground.origin_height == height else replace(
        params.ground, origin_height=height)
    with stage("ground"):
        is_ground = segment_ground(sensor, ground_params)
    stats.n_ground = int(np.count_nonzero(is_ground))
    with stage("ray cast"):
        state = ray_cast_sweep(ego, is_ground, ego_from_sensor[:2, 3], grid, params.raycast)
    return state, stats
