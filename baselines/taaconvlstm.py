"""TAAConvLSTM (Lange, Itkina & Kochenderfer 2020): PredNet with a temporal-attention-augmented top cell.

The top representation cell is a ConvLSTM whose hidden-to-gate transform of each gate is
``[conv(h_{t-1}) ; TA(h_{t-1}, history)]``: an ordinary convolution giving ``C - dv`` channels
concatenated with ``dv`` channels of temporal attention. TA attends from every position of the
current hidden state (queries) to every position of each of the last ``attention_horizon``
hidden states (keys/values), with a learned bias on the relative spatial offset, and combines
the per-frame results with learned weights indexed by relative time (1 = previous state).

Unlike the published code, the relative-position table is indexed by clipped offsets (at most
``max_relative_distance`` cells) and the peephole weights are gone (the published ones are
H x W tensors allocated on ``cuda:0``), so the cell works at any grid size and on CPU.

Shapes (paper size, 128x128 grid): top layer <B, 192, 16, 16>; history <B, tau<=4, 192, 16, 16>;
attention logits <B*tau, heads, 256, 256>.
"""
from __future__ import annotations

import torch
from torch import nn

from baselines.prednet import PredNet


class TemporalAttention(nn.Module):
    """Multi-head attention of the current hidden state over past hidden states.

    :param channels: C of the hidden states. :param dk, dv: key/query and value channels.
    :param heads: Heads (dk and dv must divide by it). :param horizon: tau, past states used.
    :param max_dist: Relative offsets beyond this are clipped.
    """

    def __init__(self, channels: int, dk: int, dv: int, heads: int, horizon: int, max_dist: int):
        super().__init__()
        if dk % heads or dv % heads:
            raise TypeError(f"TAAConvLSTM: key ({dk}) and value ({dv}) channels must divide by "
                            f"the {heads} heads")
        self.dk, self.dv, self.heads, self.horizon, self.max_dist = dk, dv, heads, horizon, max_dist
        self.query = nn.Conv2d(channels, dk, 1)
        self.key = nn.Conv2d(channels, dk, 1)
        self.value = nn.Conv2d(channels, dv, 1)
        side = 2 * max_dist + 1
        self.rel_bias = nn.Parameter(torch.zeros(heads, side, side))   # (head, dy, dx)
        self.time_weight = nn.Parameter(torch.full((horizon,), 1.0 / horizon))

    def _relative_bias(self, h: int, w: int, device) -> torch.Tensor:
        """<heads, h*w, h*w> bias of query position i attending to key position j."""
        ys = torch.arange(h, device=device).repeat_interleave(w)
        xs = torch.arange(w, device=device).repeat(h)
        d = self.max_dist
        dy = (ys[None, :] - ys[:, None]).clamp(-d, d) + d
        dx = (xs[None, :] - xs[:, None]).clamp(-d, d) + d
        return self.rel_bias[:, dy, dx]

    def forward(self, current: torch.Tensor, history: list[torch.Tensor]) -> torch.Tensor:
        """:param current: <B, C, H, W>. :param history: up to tau states <B, C, H, W>, most
        recent first. :return: <B, dv, H, W> (zeros when the history is empty)."""
        b, _, h, w = current.shape
        if not history:
            return current.new_zeros(b, self.dv, h, w)
        n, hd, tau = h * w, self.heads, len(history)
        past = torch.stack(history, 1).flatten(0, 1)                     # <B*tau, C, H, W>
        q = self.query(current).view(b, hd, self.dk // hd, n)            # <B, hd, dkh, N>
        q = q.repeat_interleave(tau, 0)                                  # <B*tau, hd, dkh, N>
        k = self.key(past).view(b * tau, hd, self.dk // hd, n)
        v = self.value(past).view(b * tau, hd, self.dv // hd, n)
        logits = torch.einsum("bhcn,bhcm->bhnm", q, k) * (self.dk // hd) ** -0.5
        logits = logits + self._relative_bias(h, w, current.device)[None]
        att = torch.einsum("bhnm,bhcm->bhcn", logits.softmax(-1), v)     # <B*tau, hd, dvh, N>
        att = att.reshape(b, tau, self.dv, h, w)
        weights = self.time_weight[:tau].view(1, tau, 1, 1, 1)
        return (att * weights).sum(1)


class TAAConvLSTMCell(nn.Module):
    """ConvLSTM cell with temporal-attention-augmented hidden transforms (one TA per gate, as
    published). Output uses the updated cell state.

    :param in_channels, hidden, kernel: as :class:`~baselines.layers.ConvLSTMCell`.
    """

    def __init__(self, in_channels: int, hidden: int, kernel: int, *, horizon: int, heads: int,
                 key_ratio: float, value_ratio: float, max_dist: int):
        super().__init__()
        self.hidden, self.horizon = hidden, horizon
        dk = max(heads, int(round(key_ratio * hidden / heads)) * heads)
        dv = max(heads, int(round(value_ratio * hidden / heads)) * heads)
        if dv >= hidden:
            raise TypeError("TAAConvLSTM: value_ratio must leave convolution channels (< 1)")
        self.dv = dv
        self.conv_x = nn.Conv2d(in_channels, 4 * hidden, kernel, padding=kernel // 2)
        self.conv_h = nn.Conv2d(hidden, 4 * (hidden - dv), kernel, padding=kernel // 2, bias=False)
        self.attention = nn.ModuleList(TemporalAttention(hidden, dk, dv, heads, horizon, max_dist)
                                       for _ in range(4))

    def initial_state(self, b: int, h: int, w: int, like: torch.Tensor):
        z = like.new_zeros(b, self.hidden, h, w)
        return (z, z, [])

    def forward(self, x: torch.Tensor, state):
        """:param x: <B, in, H, W>. :param state: (h, c, history): history holds the cell's last
        tau outputs, most recent (h) first.
        :return: (h_new, (h_new, c_new, history'))."""
        h, c, history = state
        gx = torch.split(self.conv_x(x), self.hidden, dim=1)
        gh = torch.split(self.conv_h(h), self.hidden - self.dv, dim=1)
        gates = [gx[j] + torch.cat([gh[j], self.attention[j](h, history)], 1) for j in range(4)]
        i, f, g, o = gates
        c_new = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h_new = torch.sigmoid(o) * torch.tanh(c_new)
        # the next step's query is h_new; it attends to h_new, h_{t-1}, ... (tau states)
        new_history = ([h_new] + history)[:self.horizon]
        return h_new, (h_new, c_new, new_history)


class TAAConvLSTM(PredNet):
    """PredNet with a TAAConvLSTM top cell (keywords: ``baselines.configs.TAAConvLSTMConfig``)."""

    name = "taaconvlstm"

    def make_cell(self, layer: int, in_channels: int, hidden: int, kernel: int) -> nn.Module:
        if layer < len(self.config.stack_sizes) - 1:
            return super().make_cell(layer, in_channels, hidden, kernel)
        cfg = self.config
        return TAAConvLSTMCell(in_channels, hidden, kernel, horizon=cfg.attention_horizon,
                               heads=cfg.heads, key_ratio=cfg.key_ratio,
                               value_ratio=cfg.value_ratio, max_dist=cfg.max_relative_distance)
