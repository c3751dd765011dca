"""Ground segmentation of a LiDAR sweep: polar-grid local-lowest-height with a slope walk.

Method (Autoware's "ray ground filter" family, simplified):

1. Points are binned on a polar grid around the cloud's origin: ``n_sectors`` azimuth sectors by
   range bins of ``bin_size`` metres.
2. In every bin the lowest point is the ground candidate.
3. Each sector is walked outward from the origin, starting from the known ground height
   ``-origin_height``. A bin's candidate is accepted as ground if it differs from the last
   accepted ground height by at most ``max_slope * dr + step_tolerance`` (``dr`` the distance to
   that bin, capped at ``max_gap`` so a long occluded stretch cannot license a large jump). Gentle
   slopes pass, a curb (< ``step_tolerance`` high) passes, the lowest point of a car or a wall
   whose base is hidden does not. Rejected bins keep the last ground height.
4. A point is ground if it lies at most ``height_threshold`` above its bin's ground height.

Works in any frame whose z axis points up and whose origin is ``origin_height`` above the ground:
the LIDAR_TOP sensor frame (origin ~1.84 m up; its -90° yaw does not matter to a polar grid) or
the ego frame (``origin_height=0``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from ogmbench.validation import as_points


@dataclass(frozen=True)
class GroundParams:
    """Parameters of :func:`segment_ground` (metres and radians unless said)."""

    origin_height: float = 1.84     # height of the cloud's origin above the ground
    n_sectors: int = 360            # azimuth sectors of the polar grid
    bin_size: float = 0.5           # radial bin length
    max_range: float = 100.0        # points beyond are binned into the last bin
    max_slope: float = 0.15         # ground rise per metre accepted between ground bins
    step_tolerance: float = 0.20    # extra height step accepted (curbs, noise)
    max_gap: float = 4.0            # cap on the distance used for the slope allowance
    height_threshold: float = 0.20  # points up to this above the local ground are ground

    def __post_init__(self) -> None:
        for name in ("bin_size", "max_range", "max_gap"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GroundParams.{name} must be > 0")
        if self.n_sectors < 1:
            raise ValueError("GroundParams.n_sectors must be >= 1")


@nb.njit(cache=True)
def polar_bin_index(x, y, n_sectors, bin_size, n_bins):
    """Polar-grid bin of each point.

    NumPy equivalent::

        sector = floor((arctan2(y, x) + pi) / (2 pi) * n_sectors) % n_sectors
        ring = minimum(floor(hypot(x, y) / bin_size), n_bins - 1)
        return sector * n_bins + ring           # <np.int64: n>
    """
    n = x.shape[0]
    out = np.empty(n, dtype=np.int64)
    two_pi = 2.0 * np.pi
    for i in range(n):
        s = int((np.arctan2(y[i], x[i]) + np.pi) / two_pi * n_sectors)
        if s >= n_sectors:  # arctan2 == pi exactly
            s = n_sectors - 1
        r = int(np.sqrt(x[i] * x[i] + y[i] * y[i]) / bin_size)
        if r >= n_bins:
            r = n_bins - 1
        out[i] = s * n_bins + r
    return out


@nb.njit(cache=True)
def lowest_height_per_bin(bin_index, z, n_cells):
    """Lowest z per polar bin: ``out[b] = min(z[bin_index == b])``, +inf for empty bins."""
    out = np.full(n_cells, np.inf, dtype=np.float64)
    for i in range(z.shape[0]):
        b = bin_index[i]
        if z[i] < out[b]:
            out[b] = z[i]
    return out


@nb.njit(cache=True)
def ground_height_per_bin(lowest, n_sectors, n_bins, bin_size, start_height,
                          max_slope, step_tolerance, max_gap):
    """Ground height of every polar bin by walking each sector outward.

    For each sector, ``g = start_height`` at range 0; for each ring ``r`` with a candidate
    ``c = lowest[s, r]``: accept ``g = c`` if ``|c - g| <= max_slope * min(dr, max_gap) +
    step_tolerance`` (``dr`` = ring centre minus last accepted ring centre); the bin's ground
    height is the current ``g`` either way. Returns <np.float64: n_sectors * n_bins>.
    """
    out = np.empty(n_sectors * n_bins, dtype=np.float64)
    for s in range(n_sectors):
        g = start_height
        last_r = 0.0
        for r in range(n_bins):
            b = s * n_bins + r
            c = lowest[b]
            centre = (r + 0.5) * bin_size
            if c < np.inf:
                dr = min(centre - last_r, max_gap)
                if abs(c - g) <= max_slope * dr + step_tolerance:
                    g = c
                    last_r = centre
            out[b] = g
    return out


@nb.njit(cache=True)
def label_ground(bin_index, z, ground_height, height_threshold):
    """``z <= ground_height[bin_index] + height_threshold`` as <np.bool: n>."""
    n = z.shape[0]
    out = np.empty(n, dtype=np.bool_)
    for i in range(n):
        out[i] = z[i] <= ground_height[bin_index[i]] + height_threshold
    return out


def segment_ground(points: np.ndarray, params: GroundParams = GroundParams()) -> np.ndarray:
    """Ground mask of a sweep.

    :param points: <np.float: 3+, n> (x, y, z, ...) in a z-up frame whose origin is
        ``params.origin_height`` above the ground (e.g. the LIDAR_TOP sensor frame).
        Must be finite (see :func:`ogmbench.validation.drop_nonfinite`).
    :return: <np.bool: n>, True for ground returns.
    """
    pts = as_points(points, "points", finite=True)
    n_bins = max(1, int(np.ceil(params.max_range / params.bin_size)))
    x, y, z = pts[0], pts[1], pts[2]
    if x.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    index = polar_bin_index(x, y, params.n_sectors, params.bin_size, n_bins)
    lowest = lowest_height_per_bin(index, z, params.n_sectors * n_bins)
    ground = ground_height_per_bin(lowest, params.n_sectors, n_bins, params.bin_size,
                                   -params.origin_height, params.max_slope,
                                   params.step_tolerance, params.max_gap)
    return label_ground(index, z, ground, params.height_threshold)
