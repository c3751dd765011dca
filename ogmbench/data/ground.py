"""Ground segmentation of a LiDAR sweep: vertical-column test plus zone-wise local plane fits.

Method (docs/kernels.md has the reasoning and the measured figures):

1. **Cells.** Points are binned on a coarse polar zone grid (``n_sectors`` azimuth sectors, radial
   bins that widen with range, ``zone_edges``) and on a fine column grid nested in it
   (``column_sectors`` sectors by ``column_size`` m; every column cell lies in one zone bin). The
   points are then sorted by zone bin once (a counting sort); every later step reads a bin's
   points as one contiguous run.
2. **Vertical columns.** Among a column cell's points up to ``column_height`` above its lowest, a
   vertical spread over ``column_spread`` marks the cell *vertical*: a wall, a car's side, a
   pedestrian's legs. A curb face (10-20 cm) or a rough verge is not vertical. ``column_height``
   (3 m) spans two ring spacings on a wall at 50 m, so a wall whose middle rings are hidden (by a
   tree or a car in front) is still vertical where its lowest visible ring is alone in 1.5 m.
3. **Plane walk, ring by ring outward.** Every sector starts from the plane z = -origin_height
   (slope 0). In each bin the seeds are its non-vertical points within ``seed_band`` of its
   lowest one, heights measured from the *predicted* plane (the previous bin's, extended): on a
   grade the seeds then come from the whole bin, not its near edge. A plane z = a + b u + c v (u,
   v from the bin centre) is fitted to them by least squares, ridge-regularised towards the
   previous slope (``slope_prior`` m^2), so a bin whose seeds lie on one ring arc keeps the slope
   it cannot see. It is accepted if its slope is at most ``max_slope`` and its height at the bin
   centre lies between ``prediction - (step_tolerance + slope_change * d)`` and ``prediction +
   step_tolerance + min(slope_change * d, max_rise)`` (``d`` the distance from the last bin of the
   sector whose own plane was accepted): a grade change over an unseen stretch explains a rise or
   a fall growing with d, but a rise over ~1 m is an object's top (a car's bonnet, a wall's
   lowest visible ring) seen past an occlusion, not the road. Else (or with fewer than
   ``min_seeds`` seeds) the bin carries the previous plane, extended.
4. **Cross-sector check** (after each ring). The ground is one smooth surface: a bin without an
   accepted plane of its own whose carried plane is more than ``step_tolerance`` off the median of
   its neighbours' accepted planes (the ``cross_sectors`` sectors each side, at least
   ``cross_min`` of them, each evaluated at this bin's centre) takes that median neighbour's
   plane. A sector that lost the ground (its extrapolation ran under a ramp or over a gap) picks
   it up again from the sectors beside it. Last, a plane is lowered under its bin's lowest point
   of any kind (nothing lies below the ground); the next ring predicts from these planes.
5. **Labels.** A point of a vertical cell is ground if it lies at most ``vertical_threshold``
   above its bin's plane (the road at a car's side, not the wall's base above it). Any other point
   is ground if it lies at most ``height_threshold`` above its bin's plane, or (curb-aware) at most
   ``curb_height`` above it and within ``height_threshold`` of a neighbouring bin's plane (a
   sidewalk in a bin whose plane is the road's).

Works in any frame whose z axis points up and whose origin is ``origin_height`` above the ground
directly below it (the LIDAR_TOP sensor frame, ~1.84 m up; its yaw does not matter).
"""
from __future__ import annotations

import functools
import math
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
    seed_band: float = 0.10          # seeds: within this of a bin's lowest non-vertical point (from the prediction)
    min_seeds: int = 2
    slope_prior: float = 2.0         # ridge weight (m^2) pulling a plane's slope to the last one
    step_tolerance: float = 0.25     # accepted height change between planes (curbs, noise)
    slope_change: float = 0.10       # plus this per metre between bin centres
    max_slope: float = 0.35          # steepest accepted plane
    max_rise: float = 1.0            # ... but a rise above the prediction at most step_tolerance + this
    cross_sectors: int = 2           # cross-sector check: this many sectors each side,
    cross_min: int = 2               # ... at least this many of them with an accepted plane
    height_threshold: float = 0.15   # points up to this above their plane are ground
    curb_height: float = 2.0         # neighbour test: up to this above, on a neighbour bin's plane
    column_sectors: int = 1080       # fine grid of the vertical-column test
    column_size: float = 0.25
    column_height: float = 3.0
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
        if any(abs(v / self.column_size - round(v / self.column_size)) > 1e-9 for v in e):
            raise ValueError("GroundParams.zone_edges must be multiples of column_size")
        if self.column_sectors % self.n_sectors:
            raise ValueError("GroundParams.column_sectors must be a multiple of n_sectors")
        if self.cross_sectors < 0:
            raise ValueError("GroundParams.cross_sectors must be >= 0")


@nb.njit(cache=True, inline="always")
def _turns(y, x):
    """(atan2(y, x) + pi) / (2 pi) in [0, 1] (an 11th-order minimax arctangent on
    [0, 1] and the octant symmetries: under 3e-7 turns, far below a 1/3 degree column sector).
    Branch-free (selects only, no division check), so a loop over points vectorises."""
    ax, ay = abs(x), abs(y)
    mx = max(ax, ay)
    t = min(ax, ay) / mx              # nan at the origin, replaced below
    t2 = t * t
    a = t * (0.99997726 + t2 * (-0.33262347 + t2 * (0.19354346 + t2 * (-0.11643287
             + t2 * (0.05265332 + t2 * -0.01172120)))))
    a = 0.5 * np.pi - a if ay > ax else a
    a = np.pi - a if x < 0.0 else a
    a = -a if math.copysign(1.0, y) < 0.0 else a   # as arctan2: -0.0 is below the negative x axis
    return 0.5 if mx == 0.0 else (a + np.pi) * (0.5 / np.pi)


@nb.njit(cache=True, error_model="numpy")
def polar_cells(x, y, z, column_sectors, column_size, n_columns, sector_ratio, ring_of_column,
                first_column, ring_width):
    """Zone bin of every point and its fine column cell within that bin, from one arctangent and
    one sqrt per point; the number of points in each bin; whether every coordinate is finite.

    NumPy equivalent (up to 3e-7 turns of the arctangent, at sector edges)::

        a = (arctan2(y, x) + pi) / (2 pi); r = hypot(x, y)
        sc = minimum(floor(a * column_sectors), column_sectors - 1)     # column sector
        rc = minimum(floor(r / column_size), n_columns - 1)             # column ring
        ring = ring_of_column[rc]
        zone = (sc // sector_ratio) * n_rings + ring
        cell = (sc % sector_ratio) * ring_width + rc - first_column[ring]
        count = bincount(zone, minlength=column_sectors // sector_ratio * n_rings)
        return zone, cell, count, isfinite([x, y, z]).all()   # <np.int32: n> twice, <np.int64>, bool

    ``ring_of_column[rc]`` is the zone ring of column ring rc (n_rings its max + 1),
    ``first_column[ring]`` that ring's first column ring and ``ring_width`` the widest ring's
    column rings: the column cells nest in the zone bins, (zone, cell) names one column cell.
    Zone and cell of a non-finite point are in range but meaningless.
    """
    n = x.shape[0]
    n_rings = ring_of_column[-1] + 1
    zone = np.empty(n, np.int32)   # the column sector first,
    cell = np.empty(n, np.int32)   # the column ring first
    count = np.zeros(column_sectors // sector_ratio * n_rings, np.int64)
    inv_col = 1.0 / column_size
    inv_ratio = 1.0 / sector_ratio
    finite = True
    for i in range(n):   # without a branch or a table: this loop vectorises
        xi, yi = x[i], y[i]
        finite &= math.isfinite(xi) & math.isfinite(yi) & math.isfinite(z[i])
        a = _turns(yi, xi)
        r = math.sqrt(xi * xi + yi * yi)
        # max(., 0) only keeps a non-finite point's (meaningless) indices in range
        zone[i] = max(min(int(a * column_sectors), column_sectors - 1), 0)
        cell[i] = max(min(int(r * inv_col), n_columns - 1), 0)
    for i in range(n):
        sc, rc = zone[i], cell[i]
        ring = ring_of_column[rc]
        s = int((sc + 0.5) * inv_ratio)   # sc // sector_ratio, without an integer division
        b = s * n_rings + ring
        zone[i] = b
        cell[i] = (sc - s * sector_ratio) * ring_width + rc - first_column[ring]
        count[b] += 1
    return zone, cell, count, finite


@nb.njit(cache=True)
def sort_by_bin(zone, count, x, y, z, cell):
    """Counting sort of the points by zone bin (``count``: the points in each bin).

    NumPy equivalent::

        order = argsort(zone, kind="stable")                          # <np.int32: n>
        start = concatenate([[0], cumsum(count)])                     # <np.int64: n_bins + 1>
        return order, start, x[order], y[order], z[order], cell[order]

    (bin b holds the sorted points start[b]:start[b + 1]).
    """
    n = zone.shape[0]
    n_bins = count.shape[0]
    start = np.empty(n_bins + 1, np.int64)
    fill = np.empty(n_bins, np.int64)
    start[0] = 0
    for b in range(n_bins):
        fill[b] = start[b]
        start[b + 1] = start[b] + count[b]
    order = np.empty(n, np.int32)
    xs = np.empty(n)
    ys = np.empty(n)
    zs = np.empty(n)
    cells = np.empty(n, np.int32)
    for i in range(n):
        b = zone[i]
        j = fill[b]
        fill[b] = j + 1
        order[j] = i
        xs[j] = x[i]
        ys[j] = y[i]
        zs[j] = z[i]
        cells[j] = cell[i]
    return order, start, xs, ys, zs, cells


@nb.njit(cache=True, inline="always")
def _tall_cells(lo, hi, cell, z, low, tall, column_height, column_spread):
    """The vertical-column test of one zone bin (sorted points ``lo:hi``, their fine
    column cells ``cell``): sets ``tall[c]`` for each column cell c of the bin and returns the
    index of the bin's lowest point (the first of equals; -1 for an empty bin).

    NumPy equivalent, per column cell c of the bin::

        pts = cell[lo:hi] == c; zc = z[lo:hi][pts]
        low = zc.min(); high = zc[zc <= low + column_height].max()
        tall[c] = high - low > column_spread

    computed as ``any((zc <= low + column_height) & (zc - low > column_spread))`` (the same: z -
    low rounds monotonically in z). ``low``, ``tall`` and ``seen`` (the bin that last wrote a
    cell; distinct bins, distinct ``b``) are one bin's scratch.
    """
    lowest = -1
    zmin = np.inf
    for i in range(lo, hi):
        low[cell[i]] = np.inf
        tall[cell[i]] = False
    # selects, not branches, from here on: which way a point goes is a coin flip
    for i in range(lo, hi):
        c = cell[i]
        zi = z[i]
        lowest = i if zi < zmin else lowest
        zmin = min(zmin, zi)
        low[c] = min(low[c], zi)
    for i in range(lo, hi):
        c = cell[i]
        zi = z[i]
        tall[c] |= (zi <= low[c] + column_height) & (zi - low[c] > column_spread)
    return lowest


def ring_lookup(edges: np.ndarray, column_size: float, n_columns: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Zone ring of each column ring [k column_size, (k + 1) column_size) (<np.int64: n_columns>;
    rings past the last edge fall in the last zone ring), each zone ring's first column ring
    (<np.int64: n_rings>) and the widest zone ring's number of column rings. Edges must be
    multiples of column_size (checked by GroundParams)."""
    centres = (np.arange(n_columns) + 0.5) * column_size
    ring = np.minimum(np.searchsorted(edges, centres, side="right") - 1, len(edges) - 2)
    n_rings = len(edges) - 1
    first = np.searchsorted(ring, np.arange(n_rings), side="left")
    counts = np.bincount(ring, minlength=n_rings)
    return (np.ascontiguousarray(ring, dtype=np.int64), np.ascontiguousarray(first, dtype=np.int64),
            int(max(counts.max(), 1)))


@nb.njit(cache=True, inline="always")
def _fit_band(x, y, z, vertical, lo, hi, cx, cy, a, b, c, band_lo, band_hi, lam, pb, pc):
    """Ridge least-squares plane z = a' + b' u + c' v (u, v from (cx, cy)) through the points
    ``lo:hi`` not ``vertical`` whose height above the plane (a, b, c) lies in [band_lo, band_hi], the slope
    pulled towards (pb, pc) with weight ``lam``. :return: (n, a', b', c'), n the points used."""
    n = su = sv = sz = suu = suv = svv = suz = svz = 0.0
    for i in range(lo, hi):
        u = x[i] - cx
        v = y[i] - cy
        zi = z[i]
        e = zi - (a + b * u + c * v)
        # a select, not a branch (a seed or not is a coin flip); adding 0.0 to a sum that
        # started at 0.0 leaves it exactly as it was
        w = (not vertical[i]) & (e >= band_lo) & (e <= band_hi)
        n += 1.0 if w else 0.0
        su += u if w else 0.0
        sv += v if w else 0.0
        sz += zi if w else 0.0
        suu += u * u if w else 0.0
        suv += u * v if w else 0.0
        svv += v * v if w else 0.0
        suz += u * zi if w else 0.0
        svz += v * zi if w else 0.0
    if n == 0.0:
        return 0.0, a, b, c
    # normal equations [[n, su, sv], [su, suu + lam, suv], [sv, suv, svv + lam]] (a', b', c')
    # = (sz, suz + lam pb, svz + lam pc), symmetric positive definite: Cramer's rule
    m11 = suu + lam
    m22 = svv + lam
    r1 = suz + lam * pb
    r2 = svz + lam * pc
    c00 = m11 * m22 - suv * suv
    c01 = su * m22 - suv * sv
    c02 = su * suv - m11 * sv
    det = n * c00 - su * c01 + sv * c02
    a_ = (sz * c00 - su * (r1 * m22 - suv * r2) + sv * (r1 * suv - m11 * r2)) / det
    b_ = (n * (r1 * m22 - suv * r2) - sz * c01 + sv * (su * r2 - r1 * sv)) / det
    c_ = (n * (m11 * r2 - r1 * suv) - su * (su * r2 - r1 * sv) + sz * c02) / det
    return n, a_, b_, c_


@nb.njit(cache=True)
def bin_centres(n_sectors, edges):
    """Centre (x, y) of every zone bin (sector-major: bin s * n_rings + k is sector s, ring k).

    NumPy equivalent::

        az = (arange(n_sectors) + 0.5) / n_sectors * 2 pi - pi; rc = (edges[:-1] + edges[1:]) / 2
        return stack([outer(cos(az), rc), outer(sin(az), rc)], -1).reshape(-1, 2)   # <np.float64>
    """
    n_rings = edges.shape[0] - 1
    out = np.empty((n_sectors * n_rings, 2))
    two_pi = 2.0 * np.pi
    for s in range(n_sectors):
        az = (s + 0.5) / n_sectors * two_pi - np.pi
        ca, sa = math.cos(az), math.sin(az)
        for k in range(n_rings):
            rc = 0.5 * (edges[k] + edges[k + 1])
            out[s * n_rings + k, 0] = rc * ca
            out[s * n_rings + k, 1] = rc * sa
    return out


@nb.njit(cache=True)
def fit_planes(x, y, z, cell, start, n_cells, column_height, column_spread, n_sectors, centres,
               start_height, seed_band, min_seeds, slope_prior, step_tolerance, slope_change,
               max_slope, max_rise, cross_sectors, cross_min):
    """Vertical cells (module docstring, step 2) and the ground plane of every zone bin by the
    outward walk (steps 3-4), bin by bin: a bin's column test runs as the walk reaches it, on
    points still in cache.

    The points come sorted by bin, bin ``b`` holding ``start[b]:start[b + 1]`` (:func:`sort_by_bin`),
    ``cell`` their fine column cells within the bin (``n_cells`` per bin, :func:`polar_cells`);
    ``centres`` the bins' centres (:func:`bin_centres`).

    :return: (planes, vertical). planes <np.float64: n_sectors * n_rings, 6>: (centre x, centre
        y, a, b, c, how) of each bin, the plane being z = a + b (x - centre x) + c (y - centre y);
        ``how`` is 1 where the bin's own fit was accepted, 3 where it took a neighbour sector's
        plane, 0 or 2 where it carries the previous bin's plane (without seeds, or with its fit
        rejected). vertical <np.bool: n>: whether each point's column cell is vertical
        (:func:`_tall_cells`).
    """
    n_bins = centres.shape[0]
    n_rings = n_bins // n_sectors
    lowest = np.full(n_bins, -1, np.int64)   # the bin's lowest point of any kind
    vertical = np.empty(z.shape[0], np.bool_)
    low = np.empty(n_cells)                 # one bin's column-cell scratch
    tall = np.empty(n_cells, np.bool_)
    fill = np.empty(n_sectors, np.int64)
    planes = np.empty((n_bins, 6))   # every entry is written below
    # element by element, not ``planes[:, :2] = centres``: an array-to-slice assignment makes
    # numba compile its shape-mismatch message (string formatting, about 2 s on a cold cache)
    for b in range(n_bins):
        planes[b, 0] = centres[b, 0]
        planes[b, 1] = centres[b, 1]
    # the walk's state per sector: the previous plane (origin, height, slope) and the centre of
    # the last bin whose own plane was accepted
    px = np.zeros(n_sectors)
    py = np.zeros(n_sectors)
    pa = np.full(n_sectors, start_height)
    pb = np.zeros(n_sectors)
    pc = np.zeros(n_sectors)
    ax = np.zeros(n_sectors)
    ay = np.zeros(n_sectors)
    hn = np.empty(max(2 * cross_sectors, 1))
    hq = np.empty(max(2 * cross_sectors, 1), np.int64)
    for k in range(n_rings):
        for s in range(n_sectors):
            b = s * n_rings + k
            cx, cy = planes[b, 0], planes[b, 1]
            pred = pa[s] + pb[s] * (cx - px[s]) + pc[s] * (cy - py[s])
            a_new, b_new, c_new = pred, pb[s], pc[s]
            planes[b, 5] = 0.0
            lo, hi = start[b], start[b + 1]
            # seeds: within seed_band of the lowest non-vertical point, heights taken from the
            # predicted plane (so a grade does not confine them to the bin's near edge)
            lowest[b] = _tall_cells(lo, hi, cell, z, low, tall, column_height, column_spread)
            emin = np.inf
            for i in range(lo, hi):
                v = tall[cell[i]]
                vertical[i] = v
                e = z[i] - (pred + pb[s] * (x[i] - cx) + pc[s] * (y[i] - cy))
                emin = emin if v else min(emin, e)
            if hi - lo < min_seeds:
                emin = np.inf
            if emin < np.inf:
                n, fa, fb, fc = _fit_band(x, y, z, vertical, lo, hi, cx, cy, pred, pb[s], pc[s],
                                          emin, emin + seed_band, slope_prior, pb[s], pc[s])
                d = math.sqrt((cx - ax[s]) ** 2 + (cy - ay[s]) ** 2)
                # the ground may rise above the prediction by a bounded amount, fall by any
                # that a grade change over the unseen stretch d explains
                allow = step_tolerance + slope_change * d
                if (n >= min_seeds and pred - allow <= fa <= pred + min(allow, step_tolerance + max_rise)
                        and fb * fb + fc * fc <= max_slope * max_slope):
                    a_new, b_new, c_new = fa, fb, fc
                    ax[s], ay[s] = cx, cy
                    planes[b, 5] = 1.0
                else:
                    planes[b, 5] = 2.0
            planes[b, 2] = a_new
            planes[b, 3] = b_new
            planes[b, 4] = c_new
        # cross-sector check: the ground is one smooth surface. A bin without an accepted plane
        # of its own whose carried plane is more than step_tolerance off the median of its
        # neighbours' accepted planes (at least cross_min of the 2 cross_sectors nearest
        # sectors, each evaluated at this bin's centre) takes the median neighbour's plane.
        for s in range(n_sectors):
            b = s * n_rings + k
            fill[s] = -1
            if planes[b, 5] == 1.0:
                continue
            cx, cy = planes[b, 0], planes[b, 1]
            m = 0
            for j in range(-cross_sectors, cross_sectors + 1):
                if j == 0:
                    continue
                q = _wrap(s + j, n_sectors) * n_rings + k
                if planes[q, 5] != 1.0:
                    continue
                h = planes[q, 2] + planes[q, 3] * (cx - planes[q, 0]) + planes[q, 4] * (cy - planes[q, 1])
                t = m   # insertion sort, keeping the bin index alongside
                while t > 0 and hn[t - 1] > h:
                    hn[t] = hn[t - 1]
                    hq[t] = hq[t - 1]
                    t -= 1
                hn[t] = h
                hq[t] = q
                m += 1
            if m >= cross_min and m > 0 and abs(hn[(m - 1) >> 1] - planes[b, 2]) > step_tolerance:
                fill[s] = hq[(m - 1) >> 1]
        for s in range(n_sectors):
            b = s * n_rings + k
            q = fill[s]
            if q >= 0:
                cx, cy = planes[b, 0], planes[b, 1]
                planes[b, 2] = planes[q, 2] + planes[q, 3] * (cx - planes[q, 0]) + planes[q, 4] * (cy - planes[q, 1])
                planes[b, 3] = planes[q, 3]
                planes[b, 4] = planes[q, 4]
                planes[b, 5] = 3.0
        for s in range(n_sectors):
            b = s * n_rings + k
            cx, cy = planes[b, 0], planes[b, 1]
            j = lowest[b]
            if j >= 0:
                # nothing lies below the ground: lower the plane under the bin's lowest point
                over = planes[b, 2] + planes[b, 3] * (x[j] - cx) + planes[b, 4] * (y[j] - cy) - z[j]
                if over > 0.0:
                    planes[b, 2] -= over
            px[s], py[s], pa[s], pb[s], pc[s] = cx, cy, planes[b, 2], planes[b, 3], planes[b, 4]
    return planes, vertical


@nb.njit(cache=True, inline="always")
def _wrap(s, n):
    """``s % n`` (n > 0) by adding or subtracting n: no integer division for s near [0, n)."""
    while s < 0:
        s += n
    while s >= n:
        s -= n
    return s


@nb.njit(cache=True, inline="always")
def _height_over(planes, q, x, y, z):
    """Height of (x, y, z) above bin q's plane (rows of :func:`fit_planes`)."""
    return z - (planes[q, 2] + planes[q, 3] * (x - planes[q, 0]) + planes[q, 4] * (y - planes[q, 1]))


@nb.njit(cache=True)
def label_points(x, y, z, vertical, start, order, planes, n_sectors, n_rings, height_threshold,
                 curb_height, vertical_threshold):
    """Step 5 of the module docstring, on the points sorted by bin (:func:`sort_by_bin`).

    :return: <np.bool: n> in the original point order (sorted point j is point ``order[j]``),
        True for ground.
    """
    out = np.empty(z.shape[0], np.bool_)
    nb4 = np.empty(4, np.int64)   # the bin's neighbours: next and previous ring, next and previous sector
    for s in range(n_sectors):
        s_next = _wrap(s + 1, n_sectors)
        s_prev = _wrap(s - 1, n_sectors)
        for k in range(n_rings):
            b = s * n_rings + k
            lo, hi = start[b], start[b + 1]
            if lo == hi:
                continue
            m = 0
            if k + 1 < n_rings:
                nb4[m] = b + 1
                m += 1
            if k > 0:
                nb4[m] = b - 1
                m += 1
            nb4[m] = s_next * n_rings + k
            nb4[m + 1] = s_prev * n_rings + k
            m += 2
            for i in range(lo, hi):
                xi, yi, zi = x[i], y[i], z[i]
                h = _height_over(planes, b, xi, yi, zi)
                v = vertical[i]
                ground = (h <= vertical_threshold) if v else (h <= height_threshold)
                if not (v or ground) and h <= curb_height:
                    # a raised flat surface (sidewalk, verge) in a bin whose plane is the road's:
                    # its cell is not vertical, so up to curb_height is ground
                    for t in range(m):
                        if abs(_height_over(planes, nb4[t], xi, yi, zi)) <= height_threshold:
                            ground = True
                            break
                out[order[i]] = ground
    return out


@nb.njit(cache=True)
def _segment(x, y, z, column_sectors, column_size, n_columns, sector_ratio, ring_of_column,
             first_column, width, n_sectors, centres, start_height, column_height, column_spread,
             seed_band, min_seeds, slope_prior, step_tolerance, slope_change, max_slope, max_rise,
             cross_sectors, cross_min, height_threshold, curb_height, vertical_threshold):
    """The four kernels in a row (one compiled call per sweep): :return: (<np.bool: n> ground,
    whether every coordinate was finite; when not, the mask is empty)."""
    n_rings = first_column.shape[0]
    zone, cell, count, finite = polar_cells(x, y, z, column_sectors, column_size, n_columns,
                                            sector_ratio, ring_of_column, first_column, width)
    if not finite:
        return np.empty(0, np.bool_), False
    # every kernel after this one reads the points bin by bin: sort them once
    order, start, xs, ys, zs, cells = sort_by_bin(zone, count, x, y, z, cell)
    planes, vertical = fit_planes(xs, ys, zs, cells, start, sector_ratio * width, column_height,
                                  column_spread, n_sectors, centres, start_height, seed_band,
                                  min_seeds, slope_prior, step_tolerance, slope_change, max_slope,
                                  max_rise, cross_sectors, cross_min)
    return label_points(xs, ys, zs, vertical, start, order, planes, n_sectors, n_rings,
                        height_threshold, curb_height, vertical_threshold), True


@functools.lru_cache(maxsize=8)
def _ring_lut(edges: tuple[float, ...], column_size: float, n_columns: int):
    e = np.asarray(edges, dtype=np.float64)
    return (e,) + ring_lookup(e, column_size, n_columns)


def segment_ground(points: np.ndarray, params: GroundParams = GroundParams()) -> np.ndarray:
    """Ground mask of a sweep.

    :param points: <np.float: 3+, n> (x, y, z, ...) in a z-up frame whose origin is
        ``params.origin_height`` above the ground (e.g. the LIDAR_TOP sensor frame).
        Must be finite (see :func:`ogmbench.validation.drop_nonfinite`).
    :return: <np.bool: n>, True for ground returns.
    """
    pts = np.asarray(points)
    if pts.dtype != np.float64 or pts.ndim != 2 or pts.shape[0] < 3:
        pts = as_points(pts, "points")    # checks (and converts) anything else
    # the three rows as they are where contiguous (a slice of a wider array is): no copy
    x, y, z = (np.ascontiguousarray(pts[k]) for k in range(3))
    if x.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    ground, finite = _segment(x, y, z, *_kernel_args(params))
    if not finite:
        raise ValueError("points contains NaN or Inf; drop them first (drop_nonfinite)")
    return ground


@functools.lru_cache(maxsize=32)
def _kernel_args(p: GroundParams) -> tuple:
    """The parameters as :func:`_segment` takes them (after ``x, y, z``), made once per params."""
    n_col = max(1, int(np.ceil(p.max_range / p.column_size)))
    edges, ring_of_column, first_column, width = _ring_lut(p.zone_edges, p.column_size, n_col)
    return (p.column_sectors, p.column_size, n_col, p.column_sectors // p.n_sectors,
            ring_of_column, first_column, width, p.n_sectors, bin_centres(p.n_sectors, edges),
            -p.origin_height,
            p.column_height, p.column_spread, p.seed_band, p.min_seeds, p.slope_prior,
            p.step_tolerance, p.slope_change, p.max_slope, p.max_rise, p.cross_sectors,
            p.cross_min, p.height_threshold, p.curb_height, p.vertical_threshold)
