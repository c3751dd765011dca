"""SimVP v2 (Tan, Gao, Li & Li 2022): spatial encoder, gSTA translator, spatial decoder.

Encoder: ``n_s`` ConvSC layers (conv, GroupNorm(2), SiLU), every second one with stride 2.
Translator: the T encoded frames stacked on channels, <B, T*hid_s, h, w>, through ``n_t`` gated
spatiotemporal attention (gSTA) blocks: BatchNorm, 1x1 conv, GELU, large-kernel attention (a
depthwise 5x5, a depthwise dilated 7x7 with dilation 3 = a 21-wide field, a 1x1 to 2C channels
split into value and sigmoid gate), 1x1 conv, layer scale; then BatchNorm and an MLP with a
depthwise 3x3 between its two 1x1 convs, layer scale. The first block maps T*hid_s -> hid_t and
the last hid_t -> T*hid_s (1x1 reductions). Decoder: ConvSC layers mirrored (PixelShuffle
upsampling), a skip from the first encoder layer, a 1x1 readout.

One pass maps ``chunk`` = P frames to the next P frames; longer horizons iterate on the last P
predicted frames (probabilities), then cut to the horizon.

Shapes (paper size, P = 5, 128x128): encoder <B*5, 64, 32, 32>; translator <B, 320, 32, 32>
(hidden 512); decoder <B*5, 1, 128, 128>.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from baselines.layers import GridForecaster
from ogmbench.grid import GridSpec


class ConvSC(nn.Module):
    """Conv (stride 2 / PixelShuffle x2 / plain) + GroupNorm(2) + SiLU."""

    def __init__(self, c_in: int, c_out: int, kernel: int, mode: str = "same"):
        super().__init__()
        if mode == "up":
            self.conv = nn.Sequential(nn.Conv2d(c_in, 4 * c_out, kernel, padding=kernel // 2),
                                      nn.PixelShuffle(2))
        else:
            self.conv = nn.Conv2d(c_in, c_out, kernel, stride=2 if mode == "down" else 1,
                                  padding=kernel // 2)
        self.norm = nn.GroupNorm(2, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.silu(self.norm(self.conv(x)))


class LargeKernelAttention(nn.Module):
    """Gated large-kernel attention: dw 5x5 -> dw 7x7 dilation 3 -> 1x1 (2C) -> value * sigmoid(gate)."""

    def __init__(self, dim: int, kernel: int = 21, dilation: int = 3):
        super().__init__()
        k0 = 2 * dilation - 1                                    # 5
        ks = kernel // dilation + ((kernel // dilation) % 2 - 1)  # 7
        self.conv0 = nn.Conv2d(dim, dim, k0, padding=k0 // 2, groups=dim)
        self.conv_spatial = nn.Conv2d(dim, dim, ks, padding=dilation * (ks - 1) // 2,
                                      groups=dim, dilation=dilation)
        self.conv1 = nn.Conv2d(dim, 2 * dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        value, gate = torch.chunk(self.conv1(self.conv_spatial(self.conv0(x))), 2, dim=1)
        return torch.sigmoid(gate) * value


class GSTABlock(nn.Module):
    """One gated spatiotemporal attention block (+ 1x1 reduction when dim_out != dim_in)."""

    def __init__(self, dim: int, dim_out: int, kernel: int, mlp_ratio: float, drop_path: float):
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm1 = nn.BatchNorm2d(dim)
        self.proj_1 = nn.Conv2d(dim, dim, 1)
        self.lka = LargeKernelAttention(dim, kernel)
        self.proj_2 = nn.Conv2d(dim, dim, 1)
        self.norm2 = nn.BatchNorm2d(dim)
        self.fc1 = nn.Conv2d(dim, hidden, 1)
        self.dwconv = nn.Conv2d(hidden, hidden, 3, padding=1, groups=hidden)
        self.fc2 = nn.Conv2d(hidden, dim, 1)
        self.scale_1 = nn.Parameter(1e-2 * torch.ones(dim))
        self.scale_2 = nn.Parameter(1e-2 * torch.ones(dim))
        self.drop_path = drop_path
        self.reduction = nn.Conv2d(dim, dim_out, 1) if dim_out != dim else nn.Identity()

    def _drop(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.drop_path == 0.0:
            return x
        keep = torch.rand(x.shape[0], 1, 1, 1, device=x.device) >= self.drop_path
        return x * keep / (1 - self.drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.norm1(x)
        y = self.proj_2(self.lka(F.gelu(self.proj_1(y)))) + y      # attention branch (+ shortcut)
        x = x + self._drop(self.scale_1.view(1, -1, 1, 1) * y)
        y = self.fc2(F.gelu(self.dwconv(self.fc1(self.norm2(x)))))
        x = x + self._drop(self.scale_2.view(1, -1, 1, 1) * y)
        return self.reduction(x)


# Frames per pass when ``chunk`` is None: the benchmark's P (the architecture config holds no
# training fields, so the window length is not read from there).
PAST_FRAMES = 5


class SimVP(GridForecaster):
    """SimVP v2 with the gSTA translator (keywords: ``baselines.configs.SimVPConfig``)."""

    name = "simvp"

    def __init__(self, grid: GridSpec | None = None, **config):
        super().__init__(grid, **config)
        cfg = self.config
        if cfg.n_s < 2 or cfg.n_s % 2 or cfg.n_t < 2:
            raise TypeError("simvp: n_s must be even and >= 2, n_t >= 2")
        self.t = cfg.chunk or PAST_FRAMES
        k, hs, ht = cfg.spatio_kernel, cfg.hid_s, cfg.hid_t
        modes = ["same", "down"] * (cfg.n_s // 2)
        self.enc = nn.ModuleList(ConvSC(1 if i == 0 else hs, hs, k, m) for i, m in enumerate(modes))
        self.dec = nn.ModuleList(ConvSC(hs, hs, k, "up" if m == "down" else "same")
                                 for m in reversed(modes))
        self.readout = nn.Conv2d(hs, 1, 1)
        c_in = self.t * hs
        dims = [c_in] + [ht] * (cfg.n_t - 1) + [c_in]
        rates = torch.linspace(0.0, cfg.drop_path, cfg.n_t).tolist()   # stochastic depth
        self.translator = nn.Sequential(*(GSTABlock(dims[i], dims[i + 1], cfg.lka_kernel,
                                                    cfg.mlp_ratio, rates[i])
                                          for i in range(cfg.n_t)))

    @property
    def size_multiple(self) -> int:
        return 2 ** (self.config.n_s // 2)

    def step(self, frames: torch.Tensor) -> torch.Tensor:
        """One pass. :param frames: <B, T, H, W> probabilities. :return: <B, T, H, W> logits of
        the next T frames."""
        b, t, h, w = frames.shape
        x = frames.reshape(b * t, 1, h, w)
        skip = None
        for i, layer in enumerate(self.enc):
            x = layer(x)
            if i == 0:
                skip = x                                            # <B*T, hid_s, H, W>
        _, c, hh, ww = x.shape
        z = self.translator(x.reshape(b, t * c, hh, ww)).reshape(b * t, c, hh, ww)
        for layer in self.dec[:-1]:
            z = layer(z)
        z = self.dec[-1](z + skip)
        return self.readout(z).reshape(b, t, h, w)

    def forward(self, past: torch.Tensor, horizon: int, future: torch.Tensor | None = None,
                true_mask: torch.Tensor | None = None) -> dict:
        """:param past: <B, P, H, W> probabilities. :return: ``logits`` <B, horizon, H, W>."""
        b, p, h, w = past.shape
        self.check_grid(h, w)
        if p < self.t:
            raise ValueError(f"simvp: needs {self.t} past frames, got {p}")
        frames, out, made = past[:, -self.t:], [], 0
        while made < horizon:
            logits = self.step(frames)
            out.append(logits)
            made += self.t
            frames = torch.sigmoid(logits)
        return {"logits": torch.cat(out, 1)[:, :horizon]}
