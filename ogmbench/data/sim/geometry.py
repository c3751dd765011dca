"""Plane geometry for the simulated world: polylines with arc length, offsets, oriented boxes.

All coordinates are metres in the scene's local world frame (x east, y north, z up; the writers
add the scene's map offset). Polylines are <np.float64: n, 2> arrays.
"""
from __future__ import annotations

import math

import numpy as np

from ogmbench import libm


def arc_length(poly: np.ndarray) -> np.ndarray:
    """Cumulative length along a polyline. :return: <np.float64: n> starting at 0."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(poly: np.ndarray, step: float) -> np.ndarray:
    """Polyline resampled at (about) equal spacing ``step``, keeping both ends."""
    s = arc_length(poly)
    n = max(2, int(math.ceil(s[-1] / step)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, poly[:, 0]), np.interp(t, s, poly[:, 1])], axis=1)


def tangents(poly: np.ndarray) -> np.ndarray:
    """Unit tangent at every vertex (central differences). :return: <np.float64: n, 2>."""
    d = np.gradient(poly, axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def normals(poly: np.ndarray) -> np.ndarray:
    """Unit left normal at every vertex (tangent rotated +90 degrees). :return: <np.float64: n, 2>."""
    t = tangents(poly)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def offset(poly: np.ndarray, d: float) -> np.ndarray:
    """Polyline shifted ``d`` metres to the left (negative: right)."""
    return poly + d * normals(poly)


def smooth_offset(poly: np.ndarray, d: float, window: float = 4.0) -> np.ndarray:
    """Polyline rounded over ``window`` metres, then shifted ``d`` to the left.

    Rounding first keeps the turning radius above ``|d|`` at sharp corners, so the shifted line
    has no cusp (a walker on it never steps backwards).
    """
    p = resample(np.asarray(poly, dtype=np.float64), 0.5)
    k = max(1, int(window / 0.5))
    if len(p) > 2 * k + 1:
        pad = np.concatenate([np.repeat(p[:1], k, 0), p, np.repeat(p[-1:], k, 0)])
        ker = np.ones(2 * k + 1) / (2 * k + 1)
        p = np.stack([libm.convolve_valid(pad[:, 0], ker), libm.convolve_valid(pad[:, 1], ker)], axis=1)
    return offset(p, d)


def strip_polygon(poly: np.ndarray, d_right: float, d_left: float) -> np.ndarray:
    """Closed outline of the band between lateral offsets ``d_right < d_left`` along ``poly``.

    :return: <np.float64: 2n, 2> exterior ring (counter-clockwise for a left-to-right band).
    """
    right = offset(poly, d_right)
    left = offset(poly, d_left)
    return np.concatenate([right, left[::-1]], axis=0)


def rect_polygon(cx: float, cy: float, length: float, width: float, yaw: float) -> np.ndarray:
    """Corners of an oriented rectangle, counter-clockwise. :return: <np.float64: 4, 2>."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2, width / 2
    local = np.array([[hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
    return libm.matmul(local, np.array([[c, s], [-s, c]])) + np.array([cx, cy])


class Path:
    """A directed polyline an agent follows, parametrised by arc length ``s``.

    :param points: <np.float64: n, 2> vertices, about 0.5 m apart.
    """

    def __init__(self, points: np.ndarray):
        self.points = resample(np.asarray(points, dtype=np.float64), 0.5)
        self.s = arc_length(self.points)
        self.length = float(self.s[-1])
        self.ds = self.length / (len(self.points) - 1)   # resample() spaces vertices evenly
        d = np.diff(self.points, axis=0)
        seg = np.unwrap(libm.arctan2(d[:, 1], d[:, 0]))
        # heading at vertices (mean of the adjacent segments), interpolated like the position,
        # so yaw turns smoothly instead of stepping at every vertex
        self._heading = np.concatenate([seg[:1], 0.5 * (seg[1:] + seg[:-1]), seg[-1:]])
        # the same vertices as Python floats, for :meth:`pose_at` (scalar lookups without numpy)
        self._x, self._y = self.points[:, 0].tolist(), self.points[:, 1].tolist()
        self._h = self._heading.tolist()

    def pose(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading) at arc lengths ``s`` (clamped to the path). Each <np.float64: k>
        (or floats for a scalar ``s``)."""
        f = np.clip(np.asarray(s, dtype=np.float64) / self.ds, 0.0, len(self.points) - 1.0)
        i = np.minimum(f.astype(np.int64), len(self.points) - 2)
        w = f - i
        p = self.points[i] * (1 - w)[..., None] + self.points[i + 1] * w[..., None]
        h = self._heading[i] * (1 - w) + self._heading[i + 1] * w
        return p[..., 0], p[..., 1], (h + np.pi) % (2 * np.pi) - np.pi

    def pose_at(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading) at one arc length ``s``, as Python floats: :meth:`pose` for a scalar,
        with the same operations in the same order (so the same bits), without numpy's
        per-call overhead."""
        f = min(max(s / self.ds, 0.0), len(self._x) - 1.0)
        i = min(int(f), len(self._x) - 2)
        w = f - i
        x = self._x[i] * (1 - w) + self._x[i + 1] * w
        y = self._y[i] * (1 - w) + self._y[i + 1] * w
        h = self._h[i] * (1 - w) + self._h[i + 1] * w
        return x, y, (h + math.pi) % (2 * math.pi) - math.pi

    def curvature(self, s: float) -> float:
        """Signed curvature (1/m, left turns positive) at arc length ``s``."""
        f = min(max(s / self.ds, 0.0), len(self.points) - 1.0)
        i = min(int(f), len(self.points) - 2)
        return float(self._heading[i + 1] - self._heading[i]) / self.ds

    def xy(self, s) -> np.ndarray:
        """<np.float64: k, 2> positions at arc lengths ``s``."""
        f = np.clip(np.atleast_1d(np.asarray(s, dtype=np.float64)) / self.ds, 0.0, len(self.points) - 1.0)
        i = np.minimum(f.astype(np.int64), len(self.points) - 2)
        w = (f - i)[:, None]
        return self.points[i] * (1 - w) + self.points[i + 1] * w

    def project(self, xy: np.ndarray) -> float:
        """Arc length of the vertex nearest to point ``xy``."""
        i = int(np.argmin(np.sum((self.points - np.asarray(xy)[None]) ** 2, axis=1)))
        return float(self.s[i])


def obb_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Whether two oriented rectangles overlap (separating-axis test).

    :param a: (x, y, yaw, length, width) of the first rectangle; ``b`` likewise.
    :param margin: grow both rectangles by this much on every side before testing.
    """
    ca = rect_polygon(a[0], a[1], a[3] + 2 * margin, a[4] + 2 * margin, a[2])
    cb = rect_polygon(b[0], b[1], b[3] + 2 * margin, b[4] + 2 * margin, b[2])
    for yaw in (a[2], b[2]):
        for ax in ((math.cos(yaw), math.sin(yaw)), (-math.sin(yaw), math.cos(yaw))):
            pa = libm.matmul(ca, ax)
            pb = libm.matmul(cb, ax)
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def obb_overlaps_many(boxes: np.ndarray, margin: float = 0.0) -> list[tuple[int, int]]:
    """All overlapping pairs among rectangles.

    :param boxes: <np.float64: n, 5> rows (x, y, yaw, length, width).
    :return: pairs (i, j), i < j, that overlap.
    """
    n = len(boxes)
    if n < 2:
        return []
    r = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4]) + margin
    d = np.hypot(boxes[:, None, 0] - boxes[None, :, 0], boxes[:, None, 1] - boxes[None, :, 1])
    cand = np.argwhere(np.triu(d < r[:, None] + r[None, :], k=1))
    return [(int(i), int(j)) for i, j in cand if obb_overlap(boxes[i], boxes[j], margin)]


def point_obb_distance(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Distance from points to an oriented rectangle (0 inside).

    :param points: <np.float64: k, 2>. :param box: (x, y, yaw, length, width).
    :return: <np.float64: k>.
    """
    c, s = math.cos(box[2]), math.sin(box[2])
    dx = points[:, 0] - box[0]
    dy = points[:, 1] - box[1]
    lx = np.abs(c * dx + s * dy) - box[3] / 2
    ly = np.abs(-s * dx + c * dy) - box[4] / 2
    return np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))
