"""Terrain relief for ``simulate --terrain varied``: a height raster over the ground raster.

``flat`` (the default, and what the fixed benchmark store was built from) keeps the ground plane
z = 0 and changes nothing. ``varied`` adds, per scene and drawn from a generator of its own (so the
roads, statics and traffic are the same as the flat scene's, only the ground moves):

- a road grade along a random direction that varies along it (vertical curves): the grade at
  along-distance s is ``g0 + g1 sin(2 pi s / wavelength + phase)``, |g0| + |g1| <= 8 %;
- 2-5 humps, dips and ramps: raised-cosine bands across the grade direction, 8-25 m long, with
  a steepest slope of 4-10 %;
- a road crown: the road rises 1.5-2.5 % from its edges, up to 3.5 m in;
- curbs 10-20 cm high: sidewalks and everything beyond them stand that much above the road edge;
- rough verges: terrain cells (grass) get smooth 1 m-scale noise of 3-6 cm standard deviation.

The raster holds the height at each ground-raster cell centre; between centres the ground is the
bilinear interpolant, so a curb is a real face one cell (0.2 m) wide. :func:`tile_bounds` bounds
the ground's slope and height per 2 m tile, which lets the ray caster march in safe steps.
"""
from __future__ import annotations

import math

import cv2
import numba as nb
import numpy as np

from ogmbench import libm
from ogmbench.data.sim import labels as L

TERRAINS = ("flat", "varied")


def terrain_rng(seed: int, index: int) -> np.random.Generator:
    """The terrain's own generator: independent of the scene's, so flat and varied share traffic."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), 0x7E22]))


def generate_height(rng: np.random.Generator, ground: np.ndarray, origin: tuple[float, float],
                    res: float) -> tuple[np.ndarray, dict]:
    """Height raster of one scene.

    :param ground: <np.uint8: H, W> ground codes (labels.GROUND_*); cell (r, c) centre at
        origin + ((c + 0.5) res, (r + 0.5) res).
    :return: (height <np.float32: H, W> in metres, the drawn parameters as a dict).
    """
    H, W = ground.shape
    xs = origin[0] + (np.arange(W, dtype=np.float64) + 0.5) * res
    ys = origin[1] + (np.arange(H, dtype=np.float64) + 0.5) * res
    phi = rng.uniform(-math.pi, math.pi)
    ux, uy = math.cos(phi), math.sin(phi)
    # along-grade coordinate, relative to the scene centre (the ego starts near it)
    s = (xs[None, :] * ux + ys[:, None] * uy).astype(np.float32)
    g_total = rng.uniform(0.03, 0.08)
    share = rng.uniform(0.3, 1.0)
    g0 = g_total * share * rng.choice([-1.0, 1.0])
    g1 = g_total * (1 - share)
    wavelength = rng.uniform(120.0, 300.0)
    phase = rng.uniform(0, 2 * math.pi)
    k = 2 * math.pi / wavelength
    h = g0 * s - (g1 / k) * (libm.cos(k * s + phase) - math.cos(phase))
    features = []
    road = (ground != L.GROUND_TERRAIN) & (ground != L.GROUND_SIDEWALK)
    rr, cc = np.nonzero(road[::25, ::25])
    for _ in range(int(rng.integers(2, 6))):
        j = int(rng.integers(0, len(rr)))
        s0 = float(xs[cc[j] * 25] * ux + ys[rr[j] * 25] * uy)
        length = rng.uniform(8.0, 25.0)
        slope = rng.uniform(0.04, 0.10) * rng.choice([-1.0, 1.0])
        kind = str(rng.choice(["hump", "ramp"]))
        d = np.clip((s - s0) / length, -0.5, 0.5)
        if kind == "hump":   # up and down again (a dip when slope < 0): peak slope pi a / L
            a = slope * length / math.pi
            h += a * 0.5 * (1 + libm.cos(2 * math.pi * d))
        else:                # a change of level: peak slope pi a / (2 L)
            a = 2 * slope * length / math.pi
            h += a * 0.5 * (1 + libm.sin(math.pi * d))
        features.append({"kind": kind, "s": s0, "length": float(length), "rise": float(a)})
    # crown: distance to the road edge, capped
    cross = rng.uniform(0.015, 0.025)
    dist = cv2.distanceTransform(road.astype(np.uint8), cv2.DIST_L2, 5) * res
    h += np.where(road, cross * np.minimum(dist, 3.5), 0.0)
    curb = rng.uniform(0.10, 0.20)
    h += np.where(road, 0.0, curb)
    # rough verges: coarse noise, bilinearly upsampled (1 m scale)
    sigma = rng.uniform(0.03, 0.06)
    step = max(1, int(round(1.0 / res)))
    coarse = rng.normal(0.0, sigma, (H // step + 2, W // step + 2)).astype(np.float32)
    noise = cv2.resize(coarse, ((W // step + 2) * step, (H // step + 2) * step),
                       interpolation=cv2.INTER_LINEAR)[:H, :W]
    h += np.where(ground == L.GROUND_TERRAIN, noise, 0.0)
    params = {"grade": float(g0), "grade_wave": float(g1), "wavelength": float(wavelength),
              "direction": float(phi), "crown": float(cross), "curb": float(curb),
              "verge_roughness": float(sigma), "features": features}
    return np.ascontiguousarray(h, dtype=np.float32), params


TILE_CELLS = 10  # 2 m tiles of the marching bounds


def tile_bounds(height: np.ndarray, res: float, tile: int = TILE_CELLS) -> np.ndarray:
    """Per-tile bounds for the ray march: <np.float32: 2, Ht, Wt>.

    ``[0]`` bounds the bilinear ground's slope (rise per metre, 5 % margin) and ``[1]`` its height,
    each over the tile and its 8 neighbours, so both hold along any step of at most one tile.
    """
    H, W = height.shape
    gx = np.zeros((H, W), np.float32)
    gy = np.zeros((H, W), np.float32)
    if W > 1:
        d = np.abs(np.diff(height, axis=1)) / res
        gx[:, :-1] = d
        gx[:, 1:] = np.maximum(gx[:, 1:], d)
    if H > 1:
        d = np.abs(np.diff(height, axis=0)) / res
        gy[:-1] = d
        gy[1:] = np.maximum(gy[1:], d)
    Ht, Wt = -(-H // tile), -(-W // tile)

    def tile_max(a):
        pad = np.full((Ht * tile, Wt * tile), -np.inf, np.float32)
        pad[:H, :W] = a
        m = pad.reshape(Ht, tile, Wt, tile).max(axis=(1, 3))
        return cv2.dilate(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)

    # a cell's neighbours reach into the next cell: dilate the per-cell slopes by one cell first
    kernel = np.ones((3, 3), np.uint8)
    lip = np.hypot(tile_max(cv2.dilate(gx, kernel)), tile_max(cv2.dilate(gy, kernel))) * 1.05 + 1e-6
    return np.ascontiguousarray(np.stack([lip, tile_max(height)]), dtype=np.float32)


@nb.njit(cache=True, inline="always")
def height_at(height, x0, y0, res, x, y):
    """Bilinear ground height at (x, y); cells outside the raster take the nearest edge's value.
    :return: (h, dh/dx, dh/dy)."""
    H, W = height.shape
    fx = (x - x0) / res - 0.5
    fy = (y - y0) / res - 0.5
    c = int(math.floor(fx))
    r = int(math.floor(fy))
    tx = fx - c
    ty = fy - r
    c0 = min(max(c, 0), W - 1)
    c1 = min(max(c + 1, 0), W - 1)
    r0 = min(max(r, 0), H - 1)
    r1 = min(max(r + 1, 0), H - 1)
    if c < 0 or c >= W - 1:
        tx = 0.0
    if r < 0 or r >= H - 1:
        ty = 0.0
    h00 = height[r0, c0]
    h01 = height[r0, c1]
    h10 = height[r1, c0]
    h11 = height[r1, c1]
    a = h00 + (h01 - h00) * tx
    b = h10 + (h11 - h10) * tx
    h = a + (b - a) * ty
    dhdx = ((h01 - h00) * (1 - ty) + (h11 - h10) * ty) / res
    dhdy = (b - a) / res
    return h, dhdx, dhdy


@nb.njit(cache=True)
def heights_at(height, x0, y0, res, x, y):
    """<np.float64: n> bilinear heights at points (x, y) (<np.float64: n> each)."""
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        out[i] = height_at(height, x0, y0, res, x[i], y[i])[0]
    return out


@nb.njit(cache=True, inline="always")
def march_ground(height, bounds, top_all, x0, y0, res, ox, oy, oz, dx, dy, dz, t_max, min_step):
    """First crossing of the ray o + t d (d unit) into the ground, by safe marching.

    With the ray ``gap`` above the ground in a tile whose neighbourhood has slope bound ``lip``
    and height bound ``top`` (:func:`tile_bounds`), the ground cannot be met within a step of
    ``gap / (lip |d_xy| - dz)`` nor, above ``top``, of ``(oz_t - top) / -dz``: the march takes the
    longer of the two, at most one tile and at least ``min_step``; once below, 16 bisections and a secant step pin
    the crossing. A ray that is not descending and is above ``top_all`` (the highest ground)
    never meets it. :return: (t, nx, ny, nz) with t = inf when there is none before ``t_max``.
    """
    hxy = math.sqrt(dx * dx + dy * dy)
    Ht, Wt = bounds.shape[1], bounds.shape[2]
    tile_m = res * TILE_CELLS
    t = 0.0
    h, gx, gy = height_at(height, x0, y0, res, ox, oy)
    gap = oz - h
    if gap <= 0.0:
        return np.inf, 0.0, 0.0, 1.0
    while t < t_max:
        px = ox + t * dx
        py = oy + t * dy
        tc = min(max(int(math.floor((px - x0) / tile_m)), 0), Wt - 1)
        tr = min(max(int(math.floor((py - y0) / tile_m)), 0), Ht - 1)
        lip = bounds[0, tr, tc]
        top = bounds[1, tr, tc]
        rz = oz + t * dz
        if dz >= 0.0 and rz > top_all:
            break
        step = tile_m / max(hxy, 1e-12)          # at most one tile horizontally
        safe = min_step
        rate = lip * hxy - dz
        if rate > 1e-12:
            safe = max(safe, gap / rate)
        else:
            safe = step
        if rz > top:
            safe = step if dz >= 0.0 else max(safe, (rz - top) / -dz)
        step = min(safe, step) if safe > min_step else min_step
        t_next = min(t + step, t_max)
        h, gx, gy = height_at(height, x0, y0, res, ox + t_next * dx, oy + t_next * dy)
        g_next = oz + t_next * dz - h
        if g_next <= 0.0:
            lo, hi = t, t_next
            for _ in range(16):
                mid = 0.5 * (lo + hi)
                hm = height_at(height, x0, y0, res, ox + mid * dx, oy + mid * dy)[0]
                if oz + mid * dz - hm > 0.0:
                    lo = mid
                else:
                    hi = mid
            # secant between the bracket's ends (the gaps there are small and of opposite sign)
            g_lo = oz + lo * dz - height_at(height, x0, y0, res, ox + lo * dx, oy + lo * dy)[0]
            g_hi = oz + hi * dz - height_at(height, x0, y0, res, ox + hi * dx, oy + hi * dy)[0]
            if g_lo - g_hi > 1e-12:
                hi = lo + (hi - lo) * g_lo / (g_lo - g_hi)
            h, gx, gy = height_at(height, x0, y0, res, ox + hi * dx, oy + hi * dy)
            norm = math.sqrt(gx * gx + gy * gy + 1.0)
            return hi, -gx / norm, -gy / norm, 1.0 / norm
        if t_next >= t_max:
            break
        t = t_next
        gap = g_next
    return np.inf, 0.0, 0.0, 1.0
