"""Numba ray casting against the ground and upright oriented boxes.

The ground is the plane z = 0 (``--terrain flat``) or a bilinear height raster
(``--terrain varied``, :mod:`ogmbench.data.sim.terrain`), which rays reach by Lipschitz-safe marching.

Culling: boxes are binned by the azimuth interval their footprint subtends from the sensor, each
bin's list sorted by the footprint's nearest horizontal distance; a ray walks only its own bin and
stops as soon as the next box cannot be nearer than the hit it already has, and skips the boxes it
passes over (or under) before it reaches their footprint. One set of bins serves every ray of a
sweep or image from the same origin.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from ogmbench import libm
from ogmbench.data.sim.terrain import TILE_CELLS, march_ground
from ogmbench.libm import fused_multiply_add

N_BINS = 720  # 0.5 degree azimuth bins


@nb.njit(cache=True)
def build_bins(ox, oy, centre, half, cos_y, sin_y, max_range, n_bins):
    """Azimuth bins of boxes seen from (ox, oy).

    :param centre: <np.float64: m, 3>; ``half``: <np.float64: m, 3> half (length, width, height);
        ``cos_y``, ``sin_y``: <np.float64: m> of each box's yaw.
    :return: (start <np.int64: n_bins + 1>, items <np.int64: k>, dmin <np.float64: m>): the boxes of
        bin b are ``items[start[b]:start[b+1]]``, nearest first; ``dmin`` is each box's nearest
        horizontal distance from the origin (inf when beyond ``max_range``).
    """
    m = centre.shape[0]
    lo = np.zeros(m, np.int64)
    hi = np.zeros(m, np.int64)
    dmin = np.full(m, np.inf)
    two_pi = 2.0 * math.pi
    bw = two_pi / n_bins
    for i in range(m):
        dx = ox - centre[i, 0]
        dy = oy - centre[i, 1]
        lx = cos_y[i] * dx + sin_y[i] * dy
        ly = -sin_y[i] * dx + cos_y[i] * dy
        ex = max(abs(lx) - half[i, 0], 0.0)
        ey = max(abs(ly) - half[i, 1], 0.0)
        d = math.sqrt(ex * ex + ey * ey)
        if d > max_range:
            continue
        dmin[i] = d
        if d == 0.0:  # origin above/inside the footprint: every azimuth
            lo[i] = 0
            hi[i] = n_bins - 1
            continue
        a0 = math.atan2(centre[i, 1] - oy, centre[i, 0] - ox)
        amin = 0.0
        amax = 0.0
        for cx in (-1.0, 1.0):
            for cy in (-1.0, 1.0):
                px = centre[i, 0] + cos_y[i] * cx * half[i, 0] - sin_y[i] * cy * half[i, 1]
                py = centre[i, 1] + sin_y[i] * cx * half[i, 0] + cos_y[i] * cy * half[i, 1]
                da = math.atan2(py - oy, px - ox) - a0
                da = (da + math.pi) % two_pi - math.pi
                amin = min(amin, da)
                amax = max(amax, da)
        b0 = int(math.floor((a0 + amin + math.pi) / bw))
        b1 = int(math.floor((a0 + amax + math.pi) / bw))
        lo[i] = b0
        hi[i] = b1
    order = np.argsort(dmin)
    count = np.zeros(n_bins + 1, np.int64)
    for i in order:
        if not np.isfinite(dmin[i]):
            break
        for b in range(lo[i], hi[i] + 1):
            count[(b % n_bins) + 1] += 1
    start = np.cumsum(count)
    items = np.empty(start[-1], np.int64)
    fill = start[:-1].copy()
    for i in order:
        if not np.isfinite(dmin[i]):
            break
        for b in range(lo[i], hi[i] + 1):
            bb = b % n_bins
            items[fill[bb]] = i
            fill[bb] += 1
    return start, items, dmin


@nb.njit(cache=True, inline="always")
def rotate_row(p, r, m, j):
    """Component j of row r of ``p @ m.T`` (p <n, 3>, m <3, 3>) with the arithmetic of numpy's
    matmul (OpenBLAS dgemm, FMA kernels: fma(p2, m[j, 2], fma(p1, m[j, 1], p0 * m[j, 0]))), so the
    same bits as the product numpy takes for n >= 2 rows (checked when this was written on 230
    million values of camera rays of sizes 16x16 to 1920x1080 and 20 million of lidar
    directions, and by the simulator's pinned digests; a single row takes another path in numpy
    and can differ, so this is used for camera images only)."""
    return fused_multiply_add(p[r, 2], m[j, 2], fused_multiply_add(p[r, 1], m[j, 1], p[r, 0] * m[j, 0]))


@nb.njit(cache=True, inline="always")
def _slab(p, d, h, tn, tf, ax, sg, a):
    """One axis of the slab test: the ray p + t d against |x| <= h, narrowing (tn, tf) and
    recording the entering axis ``a`` and its normal's sign. :return: (tn, tf, ax, sg, ok); ok is
    False when the ray runs parallel outside the slab."""
    if abs(d) < 1e-12:
        return tn, tf, ax, sg, not (p < -h or p > h)
    t1 = (-h - p) / d
    t2 = (h - p) / d
    if t1 > t2:
        t1, t2 = t2, t1
    if t1 > tn:
        tn = t1
        ax = a
        sg = -1.0 if d > 0 else 1.0
    if t2 < tf:
        tf = t2
    return tn, tf, ax, sg, True


@nb.njit(cache=True, inline="always")
def _inside_bin(edge_c, edge_s, b, dx, dy, hxy):
    """Whether direction (dx, dy) (length hxy) lies inside azimuth bin b, between its edges
    b and b + 1 (unit vectors ``edge_c``, ``edge_s``), by more than 1e-9 rad."""
    return (edge_c[b] * dy - edge_s[b] * dx > 1e-9 * hxy
            and dx * edge_s[b + 1] - dy * edge_c[b + 1] > 1e-9 * hxy)


@nb.njit(cache=True)
def cast_rays(origin, dirs, centre, half, cos_y, sin_y, start, items, dmin, n_bins,
              ground, g_x0, g_y0, g_res, max_range, exclude, height, bounds, want_normal, rotation):
    """First hit of each ray from ``origin`` (world frame).

    :param origin: <np.float64: 3>. :param dirs: <np.float64: n, 3> unit directions, in the world
        frame, or in a sensor frame when ``rotation`` <np.float64: 3, 3> (world from sensor) is
        given: each ray is then rotated as it is cast, to the bits of ``dirs @ rotation.T``
        (:func:`rotate_row`), instead of in a pass of its own. <0, 0>: no rotation.
    :param ground: <np.uint8: H, W> ground codes; cell (r, c) covers x in g_x0 + c*g_res.., y in
        g_y0 + r*g_res..; outside it the ground is code 0 (terrain).
    :param exclude: rays ignore boxes with index >= exclude (the ego's body, kept last, for a
        camera that sits inside it), or -1 for none.
    :param height: <np.float32: H, W> ground heights on the ``ground`` raster's cells, or an
        empty <0, 0> array for the plane z = 0; ``bounds`` <np.float32: 2, Ht, Wt> its marching
        bounds (terrain.tile_bounds).
    :param want_normal: False leaves ``normal`` empty (<0, 3>; cameras colour by ``face``).
    :return: (t <np.float64: n> hit distance, inf for none; hit <np.int64: n> box index, -1 ground,
        -2 nothing; normal <np.float64: n, 3> world unit normal at the hit (zeros for nothing);
        code <np.uint8: n>
        ground code of ground hits; face <np.int64: n> the face hit, 6 * box + 2 * axis +
        (1 if its normal points along +axis in the box frame), see :func:`face_normals`; -1 for
        ground and nothing).
    """
    n = dirs.shape[0]
    # every element is written below (no fill pass over the outputs)
    t_out = np.empty(n)
    hit = np.empty(n, np.int64)
    normal = np.zeros((n if want_normal else 0, 3))
    code = np.empty(n, np.uint8)
    face = np.empty(n, np.int64)
    two_pi = 2.0 * math.pi
    bw = two_pi / n_bins
    H, W = ground.shape
    # the origin in every box's frame: per box, not per ray (the same arithmetic as per ray)
    m = centre.shape[0]
    lp = np.empty((m, 3))
    for i in range(m):
        c, s = cos_y[i], sin_y[i]
        px = origin[0] - centre[i, 0]
        py = origin[1] - centre[i, 1]
        lp[i, 0] = c * px + s * py
        lp[i, 1] = -s * px + c * py
        lp[i, 2] = origin[2] - centre[i, 2]
    # the farthest horizontal distance of every footprint from the origin (its farthest corner)
    dmax = np.empty(m)
    for i in range(m):
        far = 0.0
        for cx in (-1.0, 1.0):
            for cy in (-1.0, 1.0):
                ex = abs(lp[i, 0] - cx * half[i, 0])
                ey = abs(lp[i, 1] - cy * half[i, 1])
                far = max(far, ex * ex + ey * ey)
        dmax[i] = math.sqrt(far)
    edge_c = np.empty(n_bins + 1)  # unit vectors of the bin edges: bin b spans edges b, b + 1
    edge_s = np.empty(n_bins + 1)
    for k in range(n_bins + 1):
        edge_c[k] = math.cos(k * bw - math.pi)
        edge_s[k] = math.sin(k * bw - math.pi)
    # the highest ground within reach (tiles whose centre is within max_range + a tile diagonal):
    # a ray rising above it can stop marching
    top_all = -np.inf
    tile_m = g_res * TILE_CELLS
    for tr in range(bounds.shape[1]):
        for tc in range(bounds.shape[2]):
            ex = g_x0 + (tc + 0.5) * tile_m - origin[0]
            ey = g_y0 + (tr + 0.5) * tile_m - origin[1]
            if ex * ex + ey * ey <= (max_range + 3.0 * tile_m) ** 2:
                top_all = max(top_all, bounds[1, tr, tc])
    b = -1
    rotate = rotation.shape[0] == 3
    for r in range(n):
        if rotate:
            dx, dy, dz = rotate_row(dirs, r, rotation, 0), rotate_row(dirs, r, rotation, 1), rotate_row(dirs, r, rotation, 2)
        else:
            dx, dy, dz = dirs[r, 0], dirs[r, 1], dirs[r, 2]
        best = max_range
        best_i = -2
        best_ax = 0
        best_sg = 0.0
        nx = 0.0
        ny = 0.0
        nz = 0.0
        if height.shape[0] == 0:
            if dz < -1e-9:
                tg = -origin[2] / dz
                if tg < best:
                    best = tg
                    best_i = -1
                    nz = 1.0
        hxy = math.sqrt(dx * dx + dy * dy)
        # neighbouring rays mostly share a bin, or lie in the next one: take the last bin or a
        # neighbour of it when the ray lies inside that by a margin (1e-9 rad) far beyond
        # atan2's rounding, so the bin is the one atan2 gives; atan2 only otherwise
        if b >= 0 and _inside_bin(edge_c, edge_s, b, dx, dy, hxy):
            pass
        elif b >= 0 and _inside_bin(edge_c, edge_s, (b + 1) % n_bins, dx, dy, hxy):
            b = (b + 1) % n_bins
        elif b >= 0 and _inside_bin(edge_c, edge_s, (b - 1) % n_bins, dx, dy, hxy):
            b = (b - 1) % n_bins
        else:
            b = int(math.floor((math.atan2(dy, dx) + math.pi) / bw)) % n_bins
        for k in range(start[b], start[b + 1]):
            i = items[k]
            if dmin[i] > best * hxy + 1e-9:
                break  # every later box in this bin is farther than the hit we have
            if exclude >= 0 and i >= exclude:
                continue
            # over the footprint (horizontal distances dmin..dmax) the ray's height, relative to
            # the box centre and times hxy, runs from z_near to z_far: it misses the box when that
            # range lies wholly above the box top or below its bottom (rising over a box, falling
            # under a tree crown, leaving the ego's body above its roof). The margins (1e-6 m,
            # and 1e-9 for near-vertical rays) are far beyond the rounding of dmin, dmax and the
            # slab test, so every box skipped here is one the slab test rejects: same hits.
            z_near = lp[i, 2] * hxy + dz * dmin[i]
            z_far = lp[i, 2] * hxy + dz * dmax[i]
            z_lim = (half[i, 2] + 1e-6) * hxy + 1e-9
            if min(z_near, z_far) > z_lim or max(z_near, z_far) < -z_lim:
                continue
            c, s = cos_y[i], sin_y[i]
            ldx = c * dx + s * dy
            ldy = -s * dx + c * dy
            # slab test, remembering which face the ray enters through; tn only grows and tf
            # only shrinks, so a miss is certain as soon as tn > tf, tf <= 1e-6 or tn >= best
            tn, tf, ax, sg, ok = _slab(lp[i, 0], ldx, half[i, 0], -np.inf, np.inf, -1, 0.0, 0)
            if not ok or tn > tf or tf <= 1e-6 or tn >= best:
                continue
            tn, tf, ax, sg, ok = _slab(lp[i, 1], ldy, half[i, 1], tn, tf, ax, sg, 1)
            if not ok or tn > tf or tf <= 1e-6 or tn >= best:
                continue
            tn, tf, ax, sg, ok = _slab(lp[i, 2], dz, half[i, 2], tn, tf, ax, sg, 2)
            if ok and tn <= tf and tn > 1e-6 and tn < best:
                best = tn
                best_i = i
                best_ax = ax
                best_sg = sg
                if ax == 0:
                    nx, ny, nz = sg * c, sg * s, 0.0
                elif ax == 1:
                    nx, ny, nz = -sg * s, sg * c, 0.0
                else:
                    nx, ny, nz = 0.0, 0.0, sg
        if height.shape[0] != 0:
            # terrain: marched after the boxes, only as far as the nearest box hit
            tg, gnx, gny, gnz = march_ground(height, bounds, top_all, g_x0, g_y0, g_res, origin[0],
                                             origin[1], origin[2], dx, dy, dz, best, 0.05)
            if tg < best:
                best = tg
                best_i = -1
                nx, ny, nz = gnx, gny, gnz
        hit[r] = best_i
        code[r] = 0
        face[r] = -1
        if best_i == -2:
            t_out[r] = np.inf
            continue
        t_out[r] = best
        if want_normal:
            normal[r, 0] = nx
            normal[r, 1] = ny
            normal[r, 2] = nz
        if best_i >= 0:
            face[r] = 6 * best_i + 2 * best_ax + (1 if best_sg > 0 else 0)
        if best_i == -1:
            gx = origin[0] + best * dx
            gy = origin[1] + best * dy
            ci = int(math.floor((gx - g_x0) / g_res))
            ri = int(math.floor((gy - g_y0) / g_res))
            if 0 <= ri < H and 0 <= ci < W:
                code[r] = ground[ri, ci]
    return t_out, hit, normal, code, face


def face_normals(cos_y: np.ndarray, sin_y: np.ndarray) -> np.ndarray:
    """World unit normals of every box face, indexed as ``cast_rays``'s ``face``.

    The same values the kernel writes into ``normal`` (products with +-1 are exact).
    :return: <np.float64: 6 m, 3>.
    """
    m = len(cos_y)
    out = np.zeros((m, 6, 3))
    for sg, k in ((-1.0, 0), (1.0, 1)):
        out[:, 0 + k, 0], out[:, 0 + k, 1] = sg * cos_y, sg * sin_y
        out[:, 2 + k, 0], out[:, 2 + k, 1] = -sg * sin_y, sg * cos_y
        out[:, 4 + k, 2] = sg
    return out.reshape(-1, 3)


_NO_ROTATION = np.zeros((0, 0))


def _read_only(dirs) -> np.ndarray:
    """<np.float64: n, 3> C-contiguous and read-only, whatever the caller passed: the cameras' rays
    are read-only (cached), the lidar's fresh, and numba compiles ``cast_rays`` (seconds, once
    per install) again for each; a read-only view costs nothing and gives one specialisation."""
    dirs = np.ascontiguousarray(dirs, dtype=np.float64)
    if dirs.flags.writeable:
        dirs = dirs.view()
        dirs.flags.writeable = False
    return dirs


class BoxScene:
    """The boxes of one instant (statics + agents present) in the arrays the kernels want.

    :param centre: <np.float64: m, 3>. :param size: <np.float64: m, 3> (length, width, height).
    :param yaw: <np.float64: m>. :param label: <np.int64: m> lidarseg class.
    :param rgb: <np.uint8: m, 3>. :param instance: <np.int64: m> agent index, -1 for statics.
    """

    def __init__(self, centre, size, yaw, label, rgb, instance):
        self.centre = np.ascontiguousarray(centre, dtype=np.float64)
        self.size = np.asarray(size, dtype=np.float64)
        self.half = np.ascontiguousarray(self.size / 2)
        self.yaw = np.asarray(yaw, dtype=np.float64)
        self.cos = libm.cos(self.yaw)
        self.sin = libm.sin(self.yaw)
        self.label = np.asarray(label, dtype=np.int64)
        self.rgb = np.asarray(rgb, dtype=np.uint8)
        self.instance = np.asarray(instance, dtype=np.int64)

    def cast(self, origin, dirs, world, max_range: float, exclude: int = -1):
        """Cast ``dirs`` (<n, 3> world unit vectors) from ``origin``; see :func:`cast_rays`
        (returns its first four outputs; :meth:`cast_faces` all five)."""
        return self.cast_faces(origin, dirs, world, max_range, exclude)[:4]

    def cast_faces(self, origin, dirs, world, max_range: float, exclude: int = -1, normals: bool = True,
                   rotation=None):
        """As :meth:`cast`, plus the face index of every box hit; ``normals=False`` returns an
        empty <0, 3> ``normal`` (faster where only the faces matter); with ``rotation`` (<3, 3>
        world from sensor) ``dirs`` are sensor-frame directions, rotated in the kernel."""
        origin = np.asarray(origin, dtype=np.float64)
        start, items, dmin = build_bins(origin[0], origin[1], self.centre, self.half, self.cos, self.sin,
                                        max_range, N_BINS)
        return cast_rays(origin, _read_only(dirs), self.centre, self.half,
                         self.cos, self.sin, start, items, dmin, N_BINS, world.ground,
                         world.ground_origin[0], world.ground_origin[1], world.ground_res,
                         max_range, exclude, world.height_raster(), world.height_bounds_raster(), normals,
                         _NO_ROTATION if rotation is None else np.ascontiguousarray(rotation, dtype=np.float64))
