"""``ogmbench selfcheck``: the compiled kernels against plain NumPy/Python definitions.

A quick way for a user to see that numba compiled the kernels correctly on their machine. Each
check compares a kernel with an independent NumPy (or pure-Python) statement of what it computes
on a synthetic street sweep or random grids, and reports PASS or FAIL.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ogmbench.bench.synthetic import synthetic_sweep
from ogmbench.data.fusion import (dempster_shafer_update, grid_affine, pignistic_probability,
                                  warp_bilinear)
from ogmbench.data.ground import GroundParams, segment_ground
from ogmbench.data.raycast import FREE, OCCUPIED, mark_hits, ray_cast_sweep, trace_rays_naive
from ogmbench.grid import GridSpec, apply_transform


@dataclass
class CheckResult:
    name: str
    passed: bool
    detail: str
    seconds: float


def _check_ray_cast() -> tuple[bool, str]:
    grid = GridSpec()
    sweep = synthetic_sweep(n_points=35_000, seed=1)
    pts = apply_transform(sweep.ego_from_sensor, sweep.points[:3].astype(np.float64))
    fast = ray_cast_sweep(pts, sweep.is_ground, sweep.ego_from_sensor[:2, 3], grid)
    u = pts[0] / grid.resolution + grid.width / 2
    v = pts[1] / grid.resolution + grid.height / 2
    s = sweep.ego_from_sensor[:2, 3] / grid.resolution + grid.width / 2
    naive = np.zeros(grid.shape, np.uint8)
    mark_hits(u, v, sweep.is_ground, naive)
    trace_rays_naive(u, v, sweep.is_ground, s[0], s[1], naive)
    # Every non-ground return inside the grid must be occupied (grid rule, in NumPy).
    row, col, inside = grid.cells_from_ego(pts[:2, ~sweep.is_ground])
    hits_ok = bool(np.all(fast[row[inside], col[inside]] == OCCUPIED))
    same = bool(np.array_equal(fast, naive))
    return same and hits_ok, (f"pruned == one walk per return: {same}; "
                              f"all {int(inside.sum())} in-grid hits occupied: {hits_ok}")


def _check_ground() -> tuple[bool, str]:
    sweep = synthetic_sweep(n_points=35_000, seed=2)
    found = segment_ground(sweep.points, GroundParams(origin_height=1.84))
    obstacle = ~sweep.is_ground
    tp = np.count_nonzero(obstacle & ~found)
    precision = tp / max(np.count_nonzero(~found), 1)
    recall = tp / max(np.count_nonzero(obstacle), 1)
    return precision > 0.95 and recall > 0.85, (f"non-ground precision {precision:.3f}, "
                                                f"recall {recall:.3f} (synthetic street)")


def _check_fusion() -> tuple[bool, str]:
    rng = np.random.default_rng(0)
    m_o = rng.uniform(0, 1, (128, 128))
    m_f = rng.uniform(0, 1, (128, 128)) * (1 - m_o)
    state = rng.integers(0, 3, (128, 128)).astype(np.uint8)
    masses = np.stack([m_o, m_f]).astype(np.float32)
    kernel = masses.copy()
    dempster_shafer_update(kernel, state, 0.95, 0.95, 0.9)
    # NumPy statement of decay + Dempster's rule.
    d_o = np.minimum(0.9 * masses[0].astype(np.float64), 1 - masses[1])
    d_f = np.minimum(0.9 * masses[1].astype(np.float64), 1 - masses[0])
    z_o = np.where(state == OCCUPIED, 0.95, 0.0)
    z_f = np.where(state == FREE, 0.95, 0.0)
    z_u, d_u = 1 - z_o - z_f, 1 - d_o - d_f
    k = d_o * z_f + d_f * z_o
    ref_o = (d_o * z_o + d_o * z_u + d_u * z_o) / (1 - k)
    ref_f = (d_f * z_f + d_f * z_u + d_u * z_f) / (1 - k)
    err = max(np.abs(kernel[0] - ref_o).max(), np.abs(kernel[1] - ref_f).max())
    p = pignistic_probability(kernel)
    p_err = np.abs(p - (kernel[0] + 0.5 * (1 - kernel[0] - kernel[1]))).max()
    identity = warp_bilinear(kernel, grid_affine(GridSpec(), np.eye(3)), 0.0)
    exact = bool(np.array_equal(identity, kernel))
    ok = err < 1e-5 and p_err < 1e-6 and exact
    return ok, f"Dempster max error {err:.2e}, pignistic {p_err:.2e}, identity warp exact: {exact}"


def _check_image_similarity() -> tuple[bool, str]:
    from ogmbench.bench.metrics_bench import reference_image_similarity
    from ogmbench.evaluation.metrics import image_similarity

    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(3):
        a = rng.choice([0.0, 0.5, 1.0], size=(32, 32), p=[0.5, 0.4, 0.1])
        b = rng.choice([0.0, 0.5, 1.0], size=(32, 32), p=[0.4, 0.5, 0.1])
        worst = max(worst, abs(image_similarity(a, b) - reference_image_similarity(a, b)))
    return worst < 1e-9, f"numba vs pure-Python two-pass reference, max difference {worst:.1e}"


CHECKS: dict[str, Callable[[], tuple[bool, str]]] = {
    "ray casting": _check_ray_cast,
    "ground segmentation": _check_ground,
    "fusion": _check_fusion,
    "image similarity": _check_image_similarity,
}


def run_selfcheck() -> list[CheckResult]:
    """Run every check; a check that raises counts as failed with the error as its detail."""
    results = []
    for name, check in CHECKS.items():
        start = time.perf_counter()
        try:
            passed, detail = check()
        except Exception as exc:  # a broken kernel must show up as FAIL, not abort the rest
            passed, detail = False, f"{type(exc).__name__}: {exc}"
        results.append(CheckResult(name, passed, detail, time.perf_counter() - start))
    return results
