"""Layers and the forecaster plumbing the learned baselines share.

Every baseline's ``forward(past, horizon, future=None, true_mask=None)`` returns a dict with
``logits`` <float32: B, horizon, H, W> (occupancy logits of the future frames; probabilities
are their sigmoid) and, for PredRNN v2, the tensors its decoupling loss needs. Losses are
computed by ``baselines.train``, never inside ``forward``. ``future`` and ``true_mask`` are
training-only (teacher forcing / scheduled sampling); ``predict`` never passes them, so a
prediction sees past frames only.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class GridForecaster(nn.Module):
    """Forecaster-protocol side of a grid-space baseline: deterministic, OGM input only."""

    stochastic = False
    inputs = ("ogm",)
    # Grid sides must be multiples of this (pooling / patching); set by each model.
    size_multiple = 1

    def check_grid(self, h: int, w: int) -> None:
        m = self.size_multiple
        if h % m or w % m:
            raise ValueError(f"{self.name}: grid {h}x{w} is not a multiple of {m} "
                             "(its pooling/patching factor)")

    def predict(self, batch: dict[str, torch.Tensor], horizon: int,
                num_samples: int = 1) -> torch.Tensor:
        """:param batch: ``ogm`` <float32: B, P, H, W> past probabilities.
        :return: <float32: B, 1, horizon, H, W> future probabilities."""
        past = batch["ogm"].to(torch.float32)
        with torch.no_grad():
            logits = self.forward(past, horizon)["logits"]
        return torch.sigmoid(logits)[:, None].contiguous()


class ConvLSTMCell(nn.Module):
    """ConvLSTM cell (Shi et al. 2015) without peepholes; one convolution gives all four gates.

    The output is ``o * tanh(c_new)`` with the UPDATED cell state (a popular toolkit uses the
    previous one, which delays every input by a step).

    :param in_channels: Input channels.
    :param hidden: Hidden (and cell) channels.
    :param kernel: Convolution kernel (odd).
    """

    def __init__(self, in_channels: int, hidden: int, kernel: int = 3):
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Conv2d(in_channels + hidden, 4 * hidden, kernel, padding=kernel // 2)

    def initial_state(self, b: int, h: int, w: int, like: torch.Tensor):
        z = like.new_zeros(b, self.hidden, h, w)
        return (z, z)

    def forward(self, x: torch.Tensor, state):
        """:param x: <B, in, H, W>. :param state: (h, c), each <B, hidden, H, W>.
        :return: (h_new, (h_new, c_new))."""
        h, c = state
        i, f, g, o = torch.split(self.gates(torch.cat([x, h], 1)), self.hidden, dim=1)
        c_new = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h_new = torch.sigmoid(o) * torch.tanh(c_new)
        return h_new, (h_new, c_new)


def to_patches(x: torch.Tensor, p: int) -> torch.Tensor:
    """<B, C, H, W> -> <B, C*p*p, H/p, W/p> (space to depth)."""
    return F.pixel_unshuffle(x, p) if p > 1 else x


def from_patches(x: torch.Tensor, p: int) -> torch.Tensor:
    """<B, C*p*p, H/p, W/p> -> <B, C, H, W>."""
    return F.pixel_shuffle(x, p) if p > 1 else x


def mix_inputs(true: torch.Tensor, generated: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Scheduled sampling: per sample, the true frame where ``mask`` is 1, else the model's.

    :param true, generated: <B, C, H, W>. :param mask: <B> of 0/1.
    """
    m = mask.to(true.dtype).view(-1, *([1] * (true.dim() - 1)))
    return m * true + (1 - m) * generated
