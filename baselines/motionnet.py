"""motionnet: a learned motion-field forecaster after MotionNet (Wu, Chen, Metaxas, "MotionNet:
Joint Perception and Motion Prediction for Autonomous Driving Based on Bird's Eye View Maps",
CVPR 2020).

From the P past grids resampled into the last past ego frame, a spatio-temporal pyramid network
(STPN) predicts for every cell of the last past grid its displacement at K future horizons
(``horizon_step_s`` apart) and whether it is moving. The forecast pushes the last past grid's
occupied mass along the predicted displacements (forward splatting, ``ogmbench.models.motion``): the
cells a moving blob leaves take the free estimate of the grid (as cv-agents'), the frames
between two horizons interpolate the displacement linearly, and each frame is then resampled
into the future ego frame extrapolated as cv-warp does (``ogmbench.models.ego_motion``). Warping keeps
the forecast as sharp as its input.

The network (shapes for P = 5, H = W = 128, ``channels`` (c0, c1, c2, c3, ...)), as the
paper's STPN with one input channel (occupancy probability) instead of 13 height bins::

    aligned past            <B, 1, 5, 128, 128>   (channel, time, rows, cols)
    stem: 2 x conv3x3 on every frame                                 -> <B, c0, 5, 128, 128>
    STC 1: conv3x3 stride 2 + conv3x3 per frame, conv over time (3)  -> <B, c1, 3, 64, 64>
    STC 2: the same                                                  -> <B, c2, 1, 32, 32>
    levels 3.. : conv3x3 stride 2 + conv3x3 (time is used up)        -> <B, c3, 16, 16>, ...
    decoder: upsample x2, concat the level's skip (max-pooled over time where it has time),
             2 x conv3x3                                             -> <B, c0, 128, 128>
    heads (conv3x3 + conv1x1): moving logit <B, 1, H, W>; the offsets between consecutive
             horizons <B, K, 2, H, W>, summed over horizons into displacements (metres dx, dy)

The post-processing (``moving_threshold``, ``min_displacement_m``, ``occupied``) was chosen on
the val split of the benchmark store with the shipped weights, by the rule cv-agents' options
were (the highest MAR 5->30, ties within 0.01 broken by the lower IS_5->30;
``scripts/sweep_on_val.py``, every candidate in docs/records/choose-motionnet.json). ``occupied``
must lie above the stored unknown level (``UNKNOWN_STORED`` = 128/255, a little above 0.5):
an unknown cell is no evidence of an object, so it carries no mass that moves.

Training (labels from the boxes, losses, what differs from the paper): ``baselines/
motionnet_train.py`` and docs/motionnet.md.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ogmbench.data.store import probability_to_uint8, uint8_to_probability
from ogmbench.grid import GridSpec
from ogmbench.models.ego_motion import (FILLS, MOTION_MODELS, into_future_frames,
                                        into_last_past_frame)
from ogmbench.models.motion import metres_to_cells, splat_forward
from ogmbench.models.registry import ForecasterError
from baselines.cv_agents import VACATED, vacated_value


def conv_bn(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out),
                         nn.ReLU(inplace=True))


class STC(nn.Module):
    """Spatio-temporal convolution: two 3x3 convolutions on every frame (the first with
    ``stride``), then one convolution along time that shortens it by ``temporal - 1``.

    <B, C_in, T, H, W> -> <B, C_out, T - temporal + 1, H / stride, W / stride>."""

    def __init__(self, c_in: int, c_out: int, stride: int, temporal: int):
        super().__init__()
        self.spatial = nn.Sequential(conv_bn(c_in, c_out, stride), conv_bn(c_out, c_out))
        self.temporal = nn.Sequential(nn.Conv3d(c_out, c_out, (temporal, 1, 1), bias=False),
                                      nn.BatchNorm3d(c_out), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, t, h, w = x.shape
        y = self.spatial(x.transpose(1, 2).reshape(b * t, c, h, w))           # <B*T, C, h, w>
        y = y.reshape(b, t, *y.shape[1:]).transpose(1, 2)                      # <B, C, T, h, w>
        return self.temporal(y)


FILL = "edge"      # what cells coming into view hold, in the past frames' resampling too
PAPER_CHANNELS = (32, 64, 128, 256, 512)
# 0.5 (unknown) as windows read it back from the store (128 / 255 in float32): the lowest
# allowed ``occupied``, since a cell moves when it lies above ``occupied``
UNKNOWN_STORED = float(uint8_to_probability(probability_to_uint8(np.float32(0.5))))


class MotionNet(nn.Module):
    """A motion field from the aligned past grids, and the forecast it gives.

    :param grid: Grid of the store.
    :param channels: Channels of the pyramid's levels, finest first: the per-frame stem, the
        two STC blocks (which use up the time axis), then spatial levels (at least one). The
        default is the paper's width; the ``cpu`` checkpoint records its own.
    :param horizons: K, future horizons the displacement is predicted at.
    :param horizon_step_s: Seconds between horizons (K x step should reach the forecast's end;
        later frames extrapolate the last two horizons).
    :param past: P, past frames the network takes.
    :param moving_threshold: Probability of the moving head above which a cell moves.
    :param min_displacement_m: ... and only if its displacement at +1 s is longer than this.
    :param occupied: Cells of the last grid above this carry mass that moves; at least
        ``UNKNOWN_STORED``, so that unknown cells never move.
    :param vacated: What a moving cell's old place holds (cv-agents' ``VACATED``).
    :param motion, history, damping_s, fill: the ego's motion model and fill (cv-warp's).
    :param frame_period_s: Time between frames (the windows are 10 Hz).
    """

    name = "motionnet"
    stochastic = False
    inputs = ("ogm", "ego_pose")

    def __init__(self, grid: GridSpec | None = None, channels=PAPER_CHANNELS,
                 horizons: int = 6, horizon_step_s: float = 0.5, past: int = 5,
                 moving_threshold: float = 0.5, min_displacement_m: float = 0.2,
                 occupied: float = 0.6, vacated: str = "free", motion: str = "ca",
                 history: int = 2, damping_s: float = 1.0, fill: str = FILL,
                 frame_period_s: float = 0.1):
        super().__init__()
        channels = tuple(int(c) for c in channels)
        if len(channels) < 4 or min(channels) < 1 or int(horizons) < 1 or int(past) < 3:
            raise ForecasterError("motionnet needs at least 4 pyramid levels of positive "
                                  "channels, horizons >= 1 and past >= 3")
        if motion not in MOTION_MODELS or fill not in FILLS or vacated not in VACATED:
            raise ForecasterError(f"motionnet: motion must be one of {MOTION_MODELS}, fill one "
                                  f"of {FILLS}, vacated one of {VACATED}")
        if not horizon_step_s > 0 or not 0 < moving_threshold < 1 or not 0 < occupied < 1:
            raise ForecasterError("motionnet needs horizon_step_s > 0 and thresholds in (0, 1)")
        if occupied < UNKNOWN_STORED:
            raise ForecasterError(f"motionnet occupied={occupied} would move unknown cells: it must "
                                  f"be at least {UNKNOWN_STORED:.4f} (128/255, the stored 0.5)")
        self.grid = grid or GridSpec()
        self.channels, self.horizons, self.past = channels, int(horizons), int(past)
        self.horizon_step_s = float(horizon_step_s)
        self.moving_threshold, self.occupied, self.vacated = (float(moving_threshold),
                                                              float(occupied), vacated)
        self.motion, self.history, self.damping_s, self.fill = (motion, int(history),
                                                                float(damping_s), fill)
        self.frame_period_s = float(frame_period_s)
        self.min_displacement_m = float(min_displacement_m)
        c = channels
        self.stem = nn.Sequential(conv_bn(1, c[0]), conv_bn(c[0], c[0]))
        t1 = (self.past + 1) // 2          # the two STC blocks shorten time P -> t1 -> 1
        self.stc1 = STC(c[0], c[1], 2, self.past - t1 + 1)
        self.stc2 = STC(c[1], c[2], 2, t1)
        self.down = nn.ModuleList(nn.Sequential(conv_bn(c[i - 1], c[i], 2), conv_bn(c[i], c[i]))
                                  for i in range(3, len(c)))
        self.up = nn.ModuleList(nn.Sequential(conv_bn(c[i + 1] + c[i], c[i]), conv_bn(c[i], c[i]))
                                for i in reversed(range(len(c) - 1)))
        self.offset_head = nn.Sequential(conv_bn(c[0], c[0]), nn.Conv2d(c[0], 2 * self.horizons, 1))
        self.moving_head = nn.Sequential(conv_bn(c[0], c[0]), nn.Conv2d(c[0], 1, 1))

    @property
    def size_multiple(self) -> int:
        """Grid sides must be a multiple of this (the pyramid halves them len(channels)-1 times)."""
        return 2 ** (len(self.channels) - 1)

    def forward(self, aligned: torch.Tensor) -> dict[str, torch.Tensor]:
        """:param aligned: <B, P, H, W> the past grids in the last past frame.
        :return: ``displacement`` <B, K, 2, H, W> metres (dx, dy, last past ego frame) and
            ``moving_logit`` <B, 1, H, W>."""
        b, p, h, w = aligned.shape
        if p != self.past or h % self.size_multiple or w % self.size_multiple:
            raise ForecasterError(f"motionnet: needs {self.past} past frames and grid sides that "
                                  f"are multiples of {self.size_multiple}, got {p} x {h} x {w}")
        x0 = self.stem(aligned.reshape(b * p, 1, h, w))   # <B*P, c0, H, W>
        x0 = x0.reshape(b, p, -1, h, w).transpose(1, 2)   # <B, c0, P, H, W>
        x1 = self.stc1(x0)                                # <B, c1, t1, H/2, W/2>
        x2 = self.stc2(x1)[:, :, 0]                       # <B, c2, H/4, W/4>
        skips = [x0.amax(dim=2), x1.amax(dim=2), x2]
        x = x2
        for level in self.down:                           # <B, c_i, H/2^i, W/2^i>
            x = level(x)
            skips.append(x)
        x = skips.pop()
        for level in self.up:                             # back up to <B, c0, H, W>
            skip = skips.pop()
            x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
            x = level(torch.cat([x, skip], dim=1))
        offsets = self.offset_head(x).reshape(b, self.horizons, 2, h, w)
        return {"displacement": offsets.cumsum(dim=1), "moving_logit": self.moving_head(x)}

    # -- inference ----------------------------------------------------------------------------
    def align(self, batch: dict[str, torch.Tensor]) -> np.ndarray:
        """<np.float32: B, P, H, W> the batch's past grids in each window's last past frame."""
        return align_past(batch["ogm"].detach().cpu().numpy(),
                          batch["ego_pose"].detach().cpu().numpy(), self.grid, self.fill)

    def fields(self, aligned: np.ndarray, device) -> tuple[np.ndarray, np.ndarray]:
        """(displacement <np.float32: B, K, 2, H, W> metres, moving <np.bool_: B, H, W>) of
        aligned past grids. A cell moves where the moving head says so and its displacement
        at +1 s exceeds ``min_displacement_m`` (the paper's post-processing); the others get
        zero displacement."""
        out = self(torch.from_numpy(np.ascontiguousarray(aligned)).to(device))
        disp = out["displacement"].float().cpu().numpy()
        one_second = np.stack([self.at_time(d, 1.0) for d in disp])      # <B, 2, H, W>
        moving = ((torch.sigmoid(out["moving_logit"][:, 0]) > self.moving_threshold).cpu().numpy()
                  & (np.hypot(one_second[:, 0], one_second[:, 1]) > self.min_displacement_m))
        return disp * moving[:, None, None], moving

    def at_time(self, disp: np.ndarray, tau_s: float) -> np.ndarray:
        """<np.float32: 2, H, W> one window's displacement at ``tau_s`` seconds, linear between
        the horizons (zero at 0 s; beyond the last, extrapolating its last two).

        :param disp: <np.float32: K, 2, H, W>."""
        pos = tau_s / self.horizon_step_s - 1.0          # fractional horizon index
        if pos < 0:
            return disp[0] * (tau_s / self.horizon_step_s)
        k = min(int(pos), self.horizons - 2) if self.horizons > 1 else 0
        if self.horizons == 1:
            return disp[0] * (tau_s / self.horizon_step_s)
        a = pos - k
        return (1.0 - a) * disp[k] + a * disp[k + 1]

    def motion_field(self, batch: dict[str, torch.Tensor], tau_s: float) -> torch.Tensor:
        """<torch.float32: B, 2, H, W> the predicted displacement (metres, last past ego frame)
        of every cell of the last past grid ``tau_s`` seconds after it. The evaluator asks for
        it right after ``predict`` on the same batch: that call's field is reused."""
        last = getattr(self, "_last_fields", None)
        if last is not None and last[0] is batch["ogm"]:
            disp = last[1]
        else:
            disp, _ = self.fields(self.align(batch), batch["ogm"].device)
        return torch.from_numpy(np.stack([self.at_time(d, tau_s) for d in disp]))

    def predict(self, batch: dict[str, torch.Tensor], horizon: int,
                num_samples: int = 1) -> torch.Tensor:
        """:param batch: ``ogm`` <torch.float32: B, P, H, W>, ``ego_pose`` <B, P, 3>,
            ``timestamp_us`` <torch.int64: B, P>. :return: <torch.float32: B, 1, horizon, H, W>."""
        aligned = self.align(batch)
        disp, moving = self.fields(aligned, batch["ogm"].device)
        self._last_fields = (batch["ogm"], disp)   # for motion_field on the same batch
        poses = batch["ego_pose"].detach().cpu().numpy().astype(np.float64)
        stamps = batch["timestamp_us"].detach().cpu().numpy()
        b, _, h, w = aligned.shape
        grid = self.grid.with_shape(h, w)
        tau = self.frame_period_s * np.arange(1, horizon + 1)
        out = np.empty((b, 1, horizon, h, w), np.float32)
        for i in range(b):
            frames = self.push_mass(aligned[i, -1], disp[i], moving[i], tau, grid)
            into_future_frames(frames, poses[i], stamps[i], tau, grid, out[i, 0], self.motion,
                               self.history, self.damping_s, self.fill)
        return torch.from_numpy(out).to(batch["ogm"].device)

    def push_mass(self, last: np.ndarray, disp: np.ndarray, moving: np.ndarray,
                  tau: np.ndarray, grid: GridSpec) -> np.ndarray:
        """The last grid with its moving occupied mass splatted along ``disp`` at each time.

        :param last: <np.float32: H, W>. :param disp: <np.float32: K, 2, H, W> metres.
        :param moving: <np.bool_: H, W>. :return: <np.float32: F, H, W> in the last past frame.
        """
        moves = moving & (last > self.occupied)
        free = vacated_value(last, self.vacated)
        base = last.copy()
        base[moves] = free
        mass = np.where(moves, last - free, 0.0).astype(np.float32)
        frames = np.empty((len(tau), *last.shape), np.float32)
        for f, t in enumerate(tau):
            pushed = splat_forward(mass, metres_to_cells(self.at_time(disp, float(t)), grid))
            np.clip(base + pushed, 0.0, 1.0, out=frames[f])
        return frames


def align_past(ogm: np.ndarray, poses: np.ndarray, grid: GridSpec, fill: str) -> np.ndarray:
    """<np.float32: B, P, H, W> past grids <B, P, H, W> resampled into each window's last past
    ego frame by its past poses <B, P, 3> (``ogmbench.models.ego_motion.into_last_past_frame``)."""
    ogm = np.asarray(ogm, np.float32)
    poses = np.asarray(poses, np.float64)
    b, p, h, w = ogm.shape
    aligned = np.empty_like(ogm)
    grid = grid.with_shape(h, w)
    for i in range(b):
        into_last_past_frame(ogm[i], poses[i], grid, aligned[i], fill)
    return aligned
