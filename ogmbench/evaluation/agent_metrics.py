"""The evaluator's agent metrics (definitions and thresholds in ``docs/evaluation.md``, "Agent
metrics"): per future frame, :class:`FrameAgents` holds the box cells of the truth frame once
(windows overlap, so each store frame is prepared once and reused), and :class:`SceneAgents`
counts, for every predicted sample, the agents kept and the occupied cells recalled.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ogmbench.data.agent_boxes import frame_box_cells_flat, speed_group
from ogmbench.grid import GridSpec

# An agent is kept when the prediction has at least KEEP_SHARE as many occupied cells inside its
# box as the truth has; boxes are grown by BOX_MARGIN_CELLS cells on every side, because the
# returns of a box's surface land in the cells on its outline (docs/evaluation.md says how both
# values were chosen from data).
KEEP_SHARE = 0.25
BOX_MARGIN_CELLS = 0.5

# Columns of the per-frame counts agent_counts returns, in order.
COUNT_NAMES = ("kept_static", "kept_slow", "kept_fast", "visible_static", "visible_slow",
               "visible_fast", "agent_hit", "agent_truth", "static_hit", "static_truth")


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


class AgentScorer:
    """Agent counts of predictions against the boxes of their windows' future frames.

    The truth side of a scene (box cells, truth-occupied cells, of every frame) is prepared
    once, when its first window comes, and kept while its windows come (windows are ordered by
    scene, so one scene is held): a frame is in the future of up to F windows.
    """

    def __init__(self, dataset, occupied_threshold: float):
        """:param dataset: the run's :class:`~ogmbench.models.windows.WindowDataset`."""
        self.dataset = dataset
        self.grid = dataset.grid
        self.threshold = float(occupied_threshold)
        self._scene = None
        self._agents: SceneAgents | None = None

    def _scene_agents(self, scene: str) -> SceneAgents:
        if scene != self._scene:
            boxes = self.dataset.scene_boxes(scene)
            # the same float32 probabilities the batches carry (q / 255)
            truth = self.dataset.truth_ogm(scene).astype(np.float32) / np.float32(255.0)
            frames = [FrameAgents.prepare(boxes.boxes[boxes.frame(t)], truth[t],
                                                        self.grid, self.threshold)
                      for t in range(len(truth))]
            self._scene, self._agents = scene, SceneAgents.join(frames)
        return self._agents

    def counts(self, indices, pred: np.ndarray) -> np.ndarray:
        """:param pred: <np.float32: B, K, F, H, W>.
        :return: <np.float64: B, K, F, 10> in ``ogmbench.evaluation.COUNT_NAMES`` order."""
        b, k, f = pred.shape[:3]
        out = np.empty((b, k, f, len(COUNT_NAMES)))
        for j, index in enumerate(indices):
            scene, frames = self.dataset.future_frames(int(index))
            out[j] = self._scene_agents(scene).window_counts(
                frames.start, f, pred[j].reshape(k, -1), self.threshold)
        return out
