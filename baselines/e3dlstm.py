"""E3D-LSTM (Wang et al. 2019): eidetic 3-D LSTM with a recall gate.

Each step sees the last ``window`` frames (patched, <B, p*p, window, H/p, W/p>) through 3-D
convolutions of kernel (window, k, k) (time unpadded, then repeated back to ``window``). Per
layer, with X the input, H the hidden state, C the cell, M the global memory (zigzagging up the
layers and from the top to the bottom across steps, as in PredRNN), the paper's equations:

    i, g, r = sigma/tanh/sigma(W_x X + W_h H)
    RECALL  = softmax(r . C_hist^T) . C_hist          (attention over the layer's past cells)
    C_t     = i * g + LayerNorm(C_{t-1} + RECALL)
    i', g', f' = sigma/tanh/sigma(W'_x X + W_m M)
    M_t     = i' * g' + f' * M                          (the UPDATED global memory is returned)
    o       = sigma(W_xo X + W_ho H + W_co C_t + W_mo M_t)
    H_t     = o * tanh(W_1x1x1 [C_t, M_t])

Fixes against the widely copied code: the cell returns M_t (the copies return the old M, so
the global memory never changes), M's update uses M itself (not tanh of a fourth convolution of
M), the recall attention flattens positions x channels correctly (the copies reshape a
channels-first tensor straight to (positions, channels)), the output gate is a sigmoid, and the
LayerNorm is GroupNorm(1, C) (LayerNorm over (C, window, H, W) with per-channel affine), which
does not tie the weights to one grid size.

Shapes (paper size, 128x128): X <B, 16, 2, 32, 32>; H, C, M <B, 128, 2, 32, 32>; recall keys
<B, tau*2048, 128>.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from baselines.configs import E3DLSTMTraining
from baselines.layers import GridForecaster, from_patches, mix_inputs, to_patches
from ogmbench.grid import GridSpec


class Conv3dSame(nn.Module):
    """3-D convolution, unpadded in time, output repeated back to the input's window length."""

    def __init__(self, c_in: int, c_out: int, kernel: tuple[int, int, int]):
        super().__init__()
        self.conv = nn.Conv3d(c_in, c_out, kernel, padding=(0, kernel[1] // 2, kernel[2] // 2),
                              bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(self.conv(x), size=x.shape[-3:], mode="nearest")


def _attend(q: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
    """softmax(q kv^T) kv. :param q: <B, n, C>. :param kv: <B, m, C>. :return: <B, n, C>."""
    return torch.softmax(q @ kv.transpose(1, 2), dim=-1) @ kv


class E3DLSTMCell(nn.Module):
    """Eidetic 3-D LSTM cell (see the module docstring)."""

    def __init__(self, in_channels: int, hidden: int, kernel: tuple[int, int, int],
                 forget_bias: float, recall_chunk: int | None = None):
        super().__init__()
        self.hidden, self.forget_bias, self.recall_chunk = hidden, forget_bias, recall_chunk
        self.conv_x = Conv3dSame(in_channels, 7 * hidden, kernel)   # i g r o i' g' f'
        self.conv_h = Conv3dSame(hidden, 4 * hidden, kernel)         # i g r o
        self.conv_m = Conv3dSame(hidden, 3 * hidden, kernel)         # i' g' f'
        self.conv_new_cell = Conv3dSame(hidden, hidden, kernel)      # W_co
        self.conv_new_gm = Conv3dSame(hidden, hidden, kernel)        # W_mo
        self.conv_last = nn.Conv3d(2 * hidden, hidden, 1, bias=False)
        self.norm_c = nn.GroupNorm(1, hidden)

    def recall(self, r: torch.Tensor, history: torch.Tensor) -> torch.Tensor:
        """softmax(r . C_hist^T) . C_hist over positions x window.

        With ``recall_chunk`` the queries go in chunks, each under gradient checkpointing: the
        backward pass recomputes a chunk's <B, chunk, tau*N> attention map instead of keeping
        all of them (at the paper size, batch 16, 19 steps: ~184 GB kept otherwise).

        :param r: <B, C, T, H, W> recall gate. :param history: <B, C, tau*T, H, W> past cells.
        :return: <B, C, T, H, W>."""
        q = r.flatten(2).transpose(1, 2)                 # <B, N, C>
        kv = history.flatten(2).transpose(1, 2)          # <B, tau*N, C>
        chunk = self.recall_chunk
        if chunk is None:
            att = _attend(q, kv)
        else:
            grad = torch.is_grad_enabled() and (q.requires_grad or kv.requires_grad)
            parts = [checkpoint(_attend, q[:, s:s + chunk], kv, use_reentrant=False) if grad
                     else _attend(q[:, s:s + chunk], kv) for s in range(0, q.shape[1], chunk)]
            att = torch.cat(parts, 1)
        return att.transpose(1, 2).reshape(r.shape)

    def forward(self, x, h, c, m, history):
        """:param x: <B, in, T, H, W>. :param h, c, m: <B, C, T, H, W>. :param history: past
        cells concatenated on T, or None. :return: h, c, m (all updated)."""
        i_x, g_x, r_x, o_x, ip_x, gp_x, fp_x = torch.split(self.conv_x(x), self.hidden, 1)
        i_h, g_h, r_h, o_h = torch.split(self.conv_h(h), self.hidden, 1)
        i = torch.sigmoid(i_x + i_h)
        g = torch.tanh(g_x + g_h)
        r = torch.sigmoid(r_x + r_h)
        recalled = self.recall(r, history) if history is not None else torch.zeros_like(c)
        c_new = i * g + self.norm_c(c + recalled)
        ip_m, gp_m, fp_m = torch.split(self.conv_m(m), self.hidden, 1)
        m_new = (torch.sigmoid(ip_x + ip_m) * torch.tanh(gp_x + gp_m)
                 + torch.sigmoid(fp_x + fp_m + self.forget_bias) * m)
        o = torch.sigmoid(o_x + o_h + self.conv_new_cell(c_new) + self.conv_new_gm(m_new))
        h_new = o * torch.tanh(self.conv_last(torch.cat([c_new, m_new], 1)))
        return h_new, c_new, m_new


class E3DLSTM(GridForecaster):
    """E3D-LSTM forecaster (keywords: ``baselines.configs.E3DLSTMConfig``)."""

    name = "e3dlstm"
    training_config = E3DLSTMTraining

    def __init__(self, grid: GridSpec | None = None, **config):
        super().__init__(grid, **config)
        cfg = self.config
        nh, p, kernel = list(cfg.num_hidden), cfg.patch_size, tuple(cfg.filter_size)
        if len(set(nh)) != 1:
            raise TypeError("e3dlstm: all layers must have the same width (M zigzags)")
        if cfg.recall_chunk is not None and cfg.recall_chunk < 1:
            raise TypeError("e3dlstm: recall_chunk must be positive or None")
        self.window = kernel[0]
        self.cells = nn.ModuleList(E3DLSTMCell(p * p if l == 0 else nh[l - 1], nh[l], kernel,
                                               cfg.forget_bias, cfg.recall_chunk)
                                   for l in range(len(nh)))
        # <B, C, window, h, w> -> <B, p*p, 1, h, w>
        self.conv_last = nn.Conv3d(nh[-1], p * p, (self.window, 1, 1), stride=(self.window, 1, 1),
                                   bias=False)

    @property
    def size_multiple(self) -> int:
        return self.config.patch_size

    def true_frame_probabilities(self, training: E3DLSTMTraining, progress: float, past: int,
                                 future: int) -> torch.Tensor:
        """Scheduled sampling over the F-1 forecast inputs: true-frame probability falling
        linearly from 1 to 0 over the first ``ss_end`` of the run."""
        return torch.full((future - 1,), max(0.0, 1.0 - progress / training.ss_end))

    def forward(self, past: torch.Tensor, horizon: int, future: torch.Tensor | None = None,
                true_mask: torch.Tensor | None = None) -> dict:
        """:param past: <B, P, H, W>. :param future: <B, F, H, W> (training).
        :param true_mask: <B, F-1> 0/1 (training, scheduled sampling of the forecast inputs).
        :return: ``logits`` <B, horizon, H, W>."""
        b, p_len, h, w = past.shape
        self.check_grid(h, w)
        ps, nh, win = self.config.patch_size, self.config.num_hidden, self.window
        keep = self.config.recall_length
        frames = past if future is None else torch.cat([past, future], 1)
        hs, ws = h // ps, w // ps
        zeros = past.new_zeros(b, nh[0], win, hs, ws)
        hid, cell, mem = [zeros] * len(nh), [zeros] * len(nh), zeros
        history: list[list[torch.Tensor]] = [[] for _ in nh]
        recent = [past.new_zeros(b, ps * ps, hs, ws)] * win
        x_gen, out = None, []
        for t in range(p_len + horizon - 1):
            if t < p_len:
                net = to_patches(frames[:, t:t + 1], ps)
            elif true_mask is not None:
                net = mix_inputs(to_patches(frames[:, t:t + 1], ps), torch.sigmoid(x_gen),
                                 true_mask[:, t - p_len])
            else:
                net = torch.sigmoid(x_gen)
            recent = recent[1:] + [net]
            x = torch.stack(recent, 2)                             # <B, p*p, window, h, w>
            for l, layer in enumerate(self.cells):
                past_cells = torch.cat(history[l], 2) if history[l] else None
                hid[l], cell[l], mem = layer(x if l == 0 else hid[l - 1], hid[l], cell[l], mem,
                                             past_cells)
                history[l].append(cell[l])
                if keep is not None:
                    history[l] = history[l][-keep:]
            x_gen = self.conv_last(hid[-1])[:, :, 0]               # logits of frame t+1
            if t >= p_len - 1:
                out.append(from_patches(x_gen, ps)[:, 0])
        return {"logits": torch.stack(out, 1)}
