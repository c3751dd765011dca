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

from dataclasses import dataclass

import numpy as np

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

def points_in_boxes(points_ego: np.ndarray, boxes: AgentBoxes) -> np.ndarray:
    """Returns inside each (3-D, yawed) box.

    :param points_ego: <np.float: 3+, n> points in the ego frame (non-finite ones count nowhere).
    :return: <np.int32: n_boxes>.
    """
    xyz = np.asarray(points_ego, dtype=np.float64)[:3]
    xyz = xyz[:, np.isfinite(xyz).all(axis=0)]
    out = np.zeros(len(boxes), dtype=np.int32)
    for i in range(len(boxes)):
        half = boxes.size[i] / 2
        reach = np.hypot(half[0], half[1])
        d = xyz - boxes.center[i][:, None]
        near = (np.abs(d[0]) <= reach) & (np.abs(d[1]) <= reach) & (np.abs(d[2]) <= half[2])
        if not near.any():
            continue
        c, s = np.cos(boxes.yaw[i]), np.sin(boxes.yaw[i])
        along = c * d[0, near] + s * d[1, near]
        across = -s * d[0, near] + c * d[1, near]
        out[i] = int(np.count_nonzero((np.abs(along) <= half[0]) & (np.abs(across) <= half[1])))
    return out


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
    res = grid.resolution
    reach = np.hypot(length, width) / 2
    rows_, cols_, _ = grid.cells_from_ego(np.array([[x - reach, x + reach], [y + reach, y - reach]]))
    r0, r1 = max(int(rows_[0]), 0), min(int(rows_[1]), grid.height - 1)
    c0, c1 = max(int(cols_[0]), 0), min(int(cols_[1]), grid.width - 1)
    if r0 <= r1 and c0 <= c1:
        rr, cc = np.mgrid[r0:r1 + 1, c0:c1 + 1]
        rr, cc = rr.ravel(), cc.ravel()
        cx = (cc - grid.width // 2 + 0.5) * res - x
        cy = (grid.height // 2 - 1 - rr + 0.5) * res - y
        c, s = np.cos(yaw), np.sin(yaw)
        inside = (np.abs(c * cx + s * cy) <= length / 2) & (np.abs(-s * cx + c * cy) <= width / 2)
        if inside.any():
            return np.sort(rr[inside] * grid.width + cc[inside])
    r, cidx, ok = grid.cells_from_ego(np.array([[x], [y]]))
    return (r[ok] * grid.width + cidx[ok]).astype(np.int64)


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
        cells, starts, need, group = [], [], [], []
        moving_union = np.zeros(occupied.size, dtype=bool)
        visible_moving = np.zeros(occupied.size, dtype=bool)
        total = 0
        margin = BOX_MARGIN_CELLS * grid.resolution
        for box, g in zip(boxes, groups):
            inside = box_cells(box, grid, margin)
            if g >= 1:
                moving_union[inside] = True
            if g < 0:
                continue
            truth_occupied = int(np.count_nonzero(occupied[inside]))
            if truth_occupied == 0:  # not visible in the truth grid: not scored
                continue
            cells.append(inside)
            starts.append(total)
            total += inside.size
            need.append(KEEP_SHARE * truth_occupied)
            group.append(g)
            if g >= 1:
                visible_moving[inside] = True
        return cls(cells=np.concatenate(cells) if cells else np.zeros(0, np.int64),
                   starts=np.asarray(starts, dtype=np.int64), need=np.asarray(need, np.float64),
                   group=np.asarray(group, dtype=np.int8),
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
