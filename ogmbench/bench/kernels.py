"""Timings of the occupancy kernels on one synthetic 35,000-point sweep (``ogmbench bench kernels``).

Every figure is measured in the calling process: the first call of each kernel group (numba
compile, or loading the on-disk cache that ``cache=True`` keeps) is reported apart from the warm
timings, which are the best of several repeats of a loop (the least disturbed by other load).
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from ogmbench.bench.synthetic import synthetic_sweep
from ogmbench.data.fusion import FusionParams, OccupancyFilter
from ogmbench.data.ground import GroundParams, segment_ground
from ogmbench.data.occupancy import sweep_measurement
from ogmbench.data.raycast import mark_hits, ray_cast_sweep, trace_rays_naive
from ogmbench.grid import GridSpec, apply_transform, transform_matrix


def best_time_ms(fn: Callable[[], object], loops: int, repeats: int = 5) -> float:
    """Best over ``repeats`` of the mean wall time of ``loops`` calls, in milliseconds."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(loops):
            fn()
        best = min(best, (time.perf_counter() - start) / loops)
    return best * 1e3


def first_call_s(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def bench_occupancy(n_points: int = 35_000, loops: int = 30, seed: int = 0) -> dict:
    """Measure ground segmentation, ray casting and fusion of one sweep.

    :return: dict with
        ``n_points``; ``first_call_s`` {ground, ray_cast, fusion} (compile or cache load);
        ``ground_ms`` (segment_ground of the sensor-frame sweep);
        ``ground_precision`` / ``ground_recall`` (of non-ground points, against the synthetic
        truth); ``ray_cast_ms`` (ray_cast_sweep of the ego-frame sweep);
        ``fusion_ms`` (OccupancyFilter.update with an ego motion, plus probability());
        ``ray_cast_plus_fusion_ms``; ``naive_ray_cast_ms`` (one full walk per return, same cells)
        and ``ray_cast_speedup`` over it; ``sweep_pipeline_ms`` (sweep_measurement: cleaning,
        ground, transform, ray cast) and ``sweep_pipeline_plus_fusion_ms``.
    """
    grid = GridSpec()
    sweep = synthetic_sweep(n_points=n_points, seed=seed)
    ground_params = GroundParams(origin_height=float(sweep.ego_from_sensor[2, 3]))
    points_ego = apply_transform(sweep.ego_from_sensor, sweep.points[:3].astype(np.float64))
    sensor_xy = sweep.ego_from_sensor[:2, 3]
    out: dict = {"n_points": int(sweep.points.shape[1]), "first_call_s": {}}

    out["first_call_s"]["ground"] = first_call_s(lambda: segment_ground(sweep.points, ground_params))
    is_ground = segment_ground(sweep.points, ground_params)
    truth_obstacle = ~sweep.is_ground
    found_obstacle = ~is_ground
    hits = np.count_nonzero(truth_obstacle & found_obstacle)
    out["ground_precision"] = hits / max(np.count_nonzero(found_obstacle), 1)
    out["ground_recall"] = hits / max(np.count_nonzero(truth_obstacle), 1)

    out["first_call_s"]["ray_cast"] = first_call_s(
        lambda: ray_cast_sweep(points_ego, is_ground, sensor_xy, grid))
    state = ray_cast_sweep(points_ego, is_ground, sensor_xy, grid)

    # Fusion with the ego moving 0.5 m and turning 1 degree per sweep, so the warp runs.
    step = transform_matrix((0.5, 0.0, 0.0), (np.cos(np.radians(0.5)), 0, 0, np.sin(np.radians(0.5))))
    fusion = OccupancyFilter(grid, FusionParams())
    pose = [np.eye(4)]

    def fuse() -> np.ndarray:
        pose[0] = pose[0] @ step
        fusion.update(state, pose[0])
        return fusion.probability()

    out["first_call_s"]["fusion"] = first_call_s(lambda: (fuse(), fuse()))

    out["ground_ms"] = best_time_ms(lambda: segment_ground(sweep.points, ground_params), loops)
    out["ray_cast_ms"] = best_time_ms(
        lambda: ray_cast_sweep(points_ego, is_ground, sensor_xy, grid), loops)
    out["fusion_ms"] = best_time_ms(fuse, loops)
    out["ray_cast_plus_fusion_ms"] = out["ray_cast_ms"] + out["fusion_ms"]

    u = points_ego[0] / grid.resolution + grid.width / 2
    v = points_ego[1] / grid.resolution + grid.height / 2
    su = sensor_xy[0] / grid.resolution + grid.width / 2
    sv = sensor_xy[1] / grid.resolution + grid.height / 2

    def naive() -> np.ndarray:
        s = np.zeros(grid.shape, dtype=np.uint8)
        mark_hits(u, v, is_ground, s)
        trace_rays_naive(u, v, is_ground, su, sv, s)
        return s

    naive()
    if not np.array_equal(naive(), state):
        raise AssertionError("pruned ray casting differs from one full walk per return")
    out["naive_ray_cast_ms"] = best_time_ms(naive, max(loops // 3, 1))
    out["ray_cast_speedup"] = out["naive_ray_cast_ms"] / out["ray_cast_ms"]

    sweep_measurement(sweep.points, sweep.ego_from_sensor, grid)
    out["sweep_pipeline_ms"] = best_time_ms(
        lambda: sweep_measurement(sweep.points, sweep.ego_from_sensor, grid), loops)
    out["sweep_pipeline_plus_fusion_ms"] = out["sweep_pipeline_ms"] + out["fusion_ms"]
    return out


def first_calls() -> dict:
    """Seconds of the first call of each kernel group in this process (compile or cache load)."""
    sweep = synthetic_sweep(n_points=2_000, seed=0)
    grid = GridSpec()
    params = GroundParams(origin_height=1.84)
    out = {"ground": first_call_s(lambda: segment_ground(sweep.points, params))}
    is_ground = segment_ground(sweep.points, params)
    pts = apply_transform(sweep.ego_from_sensor, sweep.points[:3].astype(np.float64))
    out["ray_cast"] = first_call_s(lambda: ray_cast_sweep(pts, is_ground, (0.94, 0.0), grid))
    state = ray_cast_sweep(pts, is_ground, (0.94, 0.0), grid)
    fusion = OccupancyFilter(grid)
    out["fusion"] = first_call_s(lambda: (fusion.update(state, np.eye(4)),
                                          fusion.update(state, transform_matrix((0.3, 0, 0))),
                                          fusion.probability()))
    return out


def cold_compile_s() -> dict:
    """Numba compile time of the occupancy kernels, measured in a fresh process whose numba
    cache directory is empty (what a first run after install pays once; later runs load it)."""
    import json
    import os
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        code = "import json; from ogmbench.bench.kernels import first_calls; print(json.dumps(first_calls()))"
        result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                text=True, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])
