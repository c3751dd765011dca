"""Ground segmentation of a LiDAR sweep: vertical-column test plus zone-wise local plane fits.

Method (docs/kernels.md has the reasoning and the measured figures):

1. **Vertical columns.** Points are binned on a fine polar grid (``column_sectors`` azimuth
   sectors by ``column_size`` m of range). Among a cell's points up to ``column_height`` above
   its lowest, a vertical spread over ``column_spread`` marks the cell *vertical*: a wall, a car's
   side, a pedestrian's legs. A curb face (10-20 cm) or a rough verge is not vertical.
2. **Zones.** Points are binned on a coarse polar grid whose radial bins widen with range
   (``zone_edges``), ``n_sectors`` sectors. In every zone bin the seeds are its non-vertical points
   within ``seed_band`` of its lowest non-vertical point.
3. **Plane walk.** Each sector is walked outward from the plane z = -origin_height (slope 0). In
   each bin a plane z = a + b u + c v (u, v from the bin centre) is fitted to the seeds by least
   squares, ridge-regularised towards the previous bin's slope (``slope_prior`` m^2), so a bin whose
   seeds lie on one ring arc keeps the slope it cannot see. The plane is accepted if its height at
   the bin centre is within ``step_tolerance + slope_change * d`` of the previous plane's
   extrapolation (``d`` the distance from the last bin whose own plane was accepted) and its slope is at most
   ``max_slope``; otherwise (or with fewer than ``min_seeds`` seeds) the bin takes the previous
   plane extended. Grades and ramps pass because the prediction carries the slope; a car body,
   seen only by its (vertical) side, gives no seeds.
4. **Labels.** A point of a vertical cell is ground if it lies at most ``vertical_threshold``
   above its bin's plane (the road at a car's side, not the wall's base above it). Any other point
   is ground if it lies at most ``height_threshold`` above its bin's plane, or (curb-aware) at most ``curb_height`` above it and
   within ``height_threshold`` of a neighbouring bin's plane (a sidewalk in a bin whose plane is the
   road's).

Works in any frame whose z axis points up and whose origin is ``origin_height`` above the ground
directly below it (the LIDAR_TOP sensor frame, ~1.84 m up; its yaw does not matter).
"""
from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass

import numba as nb
import numpy as np

from ogmbench.validation import as_points


@dataclass(frozen=True)
class GroundParams:
    """Parameters of :func:`segment_ground` (metres unless said)."""

    origin_height: float = 1.84      # height of the cloud's origin above the ground
    n_sectors: int = 120             # azimuth sectors of the zone grid
    zone_edges: tuple[float, ...] = (0.0, 2.0, 3.5, 5.0, 6.5, 8.0, 10.0, 12.5, 15.0, 17.5, 20.0,
                                     23.5, 27.0, 31.0, 35.0, 40.0, 45.0, 50.0, 60.0, 70.0, 85.0,
                                     100.0)
    seed_band: float = 0.10          # seeds: within this of a bin's lowest non-vertical point
    min_seeds: int = 2
    slope_prior: float = 2.0         # ridge weight (m^2) pulling a plane's slope to the last one
    step_tolerance: float = 0.25     # accepted height change between planes (curbs, noise)
    slope_change: float = 0.10       # plus this per metre between bin centres
    max_slope: float = 0.35          # steepest accepted plane
    vertical_seeds: bool = False     # seeds may come from vertical cells (a wall's base is ground level)
    height_threshold: float = 0.15   # points up to this above their plane are ground
    curb_height: float = 2.0         # neighbour test: up to this above, on a neighbour bin's plane
    column_sectors: int = 1080       # fine grid of the vertical-column test
    column_size: float = 0.25
    column_height: float = 1.5
    column_spread: float = 0.25
    vertical_threshold: float = 0.04  # points of vertical cells up to this above their plane are ground
    max_range: float = 100.0         # points beyond are binned into the last bins

    def __post_init__(self) -> None:
        for name in ("column_size", "max_range", "height_threshold", "column_height", "column_spread"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GroundParams.{name} must be > 0")
        if self.n_sectors < 1 or self.column_sectors < 1:
            raise ValueError("GroundParams.n_sectors and column_sectors must be >= 1")
        e = self.zone_edges
        if len(e) < 2 or e[0] != 0.0 or any(b <= a for a, b in zip(e[:-1], e[1:])):
            raise ValueError("GroundParams.zone_edges must start at 0 and increase")
        if any(abs(v * 2 - round(v * 2)) > 1e-9 for v in e):
            raise ValueError("GroundParams.zone_edges must be multiples of 0.5 m")


@nb.njit(cache=True)
def polar_cells(x, y, n_sectors, ring_lut, lut_res, column_sectors, column_size, n_columns):
    """Zone bin and fine column cell of every point, from one atan2 and one sqrt per point.

    NumPy equivalent::

        a = (arctan2(y, x) + pi) / (2 pi); r = hypot(x, y)
        zone = min(floor(a * n_sectors), n_sectors - 1) * n_rings
               + ring_lut[minimum(floor(r / lut_res), len(ring_lut) - 1)]
        column = min(floor(a * column_sectors), column_sectors - 1) * n_columns
                 + minimum(floor(r / column_size), n_columns - 1)
        return zone, column                      # <np.int64: n> each

    (``ring_lut[k]`` is the zone ring of ranges in [k lut_res, (k + 1) lut_res); n_rings its max + 1.)
    """
    n = x.shape[0]
    n_rings = ring_lut[-1] + 1
    n_lut = ring_lut.shape[0]
    zone = np.empty(n, np.int64)
    column = np.empty(n, np.int64)
    inv_two_pi = 1.0 / (2.0 * np.pi)
    for i in range(n):
        a = (math.atan2(y[i], x[i]) + np.pi) * inv_two_pi
        r = math.sqrt(x[i] * x[i] + y[i] * y[i])
        s = min(int(a * n_sectors), n_sectors - 1)
        k = min(int(r / lut_res), n_lut - 1)
        zone[i] = s * n_rings + ring_lut[k]
        sc = min(int(a * column_sectors), column_sectors - 1)
        rc = min(int(r / column_size), n_columns - 1)
        column[i] = sc * n_columns + rc
    return zone, column


@nb.njit(cache=True)
def vertical_cells(column, z, low, high, column_height, column_spread):
    """Whether each point's fine column cell holds a vertical structure.

    NumPy equivalent, per cell ``c``::

        low = z[column == c].min(); high = z[(column == c) & (z <= low + column_height)].max()
        vertical[column == c] = high - low > column_spread      # <np.bool: n>

    ``low`` and ``high`` (<np.float64: n_cells>, any content) are scratch: only the cells that
    hold points are touched, so a buffer kept between sweeps costs nothing to reuse.
    """
    n = z.shape[0]
    for i in range(n):
        low[column[i]] = np.inf
        high[column[i]] = -np.inf
    for i in range(n):
        if z[i] < low[column[i]]:
            low[column[i]] = z[i]
    for i in range(n):
        c = column[i]
        if z[i] <= low[c] + column_height and z[i] > high[c]:
            high[c] = z[i]
    out = np.empty(n, np.bool_)
    for i in range(n):
        c = column[i]
        out[i] = high[c] - low[c] > column_spread
    return out


def ring_lookup(edges: np.ndarray, lut_res: float = 0.5) -> np.ndarray:
    """<np.int64: k> zone ring of ranges [k lut_res, (k + 1) lut_res); edges must be multiples of
    lut_res (checked by GroundParams)."""
    n = int(round(edges[-1] / lut_res))
    centres = (np.arange(n) + 0.5) * lut_res
    return np.ascontiguousarray(np.searchsorted(edges, centres, side="right") - 1, dtype=np.int64)


@nb.njit(cache=True, inline="always")
def _solve3(m, rhs):
    """Cramer's rule for the 3 x 3 system ``m @ sol = rhs`` (symmetric positive definite here:
    the ridge term keeps it so)."""
    d = (m[0, 0] * (m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1]) - m[0, 1] * (m[1, 0] * m[2, 2] - m[1, 2] * m[2, 0])
         + m[0, 2] * (m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]))
    sol = np.empty(3)
    for j in range(3):
        a00 = rhs[0] if j == 0 else m[0, 0]
        a10 = rhs[1] if j == 0 else m[1, 0]
        a20 = rhs[2] if j == 0 else m[2, 0]
        a01 = rhs[0] if j == 1 else m[0, 1]
        a11 = rhs[1] if j == 1 else m[1, 1]
        a21 = rhs[2] if j == 1 else m[2, 1]
        a02 = rhs[0] if j == 2 else m[0, 2]
        a12 = rhs[1] if j == 2 else m[1, 2]
        a22 = rhs[2] if j == 2 else m[2, 2]
        sol[j] = (a00 * (a11 * a22 - a12 * a21) - a01 * (a10 * a22 - a12 * a20)
                  + a02 * (a10 * a21 - a11 * a20)) / d
    return sol


@nb.njit(cache=True)
def fit_planes(x, y, z, vertical, zone, n_sectors, edges, start_height, seed_band, min_seeds,
               slope_prior, step_tolerance, slope_change, max_slope, use_vertical):
    """Ground plane of every zone bin by the outward walk (module docstring, steps 2-3).

    :return: <np.float64: n_sectors * n_rings, 5>: (centre x, centre y, a, b, c) of each bin, the
        plane being z = a + b (x - centre x) + c (y - centre y).
    """
    n_rings = edges.shape[0] - 1
    n_bins = n_sectors * n_rings
    low = np.full(n_bins, np.inf)
    lowest = np.full(n_bins, -1, np.int64)   # the bin's lowest point of any kind
    for i in range(z.shape[0]):
        b = zone[i]
        if (use_vertical or not vertical[i]) and z[i] < low[b]:
            low[b] = z[i]
        if lowest[b] < 0 or z[i] < z[lowest[b]]:
            lowest[b] = i
    planes = np.empty((n_bins, 5))
    two_pi = 2.0 * np.pi
    for s in range(n_sectors):
        az = (s + 0.5) / n_sectors * two_pi - np.pi
        ca, sa = math.cos(az), math.sin(az)
        for k in range(n_rings):
            rc = 0.5 * (edges[k] + edges[k + 1])
            planes[s * n_rings + k, 0] = rc * ca
            planes[s * n_rings + k, 1] = rc * sa
    # seed sums per bin, coordinates relative to the bin centre: n, u, v, z, uu, uv, vv, uz, vz
    sums = np.zeros((n_bins, 9))
    for i in range(z.shape[0]):
        b = zone[i]
        if (vertical[i] and not use_vertical) or z[i] > low[b] + seed_band:
            continue
        u = x[i] - planes[b, 0]
        v = y[i] - planes[b, 1]
        sums[b, 0] += 1.0
        sums[b, 1] += u
        sums[b, 2] += v
        sums[b, 3] += z[i]
        sums[b, 4] += u * u
        sums[b, 5] += u * v
        sums[b, 6] += v * v
        sums[b, 7] += u * z[i]
        sums[b, 8] += v * z[i]
    m = np.empty((3, 3))
    rhs = np.empty(3)
    for s in range(n_sectors):
        px, py = 0.0, 0.0          # the previous plane: origin, height, slope
        pa, pb, pc = start_height, 0.0, 0.0
        ax, ay = 0.0, 0.0          # centre of the last bin whose own plane was accepted
        for k in range(n_rings):
            b = s * n_rings + k
            cx, cy = planes[b, 0], planes[b, 1]
            pred = pa + pb * (cx - px) + pc * (cy - py)
            a_new, b_new, c_new = pred, pb, pc
            n = sums[b, 0]
            if n >= min_seeds:
                lam = slope_prior
                m[0, 0], m[0, 1], m[0, 2] = n, sums[b, 1], sums[b, 2]
                m[1, 0], m[1, 1], m[1, 2] = sums[b, 1], sums[b, 4] + lam, sums[b, 5]
                m[2, 0], m[2, 1], m[2, 2] = sums[b, 2], sums[b, 5], sums[b, 6] + lam
                rhs[0] = sums[b, 3]
                rhs[1] = sums[b, 7] + lam * pb
                rhs[2] = sums[b, 8] + lam * pc
                sol = _solve3(m, rhs)
                d = math.sqrt((cx - ax) ** 2 + (cy - ay) ** 2)
                if (abs(sol[0] - pred) <= step_tolerance + slope_change * d
                        and sol[1] * sol[1] + sol[2] * sol[2] <= max_slope * max_slope):
                    a_new, b_new, c_new = sol[0], sol[1], sol[2]
                    ax, ay = cx, cy
            j = lowest[b]
            if j >= 0:
                # nothing lies below the ground: lower the plane under the bin's lowest point
                over = a_new + b_new * (x[j] - cx) + c_new * (y[j] - cy) - z[j]
                if over > 0.0:
                    a_new -= over
            planes[b, 2] = a_new
            planes[b, 3] = b_new
            planes[b, 4] = c_new
            px, py, pa, pb, pc = cx, cy, a_new, b_new, c_new
    return planes


@nb.njit(cache=True)
def label_points(x, y, z, vertical, zone, planes, n_sectors, n_rings, height_threshold, curb_height,
                 vertical_threshold):
    """Step 4 of the module docstring. :return: <np.bool: n>, True for ground."""
    n = z.shape[0]
    out = np.empty(n, np.bool_)
    for i in range(n):
        b = zone[i]
        h = z[i] - (planes[b, 2] + planes[b, 3] * (x[i] - planes[b, 0]) + planes[b, 4] * (y[i] - planes[b, 1]))
        if vertical[i]:
            out[i] = h <= vertical_threshold
            continue
        if h <= height_threshold:
            out[i] = True
            continue
        # a raised flat surface (sidewalk, verge) in a bin whose plane is the road's: its cell
        # is not vertical, so up to curb_height is ground
        ground = False
        if h <= curb_height:
            s = b // n_rings
            k = b - s * n_rings
            for ds, dk in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                kk = k + dk
                if kk < 0 or kk >= n_rings:
                    continue
                q = ((s + ds) % n_sectors) * n_rings + kk
                hq = z[i] - (planes[q, 2] + planes[q, 3] * (x[i] - planes[q, 0])
                             + planes[q, 4] * (y[i] - planes[q, 1]))
                if abs(hq) <= height_threshold:
                    ground = True
                    break
        out[i] = ground
    return out


_SCRATCH = threading.local()


def _scratch(n_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-thread scratch for :func:`vertical_cells` (a fresh 3 MB pair per sweep costs page
    faults that dominated the segmenter's time)."""
    buf = getattr(_SCRATCH, "buf", None)
    if buf is None or buf[0].shape[0] != n_cells:
        buf = _SCRATCH.buf = (np.empty(n_cells), np.empty(n_cells))
    return buf


@functools.lru_cache(maxsize=8)
def _ring_lut(edges: tuple[float, ...]) -> np.ndarray:
    return ring_lookup(np.asarray(edges, dtype=np.float64))


def segment_ground(points: np.ndarray, params: GroundParams = GroundParams()) -> np.ndarray:
    """Ground mask of a sweep.

    :param points: <np.float: 3+, n> (x, y, z, ...) in a z-up frame whose origin is
        ``params.origin_height`` above the ground (e.g. the LIDAR_TOP sensor frame).
        Must be finite (see :func:`ogmbench.validation.drop_nonfinite`).
    :return: <np.bool: n>, True for ground returns.
    """
    pts = as_points(points, "points", finite=True)
    x, y, z = (np.ascontiguousarray(pts[k], dtype=np.float64) for k in range(3))
    if x.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    n_col = max(1, int(np.ceil(params.max_range / params.column_size)))
    edges = np.asarray(params.zone_edges, dtype=np.float64)
    zone, column = polar_cells(x, y, params.n_sectors, _ring_lut(params.zone_edges), 0.5,
                               params.column_sectors, params.column_size, n_col)
    low, high = _scratch(params.column_sectors * n_col)
    vertical = vertical_cells(column, z, low, high, params.column_height, params.column_spread)
    planes = fit_planes(x, y, z, vertical, zone, params.n_sectors, edges, -params.origin_height,
                        params.seed_band, params.min_seeds, params.slope_prior, params.step_tolerance,
                        params.slope_change, params.max_slope, params.vertical_seeds)
    return label_points(x, y, z, vertical, zone, planes, params.n_sectors, len(edges) - 1,
                        params.height_threshold, params.curb_height, params.vertical_threshold)
