"""One sweep to one measurement grid: clean, segment ground, move to the ego frame, ray cast.

The per-sweep half of the L-OGM pipeline (the other half, over time, is
:class:`ogmbench.fusion.OccupancyFilter`). Source adapters hand in points in the sensor frame and
the ``ego_from_sensor`` calibration; everything after that is the same for every dataset.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ogmbench.grid import GridSpec, apply_transform
from ogmbench.ground import GroundParams, segment_ground
from ogmbench.raycast import RayCastParams, ray_cast_sweep
from ogmbench.validation import as_transform, drop_nonfinite


@dataclass(frozen=True)
class OccupancyParams:
    """Per-sweep options.

    :param min_range: returns closer than this (horizontal metres from the sensor) are dropped:
        they are the ego vehicle's own body, as nuScenes' ``remove_close(1.0)`` assumes.
    :param ground_origin_height: height of the sensor above the ground; None takes it from
        ``ego_from_sensor`` (nuScenes and Waymo put the ego origin on the ground plane).
    """

    ground: GroundParams = field(default_factory=GroundParams)
    raycast: RayCastParams = field(default_factory=RayCastParams)
    min_range: float = 1.0
    ground_origin_height: float | None = None


@dataclass
class SweepStats:
    """What happened to the returns of one sweep."""

    n_points: int = 0
    n_nonfinite: int = 0
    n_close: int = 0
    n_ground: int = 0


def sweep_measurement(points_sensor: np.ndarray, ego_from_sensor: np.ndarray,
                      grid: GridSpec = GridSpec(), params: OccupancyParams = OccupancyParams()
                      ) -> tuple[np.ndarray, SweepStats]:
    """Measurement grid of one sweep.

    :param points_sensor: <np.float: 3+, n> returns in the sensor frame (x, y, z, ...).
    :param ego_from_sensor: <np.float64: 4, 4> the sensor's calibration.
    :return: (state <np.uint8: H, W> with UNKNOWN/FREE/OCCUPIED, stats).
    """
    ego_from_sensor = as_transform(ego_from_sensor, "ego_from_sensor")
    points, _, n_nonfinite = drop_nonfinite(points_sensor, "points_sensor")
    stats = SweepStats(n_points=points.shape[1] + n_nonfinite, n_nonfinite=n_nonfinite)
    if params.min_range > 0 and points.shape[1]:
        far = np.hypot(points[0], points[1]) >= params.min_range
        stats.n_close = int(far.size - np.count_nonzero(far))
        points = points[:, far]
    height = params.ground_origin_height
    if height is None:
        height = float(ego_from_sensor[2, 3])
    ground_params = params.ground if params.ground.origin_height == height else replace(
        params.ground, origin_height=height)
    is_ground = segment_ground(points, ground_params)
    stats.n_ground = int(np.count_nonzero(is_ground))
    points_ego = apply_transform(ego_from_sensor, points[:3])
    state = ray_cast_sweep(points_ego, is_ground, ego_from_sensor[:2, 3], grid, params.raycast)
    return state, stats
