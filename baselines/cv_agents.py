"""cv-agents: a perception-oracle reference. Every tracked agent moves at constant velocity, the
world moves by the ego's extrapolated motion (0 parameters).

It reads the ground-truth boxes of the past frames (the ``past_boxes`` input, what a perfect
tracker would give at the last past frame; never a future box), so its row measures what perfect
perception is worth, not what can be forecast from sensor data alone; the leaderboard's
``inputs`` column says ``past_boxes``.

In the last past ego frame (a fixed world frame for the window):

1. each agent of the last past frame that is also in an earlier past frame gets a velocity, its
   displacement over that span divided by the time (and, with ``yaw_rate``, a turn rate: the
   velocity then turns with it); its stored velocity is not used, since the devkit derives it
   from the next annotation too;
2. the cells of every moving agent's last box (grown by ``margin_m`` on each side) are cleared to
   ``vacated`` ("free": the median of the last grid's free cells; "unknown": 0.5);
3. for each future frame, each moving agent's cells are drawn at its box moved along its track
   (nearest cell of the last grid, rigidly moved), keeping the larger value where they land on
   something; with ``draw="box"`` the moved box's footprint is drawn occupied too, so an agent
   the last grid barely shows (occluded, few returns) is still forecast where its box goes;
4. the frame is resampled into the future ego frame extrapolated as cv-warp does (``motion``,
   ``history``, ``damping_s``; cells that come into view take ``fill``).

The defaults were chosen on the val split of the benchmark store by the highest MAR 5->30, ties
within 0.01 broken by the lower IS_5->30 (``scripts/sweep_on_val.py``; every candidate's figures
in docs/records/choose-cv-agents.json): the ego's motion at constant acceleration over the last two
steps (cv-warp's damped model under-runs an ego that keeps driving, and moving agents are
scored where they are relative to the ego), the box drawn, agents turning at their yaw rate.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ogmbench.grid import GridSpec
from ogmbench.models.ego_motion import FILLS, MOTION_MODELS, into_future_frames
from ogmbench.models.registry import ForecasterError

VACATED = ("free", "unknown")
DRAW = ("cells", "box")
FREE_BELOW = 0.35   # cells of the last grid below this count as free for ``vacated="free"``


class CvAgents(torch.nn.Module):
    """The last past OGM with every tracked agent moved at constant velocity, then warped into
    each future ego frame by the extrapolated ego motion.

    :param grid: Grid of the store (its resolution converts metres to cells).
    :param motion, history, damping_s, fill: the ego's motion model and the fill of the cells
        that come into view, as cv-warp's (``ogmbench.models.ego_motion``).
    :param margin_m: Metres added on every side of a box when its cells are moved.
    :param vacated: What the cells a moving agent leaves hold, one of ``VACATED``.
    :param yaw_rate: Whether agents also turn at their past yaw rate.
    :param min_speed: Agents slower than this (m/s) stay where they are.
    :param track_frames: How many frames back a velocity is measured over (the earliest past
        frame within that many that has the agent; 1: the frame before the last).
    :param draw: ``"cells"``: the agent's cells of the last grid are moved; ``"box"``: its moved
        box footprint is also drawn occupied (``box_value``), a tracker's box taken at its word.
    :param frame_period_s: Time between future frames (the windows are 10 Hz).
    """

    name = "cv-agents"
    stochastic = False
    inputs = ("ogm", "ego_pose", "past_boxes")

    def __init__(self, grid: GridSpec | None = None, motion: str = "ca", history: int = 2,
                 damping_s: float = 1.0, fill: str = "edge", margin_m: float = 0.6,
                 vacated: str = "free", yaw_rate: bool = True, min_speed: float = 0.5,
                 track_frames: int = 4, draw: str = "box", box_value: float = 0.95,
                 frame_period_s: float = 0.1):
        super().__init__()
        if (motion not in MOTION_MODELS or fill not in FILLS or vacated not in VACATED
                or draw not in DRAW):
            raise ForecasterError(f"cv-agents: motion must be one of {MOTION_MODELS}, fill one of "
                                  f"{FILLS}, vacated one of {VACATED}, draw one of {DRAW}")
        if int(history) < 1 or int(track_frames) < 1 or not 0 <= box_value <= 1 or not damping_s > 0 or not frame_period_s > 0 or margin_m < 0:
            raise ForecasterError("cv-agents needs history >= 1, damping_s > 0, "
                                  "frame_period_s > 0 and margin_m >= 0")
        self.grid = grid or GridSpec()
        self.motion, self.history, self.damping_s = motion, int(history), float(damping_s)
        self.fill, self.margin_m, self.vacated = fill, float(margin_m), vacated
        self.yaw_rate, self.min_speed = bool(yaw_rate), float(min_speed)
        self.track_frames, self.draw, self.box_value = int(track_frames), draw, float(box_value)
        self.frame_period_s = float(frame_period_s)

    def predict(self, batch: dict[str, torch.Tensor], horizon: int,
                num_samples: int = 1) -> torch.Tensor:
        """:param batch: ``ogm`` <torch.float32: B, P, H, W>, ``ego_pose`` <torch.float32: B, P, 3>,
            ``timestamp_us`` <torch.int64: B, P>, ``past_boxes`` <torch.float32: B, P, N, 5> and
            ``past_box_instance`` <torch.int64: B, P, N> (``ogmbench.models.windows``).
        :return: <torch.float32: B, 1, horizon, H, W>."""
        last = batch["ogm"][:, -1].detach().cpu().numpy().astype(np.float32)
        poses = batch["ego_pose"].detach().cpu().numpy().astype(np.float64)
        stamps = batch["timestamp_us"].detach().cpu().numpy()
        boxes = batch["past_boxes"].detach().cpu().numpy().astype(np.float64)
        instance = batch["past_box_instance"].detach().cpu().numpy()
        b, h, w = last.shape
        grid = self.grid.with_shape(h, w)
        tau = self.frame_period_s * np.arange(1, horizon + 1)
        out = np.empty((b, 1, horizon, h, w), np.float32)
        for i in range(b):
            tracks = agent_tracks(boxes[i], instance[i], stamps[i], self.yaw_rate,
                                  self.track_frames)
            frames = self.move_agents(last[i], tracks, tau, grid)
            into_future_frames(frames, poses[i], stamps[i], tau, grid, out[i, 0], self.motion,
                               self.history, self.damping_s, self.fill)
        return torch.from_numpy(out).to(batch["ogm"].device)

    def motion_field(self, batch: dict[str, torch.Tensor], tau_s: float) -> torch.Tensor:
        """<torch.float32: B, 2, H, W> where each cell of the last past grid is ``tau_s``
        seconds later (metres dx, dy, last past ego frame): the cells of each moving agent's
        last box move rigidly along its track, every other cell stays."""
        b, _, h, w = batch["ogm"].shape
        grid = self.grid.with_shape(h, w)
        boxes = batch["past_boxes"].detach().cpu().numpy().astype(np.float64)
        instance = batch["past_box_instance"].detach().cpu().numpy()
        stamps = batch["timestamp_us"].detach().cpu().numpy()
        out = np.zeros((b, 2, h, w), np.float32)
        for i in range(b):
            tracks = agent_tracks(boxes[i], instance[i], stamps[i], self.yaw_rate,
                                  self.track_frames)
            for x, y, length, width, yaw, vx, vy, turn in tracks:
                if math.hypot(vx, vy) < self.min_speed:
                    continue
                dx, dy, dyaw = displacement(vx, vy, turn, float(tau_s))
                rows, cols, _, _ = box_cells(grid, x, y, yaw, length, width)
                px, py = grid.ego_from_cells(rows, cols)
                c, s = math.cos(dyaw), math.sin(dyaw)   # the cell turns with the box
                out[i, 0, rows, cols] = x + dx + c * (px - x) - s * (py - y) - px
                out[i, 1, rows, cols] = y + dy + s * (px - x) + c * (py - y) - py
        return torch.from_numpy(out)

    def move_agents(self, last: np.ndarray, tracks: np.ndarray, tau: np.ndarray,
                    grid: GridSpec) -> np.ndarray:
        """The last grid with the moving agents of ``tracks`` drawn at each time of ``tau``.

        :param last: <np.float32: H, W>. :param tracks: <np.float64: n, 8> rows of
            :func:`agent_tracks`. :param tau: <np.float64: F> seconds after the last past frame.
        :return: <np.float32: F, H, W>, still in the last past ego frame.
        """
        moving = tracks[np.hypot(tracks[:, 5], tracks[:, 6]) >= self.min_speed]
        base = last.copy()
        cells = []
        for x, y, length, width, yaw, *_ in moving:   # the cells each moving agent leaves
            rows, cols, _, _ = box_cells(grid, x, y, yaw, length + 2 * self.margin_m,
                                         width + 2 * self.margin_m)
            cells.append((rows, cols))
        for rows, cols in cells:
            base[rows, cols] = vacated_value(last, self.vacated)
        frames = np.repeat(base[None], len(tau), axis=0)
        for x, y, length, width, yaw, vx, vy, turn in moving:
            cu, su = math.cos(yaw), math.sin(yaw)
            for f, t in enumerate(tau):
                dx, dy, dyaw = displacement(vx, vy, turn, float(t))
                r, c, u, v = box_cells(grid, x + dx, y + dy, yaw + dyaw,
                                       length + 2 * self.margin_m, width + 2 * self.margin_m)
                # where each target cell was at the last past frame: back along the track
                sx, sy = x + cu * u - su * v, y + su * u + cu * v
                src_r, src_c, keep = grid.cells_from_ego(np.stack([sx, sy]))
                frame = frames[f]
                frame[r[keep], c[keep]] = np.maximum(frame[r[keep], c[keep]],
                                                     last[src_r[keep], src_c[keep]])
                if self.draw == "box":
                    r, c, _, _ = box_cells(grid, x + dx, y + dy, yaw + dyaw, length, width)
                    frame[r, c] = np.maximum(frame[r, c], self.box_value)
        return frames


def vacated_value(last: np.ndarray, vacated: str) -> float:
    """What the cells a moving agent leaves hold: 0.5 (``"unknown"``), or the median of the
    last grid's free cells (``"free"``; 0.5 if it has none)."""
    if vacated == "unknown":
        return 0.5
    free = last[last < FREE_BELOW]
    return float(np.median(free)) if free.size else 0.5


def agent_tracks(boxes: np.ndarray, instance: np.ndarray, timestamp_us: np.ndarray,
                 yaw_rate: bool = False, track_frames: int | None = None) -> np.ndarray:
    """Constant-velocity tracks of the agents of the last past frame.

    :param boxes: <np.float64: P, N, 5> x, y, length, width, yaw in the last past ego frame (NaN
        rows: padding). :param instance: <np.int64: P, N> (-1: padding).
    :param timestamp_us: <np.int64: P>.
    :param track_frames: Look at most this many frames back (None: all the past frames).
    :return: <np.float64: n, 8> per agent of the last frame: x, y, length, width, yaw of its last
        box, vx, vy (m/s, from its displacement since the earliest of those frames it is seen
        in; 0 if it is seen in the last frame only) and turn rate (rad/s; 0 unless ``yaw_rate``).
    """
    p = len(boxes)
    first_frame = 0 if track_frames is None else max(0, p - 1 - int(track_frames))
    last = np.flatnonzero(instance[p - 1] >= 0)
    out = np.zeros((len(last), 8))
    for k, n in enumerate(last):
        out[k, :5] = boxes[p - 1, n]
        for t in range(first_frame, p - 1):   # the earliest past frame that has the agent
            match = np.flatnonzero(instance[t] == instance[p - 1, n])
            if match.size:
                dt = (timestamp_us[p - 1] - timestamp_us[t]) * 1e-6
                first = boxes[t, match[0]]
                out[k, 5:7] = (boxes[p - 1, n, :2] - first[:2]) / dt
                if yaw_rate:
                    turn = (boxes[p - 1, n, 4] - first[4] + math.pi) % (2 * math.pi) - math.pi
                    out[k, 7] = turn / dt
                break
    return out


def displacement(vx: float, vy: float, turn: float, t: float) -> tuple[float, float, float]:
    """(dx, dy, dyaw) after ``t`` seconds of a velocity (vx, vy) that turns at ``turn`` rad/s."""
    if abs(turn) < 1e-6:
        return vx * t, vy * t, 0.0
    s, c = math.sin(turn * t), math.cos(turn * t)
    return ((s * vx + (c - 1.0) * vy) / turn, ((1.0 - c) * vx + s * vy) / turn, turn * t)


def box_cells(grid: GridSpec, x: float, y: float, yaw: float, length: float, width: float):
    """The cells whose centres lie inside a box, and those centres in the box's frame.

    :return: (rows, cols, u, v): <np.int64: m> cell indices and <np.float64: m> the centres'
        coordinates along the box's length (u) and width (v), metres from its centre.
    """
    reach = 0.5 * math.hypot(length, width)
    r0, c0, _ = grid.cells_from_ego(np.array([[x - reach, x + reach], [y + reach, y - reach]]))
    rows = np.arange(max(r0[0], 0), min(r0[1], grid.height - 1) + 1)
    cols = np.arange(max(c0[0], 0), min(c0[1], grid.width - 1) + 1)
    if rows.size == 0 or cols.size == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty, np.zeros(0), np.zeros(0)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    rr, cc = rr.ravel(), cc.ravel()
    px, py = grid.ego_from_cells(rr, cc)
    c, s = math.cos(yaw), math.sin(yaw)
    u = c * (px - x) + s * (py - y)
    v = -s * (px - x) + c * (py - y)
    inside = (np.abs(u) <= 0.5 * length) & (np.abs(v) <= 0.5 * width)
    return rr[inside], cc[inside], u[inside], v[inside]
