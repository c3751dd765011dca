"""Inverse sensor model: one LiDAR sweep to a per-cell measurement (unknown / free / occupied).

The rule (docs/kernels.md, "Inverse sensor model"), per sweep:

- every non-ground return inside the grid marks its cell OCCUPIED;
- from the sensor's cell, an exact 2-D grid traversal (Amanatides & Woo 1987) visits every cell
  the ray segment sensor -> return passes through; visited cells become FREE;
- a ray stops at the first cell that is OCCUPIED in this sweep (cells behind stay as they are);
- a ground return's ray marks its whole length free, end cell included (unless occupied);
- optionally, azimuth sectors with no return at all get a free ray to the grid edge
  (``free_to_edge_sectors``), and the ego vehicle's footprint gets a fixed state.

The result is a ``uint8`` state grid; :mod:`ogmbench.data.fusion` turns it into masses. Occupied
cells are marked before any ray is traced, so the result does not depend on point order.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from ogmbench.grid import GridSpec
from ogmbench.validation import as_finite_vector, as_mask, as_points

UNKNOWN = np.uint8(0)
FREE = np.uint8(1)
OCCUPIED = np.uint8(2)


@dataclass(frozen=True)
class RayCastParams:
    """Options of :func:`ray_cast_sweep`.

    :param free_to_edge_sectors: 0 (off) or the number of azimuth sectors around the sensor;
        a sector holding no return gets a free ray along its centre to the grid edge (open sky).
    :param ego_footprint: (x_min, x_max, y_min, y_max) of the ego body in the ego frame, or None.
    :param ego_footprint_state: "occupied" or "free", the state given to footprint cells.
    """

    free_to_edge_sectors: int = 0
    ego_footprint: tuple[float, float, float, float] | None = None
    ego_footprint_state: str = "occupied"

    def __post_init__(self) -> None:
        if self.free_to_edge_sectors < 0:
            raise ValueError("free_to_edge_sectors must be >= 0")
        if self.ego_footprint_state not in ("occupied", "free"):
            raise ValueError("ego_footprint_state must be 'occupied' or 'free'")
        if self.ego_footprint is not None and len(self.ego_footprint) != 4:
            raise ValueError("ego_footprint must be (x_min, x_max, y_min, y_max)")


@nb.njit(cache=True)
def mark_hits(u, v, is_ground, state):
    """Mark the cells of non-ground returns occupied, in place.

    ``u, v`` are continuous grid coordinates (``u = x / res + W/2``, ``v = y / res + H/2``), so the
    cell is ``row = H - 1 - floor(v)``, ``col = floor(u)``. NumPy equivalent::

        r, c = H - 1 - floor(v), floor(u); keep = ~is_ground & inside(r, c)
        state[r[keep], c[keep]] = OCCUPIED
    """
    h, w = state.shape
    for i in range(u.shape[0]):
        if is_ground[i]:
            continue
        fu = np.floor(u[i])
        fv = np.floor(v[i])
        if fu < 0 or fu >= w or fv < 0 or fv >= h:
            continue
        state[h - 1 - int(fv), int(fu)] = 2


@nb.njit(cache=True)
def trace_free(u0, v0, u1, v1, mark_end, state):
    """Walk the cells of segment (u0, v0) -> (u1, v1) (Amanatides-Woo), marking them free.

    Cells are visited in order from the start cell; the walk stops at the first OCCUPIED cell
    (left as is) or on leaving the grid. The end cell is marked free only if ``mark_end``.
    Exactly ``|dcol| + |drow|`` steps separate start and end cells; at an exact corner crossing
    the y step is taken first. The start cell must be inside the grid.
    """
    h, w = state.shape
    ix = int(np.floor(u0))
    iy = int(np.floor(v0))
    ex = int(np.floor(u1))
    ey = int(np.floor(v1))
    du = u1 - u0
    dv = v1 - v0
    step_x = 1 if du > 0 else -1
    step_y = 1 if dv > 0 else -1
    if du != 0.0:
        t_delta_x = abs(1.0 / du)
        t_max_x = ((ix + 1 - u0) if du > 0 else (u0 - ix)) * t_delta_x
    else:
        t_delta_x = np.inf
        t_max_x = np.inf
    if dv != 0.0:
        t_delta_y = abs(1.0 / dv)
        t_max_y = ((iy + 1 - v0) if dv > 0 else (v0 - iy)) * t_delta_y
    else:
        t_delta_y = np.inf
        t_max_y = np.inf
    n_steps = abs(ex - ix) + abs(ey - iy)
    for k in range(n_steps + 1):
        if ix < 0 or ix >= w or iy < 0 or iy >= h:
            return
        row = h - 1 - iy
        s = state[row, ix]
        if s == 2:
            return
        if k == n_steps:
            if mark_end and s == 0:
                state[row, ix] = 1
            return
        if s == 0:  # write only on change: rays share cells, and shared writes thrash caches
            state[row, ix] = 1
        if ix == ex:
            iy += step_y
            t_max_y += t_delta_y
        elif iy == ey:
            ix += step_x
            t_max_x += t_delta_x
        elif t_max_x < t_max_y:
            ix += step_x
            t_max_x += t_delta_x
        else:
            iy += step_y
            t_max_y += t_delta_y


@nb.njit(cache=True, inline="always")
def pseudo_angle(du, dv):
    """A cheap stand-in for ``atan2(dv, du)`` with the same order: monotone in the angle,
    in [-2, 2], cut at the -u direction (angle ±pi maps to +2 / -2)."""
    a = abs(du) + abs(dv)
    if a == 0.0:
        return 0.0
    q = dv / a
    if du >= 0.0:
        return q
    return 2.0 - q if dv >= 0.0 else -2.0 - q


@nb.njit(cache=True, inline="always")
def sector_of(p, n_sectors):
    """Sector index ``floor((p + 2) / 4 * n_sectors)`` of a pseudo-angle, clipped to the range."""
    s = int((p + 2.0) * 0.25 * n_sectors)
    return min(max(s, 0), n_sectors - 1)


@nb.njit(cache=True)
def _mark_span(depth, lo, hi, dmin):
    # callers pass lo as an int64 (np.int64(0), not the literal 0: one specialisation to compile)
    for s in range(lo, hi + 1):
        if dmin < depth[s]:
            depth[s] = dmin


@nb.njit(cache=True)
def free_depth_per_sector(state, su, sv, n_sectors):
    """Per sector, a distance within which every cell a ray of that sector crosses is FREE.

    ``depth[s]`` is the smallest distance from the sensor (su, sv) to a *boundary* cell (a
    non-FREE cell with a FREE 4-neighbour) whose angular span, in pseudo-angle and widened by one
    sector, meets sector s; +inf if none, 0 everywhere if the sensor's own cell is not FREE.

    Why boundary cells suffice: a walk is 4-connected and starts in the (FREE) sensor cell, so the
    first non-FREE cell it enters is entered from a FREE 4-neighbour, i.e. is a boundary cell,
    and it lies in the walk's sector no closer than that cell's distance. Spans from the corners
    and the widening only shrink ``depth``, so the bound is conservative.
    """
    h, w = state.shape
    depth = np.full(n_sectors, np.inf)
    if state[h - 1 - int(np.floor(sv)), int(np.floor(su))] != 1:
        depth[:] = 0.0
        return depth
    for r in range(h):
        for c in range(w):
            if state[r, c] == 1:
                continue
            if not ((r > 0 and state[r - 1, c] == 1) or (r < h - 1 and state[r + 1, c] == 1)
                    or (c > 0 and state[r, c - 1] == 1) or (c < w - 1 and state[r, c + 1] == 1)):
                continue
            u_lo, u_hi = float(c), float(c + 1)
            v_lo, v_hi = float(h - 1 - r), float(h - r)
            dx = max(u_lo - su, 0.0, su - u_hi)
            dy = max(v_lo - sv, 0.0, sv - v_hi)
            dmin = np.sqrt(dx * dx + dy * dy)
            if u_lo <= su <= u_hi and v_lo <= sv <= v_hi:  # the sensor is on this cell's edge
                _mark_span(depth, np.int64(0), n_sectors - 1, dmin)
                continue
            p_min, p_max = 4.0, -4.0
            up_min, lo_max = 4.0, -4.0  # for a cell straddling the cut
            for cu in (u_lo, u_hi):
                for cv in (v_lo, v_hi):
                    p = pseudo_angle(cu - su, cv - sv)
                    p_min = min(p_min, p)
                    p_max = max(p_max, p)
                    if cv - sv >= 0.0:
                        up_min = min(up_min, p)
                    else:
                        lo_max = max(lo_max, p)
            # Straddles the -u direction (the pseudo-angle's cut): two intervals. A cell whose top
            # edge lies on the cut (sv == v_hi) is below it: its corners there are at -2, not +2.
            if u_hi <= su and v_lo < sv <= v_hi:
                _mark_span(depth, max(sector_of(up_min, n_sectors) - 1, 0), n_sectors - 1, dmin)
                _mark_span(depth, np.int64(0), min(sector_of(lo_max, n_sectors) + 1, n_sectors - 1),
                           dmin)
            else:
                _mark_span(depth, max(sector_of(p_min, n_sectors) - 1, 0),
                           min(sector_of(p_max, n_sectors) + 1, n_sectors - 1), dmin)
    return depth


@nb.njit(cache=True)
def trace_rays(u, v, is_ground, su, sv, state, n_sectors=512, n_depth_sectors=4096):
    """Trace a free ray from the sensor (su, sv) to every return (ground rays keep their end).

    The same cells as calling ``trace_free(su, sv, u[i], v[i], is_ground[i], state)`` for every
    i, but most of the work is skipped: all rays leave one point, so near the sensor they cross
    the same cells thousands of times. First the longest ray of each of ``n_sectors`` azimuth
    sectors is traced; then :func:`free_depth_per_sector` bounds, per sector of a finer split
    (``n_depth_sectors``; any split gives a valid bound, a finer one a tighter bound but more
    sectors to mark per cell), the distance inside which every cell is already FREE; every other
    ray starts its walk at that distance along its own segment (a sub-segment visits the same
    cells as the tail of the full walk), and rays that end inside it are skipped.
    """
    n = u.shape[0]
    if n == 0:
        return
    sector = np.empty(n, dtype=np.int32)
    depth_sector = np.empty(n, dtype=np.int32)
    length2 = np.empty(n, dtype=np.float64)
    longest = np.full(n_sectors, -1, dtype=np.int64)
    for i in range(n):
        du = u[i] - su
        dv = v[i] - sv
        p = pseudo_angle(du, dv)
        s = sector_of(p, n_sectors)
        sector[i] = s
        depth_sector[i] = sector_of(p, n_depth_sectors)
        length2[i] = du * du + dv * dv
        j = longest[s]
        if j < 0 or length2[i] > length2[j]:
            longest[s] = i
    for s in range(n_sectors):
        if longest[s] >= 0:
            i = longest[s]
            trace_free(su, sv, u[i], v[i], is_ground[i], state)
    depth = free_depth_per_sector(state, su, sv, n_depth_sectors)
    for i in range(n):
        if longest[sector[i]] == i:
            continue
        r0 = depth[depth_sector[i]] - 1e-6
        if r0 <= 0.0:
            trace_free(su, sv, u[i], v[i], is_ground[i], state)
            continue
        if length2[i] <= r0 * r0:
            continue
        f = r0 / np.sqrt(length2[i])
        trace_free(su + f * (u[i] - su), sv + f * (v[i] - sv), u[i], v[i], is_ground[i], state)


@nb.njit(cache=True)
def trace_rays_naive(u, v, is_ground, su, sv, state):
    """Reference for :func:`trace_rays`: one full Amanatides-Woo walk per return."""
    for i in range(u.shape[0]):
        trace_free(su, sv, u[i], v[i], is_ground[i], state)


@nb.njit(cache=True)
def trace_empty_sectors(u, v, su, sv, n_sectors, reach, state):
    """Free rays to distance ``reach`` (grid units) along sectors that hold no return.

    A sector is ``floor((atan2(v - sv, u - su) + pi) / 2pi * n_sectors)``; rays follow the
    centre azimuth of each empty sector.
    """
    counts = np.zeros(n_sectors, dtype=np.int64)
    two_pi = 2.0 * np.pi
    for i in range(u.shape[0]):
        s = int((math.atan2(v[i] - sv, u[i] - su) + np.pi) / two_pi * n_sectors)
        if s >= n_sectors:
            s = n_sectors - 1
        counts[s] += 1
    for s in range(n_sectors):
        if counts[s] == 0:
            azimuth = (s + 0.5) / n_sectors * two_pi - np.pi
            trace_free(su, sv, su + reach * math.cos(azimuth), sv + reach * math.sin(azimuth),
                       True, state)


def _footprint_mask(grid: GridSpec, footprint) -> np.ndarray:
    x, y = grid.cell_centres()
    x_min, x_max, y_min, y_max = footprint
    return (x >= x_min) & (x <= x_max) & (y >= y_min) & (y <= y_max)


def ray_cast_sweep(points_ego: np.ndarray, is_ground: np.ndarray, sensor_xy,
                   grid: GridSpec = GridSpec(), params: RayCastParams = RayCastParams()
                   ) -> np.ndarray:
    """Measurement grid of one sweep.

    :param points_ego: <np.float: 2+, n> finite returns in the ego frame (x, y, ...).
    :param is_ground: <np.bool: n> ground mask of the returns.
    :param sensor_xy: (x, y) of the sensor in the ego frame; must lie inside the grid.
    :return: <np.uint8: H, W> with UNKNOWN (0), FREE (1), OCCUPIED (2).
    """
    pts = as_points(points_ego, "points_ego", rows=2, finite=True)
    ground = as_mask(is_ground, "is_ground", pts.shape[1])
    sx, sy = as_finite_vector(sensor_xy, "sensor_xy", 2)
    inv_res = 1.0 / grid.resolution
    su = sx * inv_res + grid.width / 2
    sv = sy * inv_res + grid.height / 2
    if not (0 <= su < grid.width and 0 <= sv < grid.height):
        raise ValueError(f"sensor_xy {tuple(sensor_xy)} lies outside the grid {grid.extent}")
    u = pts[0] * inv_res + grid.width / 2
    v = pts[1] * inv_res + grid.height / 2
    state = np.zeros(grid.shape, dtype=np.uint8)
    mark_hits(u, v, ground, state)
    trace_rays(u, v, ground, su, sv, state)
    if params.free_to_edge_sectors:
        reach = float(np.hypot(grid.width, grid.height))
        trace_empty_sectors(u, v, su, sv, params.free_to_edge_sectors, reach, state)
    if params.ego_footprint is not None:
        value = OCCUPIED if params.ego_footprint_state == "occupied" else FREE
        state[_footprint_mask(grid, params.ego_footprint)] = value
    return state
