"""Ground-truth agent boxes on the grid, and the agent metrics of the evaluator.

Build side: :func:`boxes_in_grid` keeps the boxes of a sweep that reach the grid and counts the
sweep's lidar returns inside each (:func:`points_in_boxes`); :func:`scene_boxes` packs a scene's
frames into the store's ragged :class:`~ogmbench.store.SceneBoxes`.

Evaluation side (definitions and thresholds in ``docs/evaluation.md``, "Agent metrics"): per
future frame, :class:`FrameAgents` holds the box cells of the truth frame once (windows overlap,
so each store frame is prepared once and reused), and :func:`agent_counts` counts, for every
predicted sample, the agents kept and the occupied cells recalled.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ogmbench.grid import GridSpec
from ogmbench.sources.base import AgentBoxes
from ogmbench.store import BOX_COLUMNS, SceneBoxes

# Speed groups of MotionNet's BEV benchmark (static, <= 5 m/s, > 5 m/s), with "static" meaning
# not faster than MOVING_SPEED (the moving-agent threshold).
MOVING_SPEED = 0.5       # m/s: an agent faster than this is moving
FAST_SPEED = 5.0         # m/s: moving agents faster than this are "fast"
SPEED_GROUPS = ("static", "slow", "fast")
# An agent is kept when the prediction has at least KEEP_SHARE as many occupied cells inside its
# box as the truth has; boxes are grown by BOX_MARGIN_CELLS cells on every side, because the
# returns of a box's surface land in the cells on its outline (docs/evaluation.md says how both
# values were chosen from data).
KEEP_SHARE = 0.25
BOX_MARGIN_CELLS = 0.5

# Columns of the per-frame counts agent_counts returns, in order.
COUNT_NAMES = ("kept_static", "kept_slow", "kept_fast", "visible_static", "visible_slow",
               "visible_fast", "agent_hit", "agent_truth", "static_hit", "static_truth")


# --------------------------------------------------------------------------------------------
# Build side
# --------------------------------------------------------------------------------------------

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

    :param box: <np.float: 9+> one row of :data:`~ogmbench.store.BOX_COLUMNS`.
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


# --------------------------------------------------------------------------------------------
# Evaluation side
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FrameAgents:
    """What the agent metrics need of one truth frame (prepared once per store frame).

    :param cells: <np.int64: m> flat cells of the visible agents' boxes (grown by
        ``BOX_MARGIN_CELLS``), box after box.
    :param starts: <np.int64: a> where each visible agent's cells start in ``cells``.
    :param need: <np.float64: a> predicted occupied cells an agent needs inside its box to be
        kept: ``KEEP_SHARE`` x the truth's occupied cells there.
    :param group: <np.int8: a> speed group of each visible agent.
    :param agent_cells: <np.int64: u> truth-occupied cells in the union of the visible moving
        agents' boxes.
    :param static_cells: <np.int64: s> truth-occupied cells outside every moving agent's box.
    """

    cells: np.ndarray
    starts: np.ndarray
    need: np.ndarray
    group: np.ndarray
    agent_cells: np.ndarray
    static_cells: np.ndarray

    @classmethod
    def prepare(cls, boxes: np.ndarray, truth: np.ndarray, grid: GridSpec,
                occupied_threshold: float) -> "FrameAgents":
        """:param boxes: <np.float32: n, 9> the frame's boxes; truth: <np.float32: H, W>."""
        occupied = (np.asarray(truth).ravel() >= np.float32(occupied_threshold))
        groups = speed_group(np.hypot(boxes[:, 7], boxes[:, 8])) if len(boxes) else np.zeros(0, np.int8)
        all_cells, sizes = frame_box_cells_flat(boxes, grid, BOX_MARGIN_CELLS * grid.resolution)
        cell_group = np.repeat(groups, sizes)                  # the group of each box cell
        bounds = np.concatenate([[0], np.cumsum(sizes)])
        occupied_sum = np.concatenate([[0], np.cumsum(occupied[all_cells], dtype=np.int64)])
        truth_occupied = occupied_sum[bounds[1:]] - occupied_sum[bounds[:-1]]   # per box
        # scored: a known speed and visible in the truth grid (boxes with no truth-occupied
        # cell are not scored)
        scored = (groups >= 0) & (truth_occupied > 0)
        scored_cell = np.repeat(scored, sizes)
        moving_union = np.zeros(occupied.size, dtype=bool)
        moving_union[all_cells[cell_group >= 1]] = True
        visible_moving = np.zeros(occupied.size, dtype=bool)
        visible_moving[all_cells[scored_cell & (cell_group >= 1)]] = True
        kept_sizes = sizes[scored]
        return cls(cells=all_cells[scored_cell],
                   starts=np.concatenate([[0], np.cumsum(kept_sizes)[:-1]]).astype(np.int64)
                   if kept_sizes.size else np.zeros(0, np.int64),
                   need=KEEP_SHARE * truth_occupied[scored].astype(np.float64),
                   group=groups[scored].astype(np.int8),
                   agent_cells=np.flatnonzero(visible_moving & occupied),
                   static_cells=np.flatnonzero(occupied & ~moving_union))

    def counts(self, pred: np.ndarray, occupied_threshold: float) -> np.ndarray:
        """Counts of :data:`COUNT_NAMES` for each sample.

        :param pred: <np.float32: K, H*W> predicted probabilities of this frame.
        :return: <np.float64: K, 10>.
        """
        k = pred.shape[0]
        thr = np.float32(occupied_threshold)
        out = np.zeros((k, len(COUNT_NAMES)))
        if self.starts.size:
            occ = pred[:, self.cells] >= thr                      # (K, m)
            per_agent = np.add.reduceat(occ, self.starts, axis=1, dtype=np.int64)  # (K, a)
            kept = per_agent >= self.need
            for g in range(3):
                mine = self.group == g
                out[:, g] = kept[:, mine].sum(axis=1)
                out[:, 3 + g] = mine.sum()
        out[:, 6] = (pred[:, self.agent_cells] >= thr).sum(axis=1)
        out[:, 7] = self.agent_cells.size
        out[:, 8] = (pred[:, self.static_cells] >= thr).sum(axis=1)
        out[:, 9] = self.static_cells.size
        return out


@njit(cache=True, nogil=True)
def count_at_least(pred, idx, bounds, threshold):  # pragma: no cover - numba
    """Per sample and segment, how many indexed predictions reach ``threshold``.

    Equal to ``hit = pred[:, idx] >= threshold`` summed over each column segment
    ``bounds[j]:bounds[j+1]`` (empty segments give 0), without the (K, m) gather (the evaluator
    calls it three times per window).

    :param pred: <np.float32: K, n> predictions.
    :param idx: <np.int64: m> columns of ``pred``.
    :param bounds: <np.int64: s + 1> nondecreasing, ``bounds[0] = 0``, ``bounds[-1] <= m``.
    :param threshold: np.float32.
    :return: <np.int64: K, s>.
    """
    k = pred.shape[0]
    s = bounds.size - 1
    out = np.zeros((k, s), np.int64)
    for i in range(k):
        for j in range(s):
            c = 0
            for t in range(bounds[j], bounds[j + 1]):
                if pred[i, idx[t]] >= threshold:
                    c += 1
            out[i, j] = c
    return out


@njit(cache=True, nogil=True)
def kept_by_group(kept, group, frame_bounds, out):  # pragma: no cover - numba
    """Per sample and frame, the agents kept and visible in each speed group.

    For frame t (agents ``frame_bounds[t]:frame_bounds[t+1]``) and group g in 0..2:
    ``out[:, t, g] = (kept & (group == g))[:, frame agents].sum(1)`` and
    ``out[:, t, 3 + g] = (group == g)[frame agents].sum()``.

    :param kept: <bool: K, a>. :param group: <np.int8: a>.
    :param frame_bounds: <np.int64: f + 1>. :param out: <np.float64: K, f, >= 6>, written.
    """
    k = kept.shape[0]
    for t in range(frame_bounds.size - 1):
        for g in range(3):
            visible = 0
            for j in range(frame_bounds[t], frame_bounds[t + 1]):
                if group[j] == g:
                    visible += 1
            for i in range(k):
                c = 0
                for j in range(frame_bounds[t], frame_bounds[t + 1]):
                    if group[j] == g and kept[i, j]:
                        c += 1
                out[i, t, g] = c
                out[i, t, 3 + g] = visible


@dataclass(frozen=True)
class SceneAgents:
    """The :class:`FrameAgents` of every frame of a scene, concatenated frame after frame, so
    that a window's F future frames are one slice (a constant number of array operations per
    window, whatever F).

    ``*_bounds`` <np.int64: T + 1> delimit frame t's entries; ``*_frame`` give each entry's
    frame; ``agent_start`` indexes ``cells``.
    """

    cells: np.ndarray
    cell_frame: np.ndarray
    cell_bounds: np.ndarray
    agent_start: np.ndarray
    need: np.ndarray
    group: np.ndarray
    agent_bounds: np.ndarray
    agent_cells: np.ndarray
    agent_cell_frame: np.ndarray
    agent_cell_bounds: np.ndarray
    static_cells: np.ndarray
    static_cell_frame: np.ndarray
    static_cell_bounds: np.ndarray

    @classmethod
    def join(cls, frames: list[FrameAgents]) -> "SceneAgents":
        def cat(name):
            parts = [getattr(fr, name) for fr in frames]
            sizes = np.array([p.size for p in parts], dtype=np.int64)
            values = np.concatenate(parts) if parts else np.zeros(0, np.int64)
            frame = np.repeat(np.arange(len(parts)), sizes)
            return values, frame, np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

        cells, cell_frame, cell_bounds = cat("cells")
        starts = [fr.starts + cell_bounds[t] for t, fr in enumerate(frames)]
        agent_counts = np.array([fr.starts.size for fr in frames], dtype=np.int64)
        agent_cells, agent_cell_frame, agent_cell_bounds = cat("agent_cells")
        static_cells, static_cell_frame, static_cell_bounds = cat("static_cells")
        return cls(cells=cells, cell_frame=cell_frame, cell_bounds=cell_bounds,
                   agent_start=np.concatenate(starts).astype(np.int64) if starts else
                   np.zeros(0, np.int64),
                   need=np.concatenate([fr.need for fr in frames]) if frames else np.zeros(0),
                   group=np.concatenate([fr.group for fr in frames]) if frames else
                   np.zeros(0, np.int8),
                   agent_bounds=np.concatenate([[0], np.cumsum(agent_counts)]).astype(np.int64),
                   agent_cells=agent_cells, agent_cell_frame=agent_cell_frame,
                   agent_cell_bounds=agent_cell_bounds, static_cells=static_cells,
                   static_cell_frame=static_cell_frame, static_cell_bounds=static_cell_bounds)

    def window_counts(self, first: int, f: int, pred: np.ndarray, occupied_threshold: float
                      ) -> np.ndarray:
        """Counts of :data:`COUNT_NAMES` for frames ``first .. first+f-1`` of the scene.

        :param pred: <np.float32: K, f*H*W> the predictions of those frames, frame after frame.
        :return: <np.float64: K, f, 10> (frame by frame equal to :meth:`FrameAgents.counts`).
        """
        k = pred.shape[0]
        hw = pred.shape[1] // f
        thr = np.float32(occupied_threshold)
        out = np.zeros((k, f, len(COUNT_NAMES)))
        a0, a1 = self.agent_bounds[first], self.agent_bounds[first + f]
        if a1 > a0:
            c0, c1 = self.cell_bounds[first], self.cell_bounds[first + f]
            idx = self.cells[c0:c1] + (self.cell_frame[c0:c1] - first) * hw
            bounds = np.append(self.agent_start[a0:a1] - c0, c1 - c0)
            kept = count_at_least(pred, idx, bounds, thr) >= self.need[a0:a1]
            group = self.group[a0:a1]
            frame_bounds = self.agent_bounds[first:first + f + 1] - a0
            kept_by_group(kept, group, frame_bounds, out)
        for col, values, frame, bounds in (
                (6, self.agent_cells, self.agent_cell_frame, self.agent_cell_bounds),
                (8, self.static_cells, self.static_cell_frame, self.static_cell_bounds)):
            bounds = bounds[first:first + f + 1]
            lo, hi = bounds[0], bounds[-1]
            if hi > lo:
                idx = values[lo:hi] + (frame[lo:hi] - first) * hw
                out[:, :, col] = count_at_least(pred, idx, bounds - lo, thr)
            out[:, :, col + 1] = np.diff(bounds)
        return out


def ratios(counts: np.ndarray) -> dict[str, np.ndarray]:
    """The agent metrics from summed counts (last axis :data:`COUNT_NAMES`); NaN where nothing
    was there to recall.

    :return: ``moving_recall``, ``recall_static``, ``recall_slow``, ``recall_fast``,
        ``agent_cell_recall``, ``static_cell_recall``, each of shape ``counts.shape[:-1]``.
    """
    c = np.asarray(counts, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        def div(a, b):
            return np.where(b > 0, a / np.where(b > 0, b, 1), np.nan)
        return {"moving_recall": div(c[..., 1] + c[..., 2], c[..., 4] + c[..., 5]),
                "recall_static": div(c[..., 0], c[..., 3]),
                "recall_slow": div(c[..., 1], c[..., 4]),
                "recall_fast": div(c[..., 2], c[..., 5]),
                "agent_cell_recall": div(c[..., 6], c[..., 7]),
                "static_cell_recall": div(c[..., 8], c[..., 9])}


AGENT_METRICS = ("moving_recall", "recall_static", "recall_slow", "recall_fast",
                 "agent_cell_recall", "static_cell_recall")
