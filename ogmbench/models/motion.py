"""Motion fields on the grid: the true displacement of every cell from the boxes, forward
splatting of occupied mass along a field, and MotionNet's displacement errors by speed group.

A motion field says, for each cell of the LAST PAST grid, where its content is some time later,
as a displacement (dx, dy) in metres in the last past ego frame (x forward, y left). It is what
MotionNet (Wu, Chen, Metaxas, CVPR 2020) predicts, and what a forecaster that moves the grid's
content along it (``motionnet``, ``flow-warp``, ``cv-agents``) exposes with
``motion_field(batch, tau_s)``.

The truth (:func:`true_displacements`) follows MotionNet's labels: every cell whose centre lies
in an agent's box at the last past frame moves rigidly with that box (the box's translation and
turn between the two frames, matched by instance); every other cell stays (zero). A cell of an
agent that is gone by then has no truth (``valid`` False).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ogmbench.data.agent_boxes import FAST_SPEED, MOVING_SPEED, frame_box_cells, speed_group
from ogmbench.grid import GridSpec

SPEED_GROUPS = ("static", "slow", "fast")   # <= 0.5 m/s, 0.5..5 m/s, > 5 m/s (speed_group)


@dataclass(frozen=True)
class CellMotion:
    """The true motion of the last past grid's cells at some horizons.

    :param displacement: <np.float32: K, 2, H, W> metres (dx, dy) in the last past ego frame.
    :param valid: <np.bool_: K, H, W> False on cells of an agent that has no box at horizon k.
    :param instance: <np.int32: H, W> the instance (the store's instance index) of the agent
        each cell belongs to, -1 for background.
    """

    displacement: np.ndarray
    valid: np.ndarray
    instance: np.ndarray


def true_displacements(last_boxes: np.ndarray, last_instance: np.ndarray,
                       later_boxes: list[np.ndarray], later_instance: list[np.ndarray],
                       grid: GridSpec) -> CellMotion:
    """Every cell's displacement from the last past frame to each later frame, from the boxes.

    :param last_boxes: <np.float: n, 9+> the last past frame's boxes (columns
        :data:`~ogmbench.data.store.BOX_COLUMNS`, its own ego frame = the grid's frame).
    :param last_instance: <np.int: n> their instance indices.
    :param later_boxes: K arrays <np.float: m_k, 9+>, frame k's boxes already expressed in the
        LAST PAST ego frame (see :func:`boxes_into_frame`).
    :param later_instance: K arrays <np.int: m_k>.
    """
    h, w = grid.shape
    k = len(later_boxes)
    disp = np.zeros((k, 2, h, w), np.float32)
    valid = np.ones((k, h, w), bool)
    owner = np.full(h * w, -1, np.int32)
    if len(last_boxes):
        last_boxes = np.asarray(last_boxes, np.float64)
        for a, cells in enumerate(frame_box_cells(last_boxes, grid)):
            owner[cells] = a
    rows, cols = np.divmod(np.flatnonzero(owner >= 0), w)
    agent = owner[rows * w + cols]
    px, py = grid.ego_from_cells(rows, cols)
    for j in range(k):
        match = {int(i): r for r, i in enumerate(np.asarray(later_instance[j]))}
        later = np.asarray(later_boxes[j], np.float64)
        for a in np.unique(agent):
            here = agent == a
            row = match.get(int(last_instance[a]))
            if row is None:
                valid[j, rows[here], cols[here]] = False
                continue
            x0, y0, yaw0 = last_boxes[a, 0], last_boxes[a, 1], last_boxes[a, 6]
            x1, y1, yaw1 = later[row, 0], later[row, 1], later[row, 6]
            c0, s0 = math.cos(yaw0), math.sin(yaw0)
            c1, s1 = math.cos(yaw1), math.sin(yaw1)
            u = c0 * (px[here] - x0) + s0 * (py[here] - y0)   # the cell in the box's frame
            v = -s0 * (px[here] - x0) + c0 * (py[here] - y0)
            disp[j, 0, rows[here], cols[here]] = x1 + c1 * u - s1 * v - px[here]
            disp[j, 1, rows[here], cols[here]] = y1 + s1 * u + c1 * v - py[here]
    ids = np.full(h * w, -1, np.int32)
    ids[owner >= 0] = np.asarray(last_instance, np.int32)[owner[owner >= 0]]
    return CellMotion(disp, valid, ids.reshape(h, w))


def boxes_into_frame(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Boxes of one frame moved into another frame.

    :param boxes: <np.float: n, 9+> in their own ego frame (x, y at columns 0, 1, yaw at 6).
    :param pose: (x, y, yaw) of their ego frame in the target frame.
    :return: <np.float64: n, 9+> copies with x, y, yaw in the target frame.
    """
    out = np.array(boxes, np.float64, copy=True)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    out[:, 0] = c * boxes[:, 0] - s * boxes[:, 1] + pose[0]
    out[:, 1] = s * boxes[:, 0] + c * boxes[:, 1] + pose[1]
    out[:, 6] = boxes[:, 6] + pose[2]
    return out


def splat_forward(mass: np.ndarray, displacement_cells: np.ndarray) -> np.ndarray:
    """Each cell's mass pushed along its displacement to the nearest cell (forward splatting).

    Mass is summed where several cells land on one; mass pushed off the grid is dropped, so the
    total is conserved exactly when nothing leaves the grid.

    :param mass: <np.float32: H, W>. :param displacement_cells: <np.float: 2, H, W> (d_col,
        d_row) in cells. :return: <np.float32: H, W>.
    """
    h, w = mass.shape
    src = np.flatnonzero(mass)
    rows, cols = np.divmod(src, w)
    r = np.rint(rows + displacement_cells[1].ravel()[src]).astype(np.int64)
    c = np.rint(cols + displacement_cells[0].ravel()[src]).astype(np.int64)
    keep = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    out = np.bincount(r[keep] * w + c[keep], weights=mass.ravel()[src][keep], minlength=h * w)
    return out.reshape(h, w).astype(np.float32)


def metres_to_cells(displacement: np.ndarray, grid: GridSpec) -> np.ndarray:
    """(dx, dy) metres in the ego frame -> (d_col, d_row) cells (rows grow towards -y).

    :param displacement: <np.float: ..., 2, H, W>."""
    out = np.empty_like(displacement)
    out[..., 0, :, :] = displacement[..., 0, :, :] / grid.resolution
    out[..., 1, :, :] = -displacement[..., 1, :, :] / grid.resolution
    return out


class DisplacementErrors:
    """MotionNet's motion metric, gathered over windows: the distance between a predicted and
    the true displacement at one horizon, on the cells the last past grid shows occupied, by
    the cell's true speed group (static: background and agents <= 0.5 m/s; slow: <= 5 m/s;
    fast: > 5 m/s), for the model and for zero motion (the floor every field must beat).
    """

    def __init__(self, horizon_s: float, occupied_threshold: float):
        self.horizon_s, self.occupied_threshold = float(horizon_s), float(occupied_threshold)
        self.model: dict[str, list[np.ndarray]] = {g: [] for g in SPEED_GROUPS}
        self.zero: dict[str, list[np.ndarray]] = {g: [] for g in SPEED_GROUPS}

    def add(self, predicted: np.ndarray, truth: CellMotion, last_ogm: np.ndarray,
            horizon: int = 0) -> None:
        """One window. :param predicted: <np.float: 2, H, W> metres. :param truth: its true
        motion (horizon ``horizon`` of it is scored). :param last_ogm: <np.float: H, W>."""
        cells = (last_ogm >= self.occupied_threshold) & truth.valid[horizon]
        d = truth.displacement[horizon][:, cells]
        speed = np.hypot(d[0], d[1]) / self.horizon_s
        group = speed_group(speed)
        err = np.hypot(predicted[0][cells] - d[0], predicted[1][cells] - d[1])
        still = np.hypot(d[0], d[1])
        for g, name in enumerate(SPEED_GROUPS):
            self.model[name].append(err[group == g])
            self.zero[name].append(still[group == g])

    def summary(self) -> dict:
        """``{"horizon_s", "cells": {group: n}, "model": {group: {"mean", "median"}},
        "zero_motion": {...}}`` in metres (None for a group with no cell)."""
        def stats(parts):
            out = {}
            for name in SPEED_GROUPS:
                values = np.concatenate(parts[name]) if parts[name] else np.zeros(0)
                out[name] = ({"mean": float(values.mean()), "median": float(np.median(values))}
                             if values.size else {"mean": None, "median": None})
            return out
        cells = {name: int(sum(len(v) for v in self.model[name])) for name in SPEED_GROUPS}
        return {"horizon_s": self.horizon_s, "occupied_threshold": self.occupied_threshold,
                "speed_groups_m_s": [MOVING_SPEED, FAST_SPEED], "cells": cells,
                "model": stats(self.model), "zero_motion": stats(self.zero)}


def window_motion(dataset, index: int, frames_after: list[int]) -> CellMotion:
    """The true motion of window ``index``'s last past grid at each of ``frames_after`` frames
    after its last past frame, all within the window's future (truth side: future boxes and
    poses, never given to a model).

    :param dataset: A :class:`~ogmbench.models.windows.WindowDataset` of a store with boxes.
    """
    from ogmbench.models.windows import poses_in_last_frame

    if not frames_after or min(frames_after) < 1 or max(frames_after) > dataset.config.future:
        raise ValueError(f"frames_after must lie in 1..{dataset.config.future}, got {frames_after}")
    scene, start = dataset.window(index)
    last = start + dataset.config.past - 1
    boxes = dataset.scene_boxes(scene)
    if boxes is None:
        raise ValueError(f"{dataset.store.path}: scene {scene!r} has no ground-truth boxes")
    poses = dataset.truth_global_from_ego(scene, last, last + max(frames_after) + 1)
    later_boxes, later_instance = [], []
    for k in frames_after:
        last_from_later = poses_in_last_frame(np.stack([poses[k], poses[0]]))[0]
        rows = boxes.frame(last + k)
        later_boxes.append(boxes_into_frame(boxes.boxes[rows], last_from_later.astype(np.float64)))
        later_instance.append(boxes.instance[rows])
    rows = boxes.frame(last)
    return true_displacements(boxes.boxes[rows], boxes.instance[rows], later_boxes,
                              later_instance, dataset.grid)
