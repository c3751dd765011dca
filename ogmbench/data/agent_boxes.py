"""Ground-truth agent boxes on the grid: the boxes of a sweep that reach the grid, the lidar
returns inside each, their cells, their speed groups, and a scene's boxes packed for the store.

:func:`boxes_in_grid` keeps the boxes of a sweep that reach the grid and counts the sweep's
lidar returns inside each (:func:`points_in_boxes`); :func:`scene_boxes` packs a scene's frames
into the store's ragged :class:`~ogmbench.data.store.SceneBoxes`; :func:`frame_box_cells` gives
the cells each box covers, which the evaluator's agent metrics and the motion fields use.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ogmbench.data.sources.base import AgentBoxes
from ogmbench.data.store import BOX_COLUMNS, SceneBoxes
from ogmbench.grid import GridSpec
from ogmbench.libm import fused_multiply_add

# Speed groups of MotionNet's BEV benchmark (static, <= 5 m/s, > 5 m/s), with "static" meaning
# not faster than MOVING_SPEED (the moving-agent threshold).
MOVING_SPEED = 0.5       # m/s: an agent faster than this is moving
FAST_SPEED = 5.0         # m/s: moving agents faster than this are "fast"
SPEED_GROUPS = ("static", "slow", "fast")


@njit(cache=True, nogil=True)
def count_points_in_boxes(xyz: np.ndarray, center: np.ndarray, half: np.ndarray,
                          yaw: np.ndarray) -> np.ndarray:
    """Points inside each yawed 3-D box, one pass over the points.

    count[i] = #{j : |R(-yaw_i) (p_j - c_i)|_xy <= half_i[:2] and |p_j.z - c_i.z| <= half_i[2]}

    :param xyz: <np.float64: 3, n> finite points; :param center, half: <np.float64: m, 3> box
        centres and half sizes; :param yaw: <np.float64: m>. :return: <np.int32: m>.
    """
    m, n = center.shape[0], xyz.shape[1]
    out = np.zeros(m, dtype=np.int32)
    for i in range(m):
        c, s = math.cos(yaw[i]), math.sin(yaw[i])
        reach = math.hypot(half[i, 0], half[i, 1])
        cx, cy, cz = center[i, 0], center[i, 1], center[i, 2]
        for j in range(n):
            dx, dy = xyz[0, j] - cx, xyz[1, j] - cy
            if abs(dx) > reach or abs(dy) > reach or abs(xyz[2, j] - cz) > half[i, 2]:
                continue
            if abs(c * dx + s * dy) <= half[i, 0] and abs(-s * dx + c * dy) <= half[i, 1]:
                out[i] += 1
    return out


def points_in_boxes(points_ego: np.ndarray, boxes: AgentBoxes) -> np.ndarray:
    """Returns inside each (3-D, yawed) box (:func:`count_points_in_boxes`).

    :param points_ego: <np.float: 3+, n> points in the ego frame (non-finite ones count nowhere).
    :return: <np.int32: n_boxes>.
    """
    xyz = np.asarray(points_ego, dtype=np.float64)[:3]
    xyz = np.ascontiguousarray(xyz[:, np.isfinite(xyz).all(axis=0)])
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int32)
    return count_points_in_boxes(xyz, np.ascontiguousarray(boxes.center, dtype=np.float64),
                                 np.ascontiguousarray(boxes.size, dtype=np.float64) / 2,
                                 np.ascontiguousarray(boxes.yaw, dtype=np.float64))


def points_in_boxes_sensor(points_sensor: np.ndarray, ego_from_sensor: np.ndarray,
                           boxes: AgentBoxes) -> np.ndarray:
    """:func:`points_in_boxes` of a sweep given in the sensor frame: the same counts as
    ``points_in_boxes(apply_transform(ego_from_sensor, points_sensor[:3]), boxes)`` (each point
    moved with the same arithmetic, :func:`ego_points_finite`), without that route's five
    full-size copies.

    :param points_sensor: <np.float: 3+, n>. :param ego_from_sensor: <np.float64: 4, 4>.
    :return: <np.int32: n_boxes>.
    """
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int32)
    points = np.asarray(points_sensor)
    if points.dtype not in (np.float32, np.float64) or not points.dtype.isnative:
        points = points.astype(np.float64)
    xyz = ego_points_finite(points, np.ascontiguousarray(ego_from_sensor, dtype=np.float64))
    return count_points_in_boxes(xyz, np.ascontiguousarray(boxes.center, dtype=np.float64),
                                 np.ascontiguousarray(boxes.size, dtype=np.float64) / 2,
                                 np.ascontiguousarray(boxes.yaw, dtype=np.float64))


@njit(cache=True, nogil=True)
def ego_points_finite(points, ego_from_sensor):  # pragma: no cover - numba
    """The points moved into the ego frame, the non-finite ones dropped, as
    ``apply_transform(ego_from_sensor, points[:3].astype(float64))`` computes each coordinate:
    ``fma(m[i, 2], z, fma(m[i, 1], y, m[i, 0] * x)) + m[i, 3]`` (``libm.matmul``'s chain, then
    the translation added).

    :param points: <np.float: 3+, n> in the sensor frame. :param ego_from_sensor: <np.float64:
        4, 4>. :return: <np.float64: 3, m> finite points in the ego frame, in their order.
    """
    n = points.shape[1]
    m = ego_from_sensor
    out = np.empty((3, n))
    k = 0
    for j in range(n):
        x = np.float64(points[0, j])
        y = np.float64(points[1, j])
        z = np.float64(points[2, j])
        ex = fused_multiply_add(m[0, 2], z, fused_multiply_add(m[0, 1], y, m[0, 0] * x)) + m[0, 3]
        ey = fused_multiply_add(m[1, 2], z, fused_multiply_add(m[1, 1], y, m[1, 0] * x)) + m[1, 3]
        ez = fused_multiply_add(m[2, 2], z, fused_multiply_add(m[2, 1], y, m[2, 0] * x)) + m[2, 3]
        if np.isfinite(ex) and np.isfinite(ey) and np.isfinite(ez):
            out[0, k] = ex
            out[1, k] = ey
            out[2, k] = ez
            k += 1
    return out[:, :k].copy()


def boxes_in_grid(boxes: AgentBoxes, grid: GridSpec) -> np.ndarray:
    """<np.bool_: n> boxes whose footprint can reach the grid (centre within the grid's extent
    grown by the box's half diagonal)."""
    x_min, x_max, y_min, y_max = grid.extent
    reach = np.hypot(boxes.size[:, 0], boxes.size[:, 1]) / 2
    x, y = boxes.center[:, 0], boxes.center[:, 1]
    return ((x >= x_min - reach) & (x <= x_max + reach) & (y >= y_min - reach)
            & (y <= y_max + reach))


def scene_boxes(frames: list[tuple[AgentBoxes, np.ndarray]]) -> SceneBoxes:
    """Pack the boxes of a scene's frames (each ``(boxes, points per box)``) into the store's
    ragged form; instance ids and categories become indices into sorted-by-first-use tables."""
    instances: dict[str, int] = {}
    categories: dict[str, int] = {}
    rows, inst, cat, pts, offsets = [], [], [], [], [0]
    for boxes, points in frames:
        for i in range(len(boxes)):
            inst.append(instances.setdefault(boxes.instance[i], len(instances)))
            cat.append(categories.setdefault(boxes.category[i], len(categories)))
        if len(boxes):
            rows.append(np.column_stack([boxes.center, boxes.size, boxes.yaw, boxes.velocity]))
            pts.append(np.asarray(points, dtype=np.int32))
        offsets.append(offsets[-1] + len(boxes))
    width = len(BOX_COLUMNS)
    return SceneBoxes(
        boxes=np.concatenate(rows).astype(np.float32) if rows else np.zeros((0, width), np.float32),
        offsets=np.asarray(offsets, dtype=np.int64),
        instance=np.asarray(inst, dtype=np.int32), category=np.asarray(cat, dtype=np.int16),
        points=np.concatenate(pts) if pts else np.zeros(0, np.int32),
        instances=tuple(instances), categories=tuple(categories))


# --------------------------------------------------------------------------------------------
# Cells of a box
# --------------------------------------------------------------------------------------------

def box_cells(box: np.ndarray, grid: GridSpec, margin: float = 0.0) -> np.ndarray:
    """Flat indices (``row * W + col``) of the grid cells whose centres lie inside a box's
    footprint grown by ``margin`` metres on every side; a box that holds no cell centre gets the
    cell of its centre (if in the grid).

    :param box: <np.float: 9+> one row of :data:`~ogmbench.data.store.BOX_COLUMNS`.
    :return: <np.int64: m> sorted.
    """
    x, y, yaw = float(box[0]), float(box[1]), float(box[6])
    length, width = float(box[3]) + 2 * margin, float(box[4]) + 2 * margin
    res, h, w = grid.resolution, grid.height, grid.width
    reach = math.hypot(length, width) / 2
    # the same rule as GridSpec.cells_from_ego, on the box's bounding square
    c0 = max(math.floor((x - reach) / res) + w // 2, 0)
    c1 = min(math.floor((x + reach) / res) + w // 2, w - 1)
    r0 = max(h // 2 - 1 - math.floor((y + reach) / res), 0)
    r1 = min(h // 2 - 1 - math.floor((y - reach) / res), h - 1)
    if r0 <= r1 and c0 <= c1:
        rr = np.arange(r0, r1 + 1)[:, None]
        cc = np.arange(c0, c1 + 1)[None, :]
        cx = (cc - w // 2 + 0.5) * res - x
        cy = (h // 2 - 1 - rr + 0.5) * res - y
        c, s = math.cos(yaw), math.sin(yaw)
        inside = (np.abs(c * cx + s * cy) <= length / 2) & (np.abs(-s * cx + c * cy) <= width / 2)
        if inside.any():
            r_in, c_in = np.nonzero(inside)
            return (r_in + r0) * w + (c_in + c0)
    col = math.floor(x / res) + w // 2
    row = h // 2 - 1 - math.floor(y / res)
    if 0 <= row < h and 0 <= col < w:
        return np.array([row * w + col], dtype=np.int64)
    return np.zeros(0, dtype=np.int64)


@njit(cache=True)
def _frame_box_cells(boxes, margin, res, h, w):  # pragma: no cover - numba
    """:func:`box_cells` of every box of a frame at once.

    :param boxes: <np.float64: n, 9+>. :return: (cells <np.int64: m> box after box, counts
        <np.int64: n> cells per box)."""
    n = boxes.shape[0]
    counts = np.zeros(n, np.int64)
    cap = 64
    for i in range(n):
        length = boxes[i, 3] + 2 * margin
        width = boxes[i, 4] + 2 * margin
        side = int(math.hypot(length, width) / res) + 3
        cap += side * side
    cells = np.empty(cap, np.int64)
    m = 0
    for i in range(n):
        x, y, yaw = boxes[i, 0], boxes[i, 1], boxes[i, 6]
        length = boxes[i, 3] + 2 * margin
        width = boxes[i, 4] + 2 * margin
        reach = math.hypot(length, width) / 2
        c0 = max(int(math.floor((x - reach) / res)) + w // 2, 0)
        c1 = min(int(math.floor((x + reach) / res)) + w // 2, w - 1)
        r0 = max(h // 2 - 1 - int(math.floor((y + reach) / res)), 0)
        r1 = min(h // 2 - 1 - int(math.floor((y - reach) / res)), h - 1)
        c, s = math.cos(yaw), math.sin(yaw)
        start = m
        for r in range(r0, r1 + 1):
            cy = (h // 2 - 1 - r + 0.5) * res - y
            for col in range(c0, c1 + 1):
                cx = (col - w // 2 + 0.5) * res - x
                if abs(c * cx + s * cy) <= length / 2 and abs(-s * cx + c * cy) <= width / 2:
                    cells[m] = r * w + col
                    m += 1
        if m == start:  # no cell centre inside: the cell of the centre, if in the grid
            col = int(math.floor(x / res)) + w // 2
            r = h // 2 - 1 - int(math.floor(y / res))
            if 0 <= r < h and 0 <= col < w:
                cells[m] = r * w + col
                m += 1
        counts[i] = m - start
    return cells[:m], counts


def frame_box_cells(boxes: np.ndarray, grid: GridSpec, margin: float = 0.0) -> list[np.ndarray]:
    """:func:`box_cells` of each box of a frame (one compiled pass over all boxes).

    :param boxes: <np.float: n, 9>. :return: n arrays <np.int64: m_i>, each sorted."""
    if not len(boxes):
        return []
    cells, counts = frame_box_cells_flat(boxes, grid, margin)
    return np.split(cells, np.cumsum(counts)[:-1])


def frame_box_cells_flat(boxes: np.ndarray, grid: GridSpec, margin: float = 0.0
                         ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`frame_box_cells` unsplit: (cells <np.int64: m> box after box, counts
    <np.int64: n> cells per box)."""
    if not len(boxes):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return _frame_box_cells(np.ascontiguousarray(boxes, dtype=np.float64), float(margin),
                            float(grid.resolution), grid.height, grid.width)


def speed_group(speed: np.ndarray) -> np.ndarray:
    """<np.int8: n> 0 static (<= 0.5 m/s), 1 slow (<= 5 m/s), 2 fast (> 5 m/s), -1 unknown."""
    speed = np.asarray(speed, dtype=np.float64)
    group = np.where(speed > FAST_SPEED, 2, np.where(speed > MOVING_SPEED, 1, 0)).astype(np.int8)
    group[~np.isfinite(speed)] = -1
    return group
