"""TAAConvLSTM (Lange, Itkina & Kochenderfer 2020): PredNet with a temporal-attention-augmented top cell.

Built as the authors' code (sisl/AttentionAugmentedConvLSTM: ``model/TAAConvLSTMCell.py``,
``TAAConv2d.py``, ``SpatioTemporalAttention.py``, ``SpatialAttention.py``, ``model.py``) has it:

- The top representation cell is a ConvLSTM with sigmoid gates, forget bias +1 and per-cell
  peephole weights on c, whose hidden-to-gate transform of each gate is
  ``[conv(h_{t-1}) -> C - dv channels ; TA(h_{t-1}, history) -> dv channels]``.
- TA (one per gate): ``heads`` heads, each with ``dk`` key/query and ``dv`` value channels
  (dk = dv = 250/1000 of C), queries from the current hidden state h_{t-1}, keys and values from
  each sampled past state, scaled dot product plus Bello et al.'s relative-position logits
  (query-dependent: q . r^W_{dx} + q . r^H_{dy}, tables of dk shared by the heads), softmax over
  the past state's positions, heads concatenated and projected (1x1) to dv channels; the
  per-state results are combined by learned weights over the sampled states.
- History: ``attention_horizon`` states spread over the last ``history_window`` steps by the
  published rule (indices ``linspace(max(n - window, 1), n, horizon, endpoint=False)`` of the
  n states kept so far, the zero initial state first and used only at the first step).
- The lower layers are PredNet's ConvLSTMs with sigmoid gates (the authors' ``ConvLSTMCell``).

Made grid- and device-independent: relative offsets beyond ``max_relative_distance`` (15: the
published table size at 128x128) share the last table entry, and the peephole weights, sized by
the grid the model is built for (as published), are resized bilinearly on another grid.

Shapes (paper size, 128x128 grid): top layer <B, 192, 16, 16>; history <B, 4, 192, 16, 16>;
attention logits <B, 4 states, 4 heads, 256, 256>.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from baselines.prednet import PredNet

# The grid a model built without one is sized for (the paper's 128x128 OGMs).
DEFAULT_GRID_SIDE = 128


def history_indices(length: int, horizon: int, window: int) -> list[int]:
    """Indices of the states attended to, among ``length`` kept (oldest first, 0 = the zero
    initial state): the published ``linspace(max(length - window, 1), length, horizon,
    endpoint=False)`` truncated to integers (here in exact integer arithmetic), all 0 while
    only the initial state exists."""
    if length <= 1:
        return [0] * horizon
    start = max(length - window, 1)
    return [start + (k * (length - start)) // horizon for k in range(horizon)]


class TemporalAttention(nn.Module):
    """Multi-head attention of the current hidden state over sampled past hidden states.

    :param channels: C of the hidden states. :param dk, dv: key/query and value channels of
    each head. :param heads: Heads. :param horizon: States attended to.
    :param max_dist: Relative offsets beyond this share the table's last entry.
    """

    def __init__(self, channels: int, dk: int, dv: int, heads: int, horizon: int, max_dist: int):
        super().__init__()
        self.dk, self.dv, self.heads, self.horizon, self.max_dist = dk, dv, heads, horizon, max_dist
        self.query = nn.Conv2d(channels, heads * dk, 1)
        self.key = nn.Conv2d(channels, heads * dk, 1)
        self.value = nn.Conv2d(channels, heads * dv, 1)
        self.project = nn.Conv2d(heads * dv, dv, 1)
        side = 2 * max_dist + 1
        # Bello et al.'s relative embeddings, N(0, 1) as published
        self.rel_w = nn.Parameter(torch.randn(side, dk))
        self.rel_h = nn.Parameter(torch.randn(side, dk))
        # weights over the sampled states (the published 1x1 conv over them, no bias)
        bound = 1.0 / math.sqrt(horizon)
        self.time_weight = nn.Parameter(torch.empty(horizon).uniform_(-bound, bound))

    def _offsets(self, h: int, w: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        """<N, N> table indices of (key x - query x) and (key y - query y), clipped."""
        ys = torch.arange(h, device=device).repeat_interleave(w)
        xs = torch.arange(w, device=device).repeat(h)
        d = self.max_dist
        dx = (xs[None, :] - xs[:, None]).clamp(-d, d) + d
        dy = (ys[None, :] - ys[:, None]).clamp(-d, d) + d
        return dx, dy

    def forward(self, current: torch.Tensor, history: torch.Tensor) -> torch.Tensor:
        """:param current: <B, C, H, W> queries' state. :param history: <B, tau, C, H, W>
        sampled states, oldest first. :return: <B, dv, H, W>."""
        b, c, h, w = current.shape
        tau, n, hd = history.shape[1], h * w, self.heads
        past = history.flatten(0, 1)                                      # <B*tau, C, H, W>
        q = self.query(current).view(b, hd, self.dk, n) * self.dk ** -0.5
        k = self.key(past).view(b, tau, hd, self.dk, n)
        v = self.value(past).view(b, tau, hd, self.dv, n)
        logits = torch.einsum("bhcn,bthcm->bthnm", q, k)                 # <B, tau, hd, N, N>
        dx, dy = self._offsets(h, w, current.device)
        qw = torch.einsum("bhcn,rc->bhnr", q, self.rel_w)                # <B, hd, N, side>
        qh = torch.einsum("bhcn,rc->bhnr", q, self.rel_h)
        rel = (torch.gather(qw, 3, dx.expand(b, hd, n, n))
               + torch.gather(qh, 3, dy.expand(b, hd, n, n)))              # <B, hd, N, N>
        att = (logits + rel[:, None]).softmax(-1)
        out = torch.einsum("bthnm,bthcm->bthcn", att, v)                 # <B, tau, hd, dv, N>
        out = self.project(out.reshape(b * tau, hd * self.dv, h, w)).view(b, tau, self.dv, h, w)
        return (out * self.time_weight[:tau].view(1, tau, 1, 1, 1)).sum(1)


class TAAConvLSTMCell(nn.Module):
    """ConvLSTM cell with temporal-attention-augmented hidden transforms (one TA per gate),
    peepholes and forget bias, as published. Output uses the updated cell state.

    :param in_channels, hidden, kernel: as :class:`~baselines.layers.ConvLSTMCell`.
    :param side: (H, W) of the layer on the grid the model is built for (peephole size).
    """

    def __init__(self, in_channels: int, hidden: int, kernel: int, *, horizon: int, window: int,
                 heads: int, key_ratio: float, value_ratio: float, max_dist: int,
                 forget_bias: float, peephole: bool, side: tuple[int, int]):
        super().__init__()
        self.hidden, self.horizon, self.window, self.forget_bias = hidden, horizon, window, forget_bias
        dk = max(1, int(key_ratio * hidden))
        dv = max(1, int(value_ratio * hidden))
        if dv >= hidden:
            raise TypeError("TAAConvLSTM: value_ratio must leave convolution channels (< 1)")
        self.dv = dv
        self.conv_x = nn.Conv2d(in_channels, 4 * hidden, kernel, padding=kernel // 2)
        self.conv_h = nn.Conv2d(hidden, 4 * (hidden - dv), kernel, padding=kernel // 2, bias=False)
        self.attention = nn.ModuleList(TemporalAttention(hidden, dk, dv, heads, horizon, max_dist)
                                       for _ in range(4))
        # peepholes W_ci, W_cf, W_co (zeros at the start, as published)
        self.peephole = nn.Parameter(torch.zeros(3, hidden, *side)) if peephole else None

    def initial_state(self, b: int, h: int, w: int, like: torch.Tensor):
        z = like.new_zeros(b, self.hidden, h, w)
        return (z, z, [z])

    def _peepholes(self, h: int, w: int) -> torch.Tensor:
        p = self.peephole
        if p.shape[-2:] != (h, w):  # another grid than the one built for
            p = F.interpolate(p, size=(h, w), mode="bilinear", align_corners=False)
        return p

    def forward(self, x: torch.Tensor, state):
        """:param x: <B, in, H, W>. :param state: (h, c, kept): kept holds the zero initial
        state and every output so far, oldest first. :return: (h_new, (h_new, c_new, kept'))."""
        h, c, kept = state
        idx = history_indices(len(kept), self.horizon, self.window)
        history = torch.stack([kept[i] for i in idx], 1)                 # <B, tau, C, H, W>
        gx = torch.split(self.conv_x(x), self.hidden, dim=1)
        gh = torch.split(self.conv_h(h), self.hidden - self.dv, dim=1)
        i, f, g, o = (gx[j] + torch.cat([gh[j], self.attention[j](h, history)], 1)
                      for j in range(4))
        if self.peephole is not None:
            w_ci, w_cf, w_co = self._peepholes(*h.shape[-2:])
            i, f = i + c * w_ci, f + c * w_cf
        c_new = torch.sigmoid(f + self.forget_bias) * c + torch.sigmoid(i) * torch.tanh(g)
        if self.peephole is not None:
            o = o + c_new * w_co
        h_new = torch.sigmoid(o) * torch.tanh(c_new)
        return h_new, (h_new, c_new, kept + [h_new])


class TAAConvLSTM(PredNet):
    """PredNet with a TAAConvLSTM top cell (keywords: ``baselines.configs.TAAConvLSTMConfig``)."""

    name = "taaconvlstm"

    def make_cell(self, layer: int, in_channels: int, hidden: int, kernel: int) -> nn.Module:
        if layer < len(self.config.stack_sizes) - 1:
            return super().make_cell(layer, in_channels, hidden, kernel)
        cfg = self.config
        hh, ww = ((self.grid.height, self.grid.width) if self.grid is not None
                  else (DEFAULT_GRID_SIDE, DEFAULT_GRID_SIDE))
        side = (hh >> layer, ww >> layer)
        return TAAConvLSTMCell(in_channels, hidden, kernel, horizon=cfg.attention_horizon,
                               window=cfg.history_window, heads=cfg.heads,
                               key_ratio=cfg.key_ratio, value_ratio=cfg.value_ratio,
                               max_dist=cfg.max_relative_distance, forget_bias=cfg.forget_bias,
                               peephole=cfg.peephole, side=side)
