"""Layers and the forecaster base class the learned baselines share.

Every baseline's ``forward(past, horizon, future=None, true_mask=None)`` returns a dict with
``logits`` <float32: B, horizon, H, W> (occupancy logits of the future frames; probabilities
are their sigmoid) and whatever the model's own training hooks need (PredRNN v2: the memory
increments of its decoupling loss). Losses are computed outside ``forward`` (the shared one in
``baselines.train``, a model's own in its ``extra_losses`` hook). ``future`` and ``true_mask``
are training-only (teacher forcing / scheduled sampling); ``predict`` never passes them, so a
prediction sees past frames only.
"""
from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from baselines.configs import NoTraining, model_config
from ogmbench.grid import GridSpec


class GridForecaster(nn.Module):
    """Base of the grid-space baselines: forecaster protocol, config, and training hooks.

    Deterministic, OGM input only. The constructor reads the architecture keywords into
    ``self.config`` (the ``paper`` preset of ``name`` with them applied) and checks ``grid``
    against ``size_multiple``; a subclass calls it first and builds its layers from
    ``self.config``.

    Training hooks (the shared trainer calls them and knows no model):

    - :meth:`true_frame_probabilities` (and :meth:`teacher_mask`, which samples it): scheduled
      sampling of the inputs ``forward`` takes as ``true_mask``;
    - :meth:`extra_losses`: loss terms besides the frame loss.

    ``training_config`` is the dataclass of the model's own training fields (its hooks'
    ``training`` argument).
    """

    name: str = ""
    stochastic = False
    inputs = ("ogm",)
    training_config: type = NoTraining

    def __init__(self, grid: GridSpec | None = None, **config: Any):
        super().__init__()
        self.config = model_config(self.name, config)
        self.grid = grid
        if grid is not None:
            self.check_grid(grid.height, grid.width)

    @property
    def size_multiple(self) -> int:
        """Grid sides must be multiples of this (pooling / patching factor)."""
        return 1

    # --- training hooks ---------------------------------------------------------------------

    def true_frame_probabilities(self, training: Any, progress: float, past: int, future: int
                                 ) -> torch.Tensor | None:
        """Per input step of ``true_mask``, the probability of feeding the true frame at
        ``progress`` = step / max_steps in [0, 1) for windows of ``past`` + ``future`` frames,
        or None (the model takes no mask)."""
        return None

    def teacher_mask(self, training: Any, progress: float, batch: int, past: int, future: int,
                     generator: torch.Generator) -> torch.Tensor | None:
        """<B, steps> of 0/1 (1 = feed the true frame), drawn from
        :meth:`true_frame_probabilities`, or None."""
        probs = self.true_frame_probabilities(training, progress, past, future)
        if probs is None:
            return None
        return (torch.rand(batch, len(probs), generator=generator) < probs).float()

    def extra_losses(self, training: Any, outputs: dict) -> dict[str, torch.Tensor]:
        """Weighted loss terms added to the frame loss, by name (logged as ``train/<name>``)."""
        return {}

    # --- forecaster protocol ----------------------------------------------------------------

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


def hard_sigmoid(x: torch.Tensor) -> torch.Tensor:
    """Keras's ``hard_sigmoid`` (the one Lotter et al.'s PredNet gates use): clip(0.2 x + 0.5, 0, 1)."""
    return (0.2 * x + 0.5).clamp(0.0, 1.0)


GATE_ACTIVATIONS = {"sigmoid": torch.sigmoid, "hard_sigmoid": hard_sigmoid}


def gate_activation(name: str):
    if name not in GATE_ACTIVATIONS:
        raise TypeError(f"gate_activation must be one of {sorted(GATE_ACTIVATIONS)}, got {name!r}")
    return GATE_ACTIVATIONS[name]


class ConvLSTMCell(nn.Module):
    """ConvLSTM cell (Shi et al. 2015) without peepholes; one convolution gives all four gates.

    The output is ``o * tanh(c_new)`` with the UPDATED cell state.

    :param in_channels: Input channels.
    :param hidden: Hidden (and cell) channels.
    :param kernel: Convolution kernel (odd).
    :param gate: Activation of the i, f, o gates ("sigmoid" or "hard_sigmoid").
    """

    def __init__(self, in_channels: int, hidden: int, kernel: int = 3, gate: str = "sigmoid"):
        super().__init__()
        self.hidden = hidden
        self.gate = gate_activation(gate)
        self.gates = nn.Conv2d(in_channels + hidden, 4 * hidden, kernel, padding=kernel // 2)

    def initial_state(self, b: int, h: int, w: int, like: torch.Tensor):
        z = like.new_zeros(b, self.hidden, h, w)
        return (z, z)

    def forward(self, x: torch.Tensor, state):
        """:param x: <B, in, H, W>. :param state: (h, c), each <B, hidden, H, W>.
        :return: (h_new, (h_new, c_new))."""
        h, c = state
        i, f, g, o = torch.split(self.gates(torch.cat([x, h], 1)), self.hidden, dim=1)
        c_new = self.gate(f) * c + self.gate(i) * torch.tanh(g)
        h_new = self.gate(o) * torch.tanh(c_new)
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
