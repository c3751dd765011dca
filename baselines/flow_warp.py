"""flow-warp: occupied blobs moved along their optical flow, the world by the ego's extrapolated
motion; training-free, from the past grids and ego poses only.

1. The past grids are resampled into the last past ego frame by the past poses (so what is left
   to move between them is the other road users, not the ego).
2. OpenCV's DIS optical flow from the last grid back to the grid ``flow_gap`` frames earlier
   (occupancy as 8-bit images, ``upsample`` times enlarged so that a car's few cells carry
   texture): where each cell of the last grid was then.
3. The occupied blobs of the last grid (connected cells above ``occupied``, of ``min_cells`` to
   ``max_cells`` cells: large ones are buildings and walls) get the median of their flow as a
   velocity; those faster than ``min_speed`` move at it, their cells left ``vacated`` as
   cv-agents' are.
4. Each frame is resampled into the future ego frame extrapolated as cv-warp does.

The options were chosen on the val split of the benchmark store by the rule cv-agents' were
(the highest MAR 5->30, ties within 0.01 broken by the lower IS_5->30; ``scripts/sweep_on_val.py``,
every candidate in docs/records/choose-flow-warp.json): the ego at constant acceleration, the flow
over the last 4 steps on 4x enlarged grids, blobs from 0.5 m/s.
"""
from __future__ import annotations

import numpy as np
import torch

from ogmbench.grid import GridSpec
from ogmbench.models.ego_motion import (FILLS, MOTION_MODELS, into_future_frames,
                                        into_last_past_frame)
from ogmbench.models.registry import ForecasterError
from baselines.cv_agents import VACATED, vacated_value


class FlowWarp(torch.nn.Module):
    """The last past OGM's moving blobs extrapolated along their optical flow, then warped into
    each future ego frame by the extrapolated ego motion.

    :param grid: Grid of the store.
    :param motion, history, damping_s, fill: the ego's motion model and fill, as cv-warp's.
    :param flow_gap: Frames between the two grids the flow is measured on (1..P-1).
    :param upsample: Enlargement of the grids before the flow (1: none).
    :param occupied: Probability above which a cell belongs to a blob.
    :param min_cells, max_cells: Blob sizes that move.
    :param min_speed: Blobs slower than this (m/s) stay.
    :param vacated: What a moving blob's old cells hold (as cv-agents').
    :param frame_period_s: Time between frames (the windows are 10 Hz).
    """

    name = "flow-warp"
    stochastic = False
    inputs = ("ogm", "ego_pose")

    def __init__(self, grid: GridSpec | None = None, motion: str = "ca", history: int = 1,
                 damping_s: float = 1.0, fill: str = "edge", flow_gap: int = 4,
                 upsample: int = 4, occupied: float = 0.6, min_cells: int = 4,
                 max_cells: int = 400, min_speed: float = 0.5, vacated: str = "free",
                 frame_period_s: float = 0.1):
        super().__init__()
        if motion not in MOTION_MODELS or fill not in FILLS or vacated not in VACATED:
            raise ForecasterError(f"flow-warp: motion must be one of {MOTION_MODELS}, fill one of "
                                  f"{FILLS}, vacated one of {VACATED}")
        if int(flow_gap) < 1 or int(upsample) < 1 or not 0 < occupied < 1 or min_cells < 1:
            raise ForecasterError("flow-warp needs flow_gap >= 1, upsample >= 1, "
                                  "0 < occupied < 1 and min_cells >= 1")
        self.grid = grid or GridSpec()
        self.motion, self.history, self.damping_s = motion, int(history), float(damping_s)
        self.fill, self.flow_gap, self.upsample = fill, int(flow_gap), int(upsample)
        self.occupied, self.min_cells, self.max_cells = float(occupied), int(min_cells), int(max_cells)
        self.min_speed, self.vacated = float(min_speed), vacated
        self.frame_period_s = float(frame_period_s)

    def predict(self, batch: dict[str, torch.Tensor], horizon: int,
                num_samples: int = 1) -> torch.Tensor:
        """:param batch: ``ogm`` <torch.float32: B, P, H, W>, ``ego_pose`` <torch.float32: B, P, 3>,
            ``timestamp_us`` <torch.int64: B, P>.
        :return: <torch.float32: B, 1, horizon, H, W>."""
        ogm = batch["ogm"].detach().cpu().numpy().astype(np.float32)
        poses = batch["ego_pose"].detach().cpu().numpy().astype(np.float64)
        stamps = batch["timestamp_us"].detach().cpu().numpy()
        b, p, h, w = ogm.shape
        if self.flow_gap > p - 1:
            raise ForecasterError(f"flow-warp: flow_gap {self.flow_gap} needs more than "
                                  f"{self.flow_gap} past frames, got {p}")
        grid = self.grid.with_shape(h, w)
        tau = self.frame_period_s * np.arange(1, horizon + 1)
        out = np.empty((b, 1, horizon, h, w), np.float32)
        aligned = np.empty_like(ogm[0])
        for i in range(b):
            into_last_past_frame(ogm[i], poses[i], grid, aligned, self.fill)
            span_s = (stamps[i, -1] - stamps[i, -1 - self.flow_gap]) * 1e-6
            flow = cell_flow(aligned[-1], aligned[-1 - self.flow_gap], self.upsample)
            frames = self.move_blobs(aligned[-1], flow / span_s, tau, grid)
            into_future_frames(frames, poses[i], stamps[i], tau, grid, out[i, 0], self.motion,
                               self.history, self.damping_s, self.fill)
        return torch.from_numpy(out).to(batch["ogm"].device)

    def motion_field(self, batch: dict[str, torch.Tensor], tau_s: float) -> torch.Tensor:
        """<torch.float32: B, 2, H, W> where each cell of the last past grid is ``tau_s``
        seconds later (metres dx, dy, last past ego frame): each moving blob's cells by its
        median flow, every other cell stays."""
        ogm = batch["ogm"].detach().cpu().numpy().astype(np.float32)
        poses = batch["ego_pose"].detach().cpu().numpy().astype(np.float64)
        stamps = batch["timestamp_us"].detach().cpu().numpy()
        b, p, h, w = ogm.shape
        grid = self.grid.with_shape(h, w)
        out = np.zeros((b, 2, h, w), np.float32)
        aligned = np.empty_like(ogm[0])
        for i in range(b):
            into_last_past_frame(ogm[i], poses[i], grid, aligned, self.fill)
            span_s = (stamps[i, -1] - stamps[i, -1 - self.flow_gap]) * 1e-6
            flow = cell_flow(aligned[-1], aligned[-1 - self.flow_gap], self.upsample)
            for rows, cols, v in self.moving_blobs(aligned[-1], flow / span_s, grid):
                out[i, 0, rows, cols] = v[0] * grid.resolution * tau_s    # +col is +x
                out[i, 1, rows, cols] = -v[1] * grid.resolution * tau_s   # +row is -y
        return torch.from_numpy(out)

    def moving_blobs(self, last: np.ndarray, velocity: np.ndarray, grid: GridSpec) -> list:
        """[(rows, cols, v)] of the last grid's blobs that move: their cells and median
        velocity v (col, row) in cells/s (see the module docstring)."""
        import cv2

        mask = (last > self.occupied).astype(np.uint8)
        count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        moving = []
        for label in range(1, count):
            area = stats[label, cv2.CC_STAT_AREA]
            if not self.min_cells <= area <= self.max_cells:
                continue
            rows, cols = np.nonzero(labels == label)
            v = np.median(velocity[rows, cols], axis=0)   # (col, row) cells/s
            if np.hypot(*v) * grid.resolution < self.min_speed:
                continue
            moving.append((rows, cols, v))
        return moving

    def move_blobs(self, last: np.ndarray, velocity: np.ndarray, tau: np.ndarray,
                   grid: GridSpec) -> np.ndarray:
        """The last grid with its moving blobs shifted to each time of ``tau``.

        :param last: <np.float32: H, W>. :param velocity: <np.float32: H, W, 2> cells/s along
            (col, row). :return: <np.float32: F, H, W>.
        """
        base = last.copy()
        moving = self.moving_blobs(last, velocity, grid)
        for rows, cols, _ in moving:
            base[rows, cols] = vacated_value(last, self.vacated)
        frames = np.repeat(base[None], len(tau), axis=0)
        h, w = last.shape
        for rows, cols, v in moving:
            values = last[rows, cols]
            for f, t in enumerate(tau):
                r = np.rint(rows + v[1] * t).astype(np.int64)
                c = np.rint(cols + v[0] * t).astype(np.int64)
                keep = (r >= 0) & (r < h) & (c >= 0) & (c < w)
                frames[f, r[keep], c[keep]] = np.maximum(frames[f, r[keep], c[keep]],
                                                         values[keep])
        return frames


def cell_flow(last: np.ndarray, earlier: np.ndarray, upsample: int = 1) -> np.ndarray:
    """Where each cell of ``last`` moved from since ``earlier``, as a displacement TO ``last``.

    DIS optical flow (OpenCV, medium preset) from ``last`` back to ``earlier`` on the
    probabilities as 8-bit images, each enlarged ``upsample`` times (bilinear), negated and
    scaled back to cells.

    :param last, earlier: <np.float32: H, W> probabilities, in one frame.
    :return: <np.float32: H, W, 2> displacement (col, row) in cells, earlier -> last.
    """
    import cv2

    h, w = last.shape
    images = [np.rint(np.clip(g, 0.0, 1.0) * 255).astype(np.uint8) for g in (last, earlier)]
    if upsample > 1:
        images = [cv2.resize(g, (w * upsample, h * upsample), interpolation=cv2.INTER_LINEAR)
                  for g in images]
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    back = dis.calc(images[0], images[1], None)   # last(y, x) ~ earlier(y + fy, x + fx)
    if upsample > 1:
        back = cv2.resize(back, (w, h), interpolation=cv2.INTER_AREA) / upsample
    return (-back).astype(np.float32)
