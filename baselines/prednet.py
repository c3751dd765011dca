"""PredNet (Lotter, Kreiman & Cox 2016), as used for OGM prediction by Itkina et al. 2019.

Per layer l: a representation ConvLSTM R_l (hard-sigmoid gates, as Lotter et al.'s code), a
prediction Ahat_l = ReLU(conv(R_l)) (layer 0:
occupancy logits, probability = sigmoid), a target A_l (layer 0: the frame; above:
maxpool(ReLU(conv(E_{l-1})))) and an error E_l = [ReLU(A_l - Ahat_l), ReLU(Ahat_l - A_l)].
Each step runs top-down (R_l from E_l(t-1), R_l(t-1) and upsampled R_{l+1}(t)) and then
bottom-up (predictions, errors, targets). The prediction of frame t is made at step t from
errors up to t-1. After the P observed frames the model extrapolates (Lotter et al.'s
multi-step fine-tuning): from step P on, the layer-0 target A_0 is the PREVIOUS step's
prediction, as in Lotter et al.'s ``prednet.py`` (``extrap_start_time``), so no future frame is
seen and the layer-0 error stays non-zero.

Shapes for the paper size at 128x128 (stacks 1, 48, 96, 192): A/Ahat <B, 1|48|96|192, 128|64|32|16,
...>, E twice those channels, R like A.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from baselines.layers import ConvLSTMCell, GridForecaster
from ogmbench.grid import GridSpec


class PredNet(GridForecaster):
    """PredNet forecaster (architecture keywords: see ``baselines.configs.PredNetConfig``)."""

    name = "prednet"

    def __init__(self, grid: GridSpec | None = None, **config):
        super().__init__(grid, **config)
        cfg = self.config
        a, r = cfg.stack_sizes, cfg.r_stack_sizes
        n = len(a)
        if not (len(r) == n and len(cfg.ahat_filt_sizes) == n and len(cfg.r_filt_sizes) == n
                and len(cfg.a_filt_sizes) == n - 1):
            raise TypeError(f"{self.name}: stack/filter size lists do not match in length")
        if a[0] != 1:
            raise TypeError(f"{self.name}: stack_sizes[0] is the input's channels and must be 1")
        self.layers = n
        self.cells = nn.ModuleList(
            self.make_cell(l, 2 * a[l] + (r[l + 1] if l < n - 1 else 0), r[l], cfg.r_filt_sizes[l])
            for l in range(n))
        self.ahat = nn.ModuleList(nn.Conv2d(r[l], a[l], k, padding=k // 2)
                                  for l, k in enumerate(cfg.ahat_filt_sizes))
        self.a_conv = nn.ModuleList(nn.Conv2d(2 * a[l], a[l + 1], k, padding=k // 2)
                                    for l, k in enumerate(cfg.a_filt_sizes))

    @property
    def size_multiple(self) -> int:
        return 2 ** (len(self.config.stack_sizes) - 1)

    def make_cell(self, layer: int, in_channels: int, hidden: int, kernel: int) -> nn.Module:
        """The representation cell of ``layer`` (TAAConvLSTM overrides the top one)."""
        return ConvLSTMCell(in_channels, hidden, kernel, gate=self.config.gate_activation)

    def forward(self, past: torch.Tensor, horizon: int, future: torch.Tensor | None = None,
                true_mask: torch.Tensor | None = None) -> dict:
        """:param past: <B, P, H, W> probabilities. :param horizon: F frames to predict.
        :return: ``logits`` <B, F, H, W>; ``layer0_error`` <B, F, 2, H, W> the layer-0 error
        units of the extrapolation steps. (``future``/``true_mask`` are unused: PredNet trains
        in extrapolation mode.)"""
        b, p, h, w = past.shape
        self.check_grid(h, w)
        a_ch = self.config.stack_sizes
        sizes = [(h >> l, w >> l) for l in range(self.layers)]
        states = [cell.initial_state(b, *sizes[l], past) for l, cell in enumerate(self.cells)]
        errors = [past.new_zeros(b, 2 * a_ch[l], *sizes[l]) for l in range(self.layers)]
        out, layer0_errors, previous = [], [], None
        for t in range(p + horizon):
            # top-down: representations
            reps: list[torch.Tensor | None] = [None] * self.layers
            for l in reversed(range(self.layers)):
                inp = errors[l]
                if l < self.layers - 1:
                    inp = torch.cat([inp, F.interpolate(reps[l + 1], scale_factor=2.0,
                                                        mode="nearest")], 1)
                reps[l], states[l] = self.cells[l](inp, states[l])
            # bottom-up: predictions, errors, targets
            logits0 = self.ahat[0](reps[0])                       # <B, 1, H, W>
            prediction = torch.sigmoid(logits0)
            if t >= p:
                out.append(logits0[:, 0])
            # extrapolation: the previous step's prediction stands in for the unseen frame
            target = past[:, t:t + 1] if t < p else previous
            previous = prediction
            for l in range(self.layers):
                pred_l = prediction if l == 0 else F.relu(self.ahat[l](reps[l]))
                errors[l] = torch.cat([F.relu(target - pred_l), F.relu(pred_l - target)], 1)
                if l < self.layers - 1:
                    target = F.max_pool2d(F.relu(self.a_conv[l](errors[l])), 2)
            if t >= p:
                layer0_errors.append(errors[0])
        return {"logits": torch.stack(out, 1), "layer0_error": torch.stack(layer0_errors, 1)}
