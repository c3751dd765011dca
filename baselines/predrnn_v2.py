"""PredRNN v2 (Wang et al. 2022): stacked spatiotemporal LSTM (ST-LSTM) cells.

Frames enter as patches (space to depth, ``patch_size`` 4: <B, 16, H/4, W/4>). Each ST-LSTM
layer keeps a temporal memory C (per layer, along time) and a spatiotemporal memory M that
zigzags: up the layers within a step and from the top layer to the bottom one across steps.
The cell returns the memory increments dC = i*g and dM = i'*g'; the decoupling loss (the
model's ``extra_losses`` training hook, outside ``forward``) pushes a shared 1x1 ``adapter`` of
them towards orthogonality; ``true_frame_probabilities`` is its reverse scheduled sampling. At step t
the model predicts frame t+1 from input frame t, which is the true frame or, under (reverse)
scheduled sampling during training and always at prediction time after the P observed frames,
its own previous prediction.

Shapes (paper size, 128x128): inputs <B, 16, 32, 32>; hidden/memories <B, 128, 32, 32>.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from baselines.configs import PredRNNv2Training
from baselines.layers import GridForecaster, from_patches, mix_inputs, to_patches
from ogmbench.grid import GridSpec


class STLSTMCell(nn.Module):
    """ST-LSTM cell of PredRNN v2 (no bias, as the authors' code).

    :return: h, c, m, delta_c, delta_m.
    """

    def __init__(self, in_channels: int, hidden: int, kernel: int, forget_bias: float):
        super().__init__()
        pad = kernel // 2
        self.hidden, self.forget_bias = hidden, forget_bias
        self.conv_x = nn.Conv2d(in_channels, 7 * hidden, kernel, padding=pad, bias=False)
        self.conv_h = nn.Conv2d(hidden, 4 * hidden, kernel, padding=pad, bias=False)
        self.conv_m = nn.Conv2d(hidden, 3 * hidden, kernel, padding=pad, bias=False)
        self.conv_o = nn.Conv2d(2 * hidden, hidden, kernel, padding=pad, bias=False)
        self.conv_last = nn.Conv2d(2 * hidden, hidden, 1, bias=False)

    def forward(self, x, h, c, m):
        i_x, f_x, g_x, i_xp, f_xp, g_xp, o_x = torch.split(self.conv_x(x), self.hidden, 1)
        i_h, f_h, g_h, o_h = torch.split(self.conv_h(h), self.hidden, 1)
        i_m, f_m, g_m = torch.split(self.conv_m(m), self.hidden, 1)
        delta_c = torch.sigmoid(i_x + i_h) * torch.tanh(g_x + g_h)
        c_new = torch.sigmoid(f_x + f_h + self.forget_bias) * c + delta_c
        delta_m = torch.sigmoid(i_xp + i_m) * torch.tanh(g_xp + g_m)
        m_new = torch.sigmoid(f_xp + f_m + self.forget_bias) * m + delta_m
        mem = torch.cat([c_new, m_new], 1)
        o = torch.sigmoid(o_x + o_h + self.conv_o(mem))
        h_new = o * torch.tanh(self.conv_last(mem))
        return h_new, c_new, m_new, delta_c, delta_m


class PredRNNv2(GridForecaster):
    """PredRNN v2 forecaster (keywords: ``baselines.configs.PredRNNv2Config``)."""

    name = "predrnn-v2"
    training_config = PredRNNv2Training

    def __init__(self, grid: GridSpec | None = None, **config):
        super().__init__(grid, **config)
        cfg = self.config
        nh, p = list(cfg.num_hidden), cfg.patch_size
        if len(set(nh)) != 1:
            raise TypeError("predrnn-v2: all layers must have the same width (M zigzags)")
        self.cells = nn.ModuleList(STLSTMCell(p * p if l == 0 else nh[l - 1], nh[l],
                                              cfg.filter_size, cfg.forget_bias)
                                   for l in range(len(nh)))
        self.conv_last = nn.Conv2d(nh[-1], p * p, 1, bias=False)
        self.adapter = nn.Conv2d(nh[0], nh[0], 1, bias=False)

    @property
    def size_multiple(self) -> int:
        return self.config.patch_size

    def true_frame_probabilities(self, training: PredRNNv2Training, progress: float, past: int,
                                 future: int) -> torch.Tensor:
        """Reverse scheduled sampling over the ``true_mask`` steps 1..P+F-2: encoder inputs (steps 1..P-1) true with
        probability r, forecaster inputs (P..P+F-2) with eta. Until ``rss_start`` both are
        0.5; then r rises as 1 - 0.5 exp(-(s - start) / alpha) and eta falls linearly, reaching
        1 and 0 at ``rss_end`` (s, start, end, alpha as fractions of the run)."""
        t = training
        if progress < t.rss_start:
            r, eta = 0.5, 0.5
        elif progress < t.rss_end:
            r = 1.0 - 0.5 * math.exp(-(progress - t.rss_start) / t.rss_alpha)
            eta = 0.5 - 0.5 * (progress - t.rss_start) / (t.rss_end - t.rss_start)
        else:
            r, eta = 1.0, 0.0
        return torch.tensor([r] * (past - 1) + [eta] * (future - 1))

    def extra_losses(self, training: PredRNNv2Training, outputs: dict) -> dict[str, torch.Tensor]:
        """``decouple_beta`` x the memory decoupling loss: mean |cos| between adapter(dC) and
        adapter(dM), per channel over positions, averaged over layers and steps."""
        terms = []
        for dc, dm in outputs["decouple"]:
            a = F.normalize(dc.flatten(2), dim=2)
            b = F.normalize(dm.flatten(2), dim=2)
            terms.append((a * b).sum(2).abs().mean())
        return {"decouple": training.decouple_beta * torch.stack(terms).mean()}

    def forward(self, past: torch.Tensor, horizon: int, future: torch.Tensor | None = None,
                true_mask: torch.Tensor | None = None) -> dict:
        """:param past: <B, P, H, W>. :param future: <B, F, H, W> true future frames (training).
        :param true_mask: <B, P+F-2> 0/1 (training): at step t >= 1, feed the true frame t
        (where 1) or the prediction of it. Without it, steps < P get true frames and later
        steps predictions.
        :return: ``logits`` <B, horizon, H, W>; ``decouple`` list of (adapter(dC), adapter(dM))
        <B, C, H/p, W/p> per layer and step (training mode only)."""
        b, p_len, h, w = past.shape
        self.check_grid(h, w)
        ps, nh = self.config.patch_size, self.config.num_hidden
        frames = past if future is None else torch.cat([past, future], 1)
        hs, ws = h // ps, w // ps
        hid = [past.new_zeros(b, n, hs, ws) for n in nh]
        cell = [past.new_zeros(b, n, hs, ws) for n in nh]
        mem = past.new_zeros(b, nh[0], hs, ws)
        x_gen, out, decouple = None, [], []
        for t in range(p_len + horizon - 1):
            if t == 0:
                net = to_patches(frames[:, 0:1], ps)
            elif true_mask is not None:
                net = mix_inputs(to_patches(frames[:, t:t + 1], ps), torch.sigmoid(x_gen),
                                 true_mask[:, t - 1])
            elif t < p_len:
                net = to_patches(frames[:, t:t + 1], ps)
            else:
                net = torch.sigmoid(x_gen)
            for l, layer in enumerate(self.cells):
                hid[l], cell[l], mem, dc, dm = layer(net if l == 0 else hid[l - 1], hid[l],
                                                      cell[l], mem)
                if self.training:  # only the training loss needs them
                    decouple.append((self.adapter(dc), self.adapter(dm)))
            x_gen = self.conv_last(hid[-1])                       # logits of frame t+1
            if t >= p_len - 1:
                out.append(from_patches(x_gen, ps)[:, 0])
        return {"logits": torch.stack(out, 1), "decouple": decouple}
