"""Representation learning models: a ResNet-style VAE per modality and a multi-scale patch
discriminator (paper section 3.1, appendix "Representation Learning Hyperparameters").

The VAE has the topology of the authors' autoencoder (code/configs/autoencoder/
autoencoder_4x4x64.yaml: per level ``blocks`` residual blocks, attention at the
``attn_resolutions``, a stride-2 3x3 conv down; a middle of residual-attention-residual; the
decoder mirrors it with ``blocks + 1`` blocks per level and nearest-neighbour upsampling).
Shapes for the OGM: 1 x 128 x 128 -> 64 x 4 x 4; one camera image 3 x S x S and one map layer
1 x S x S -> 16 x 4 x 4. Losses live in ``lopr.losses`` and ``lopr.modules``.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from lopr.config import AutoencoderConfig


def _groups(c: int) -> int:
    return next(g for g in (8, 4, 2, 1) if c % g == 0)


class ResBlock(nn.Module):
    """GroupNorm-SiLU-conv3 twice plus a (1x1 when channels change) skip."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.norm1 = nn.GroupNorm(_groups(c_in), c_in)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.norm2 = nn.GroupNorm(_groups(c_out), c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x):  # (B, c_in, h, w) -> (B, c_out, h, w)
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return self.skip(x) + h


class AttnBlock(nn.Module):
    """Single-head self-attention over the h*w positions of a feature map, with a residual
    (the authors' autoencoder has these at 16 x 16 and 8 x 8 and in the middle)."""

    def __init__(self, c: int):
        super().__init__()
        self.norm = nn.GroupNorm(_groups(c), c)
        self.qkv = nn.Conv2d(c, 3 * c, 1)
        self.proj = nn.Conv2d(c, c, 1)

    def forward(self, x):  # (B, c, h, w) -> (B, c, h, w)
        b, c, h, w = x.shape
        q, k, v = self.qkv(self.norm(x)).flatten(2).transpose(1, 2).chunk(3, dim=-1)
        out = F.scaled_dot_product_attention(q, k, v)           # (B, h*w, c)
        return x + self.proj(out.transpose(1, 2).reshape(b, c, h, w))


def _widths(cfg: AutoencoderConfig) -> list[int]:
    """Channels at each of the num_down + 1 resolution levels, full resolution first."""
    return [cfg.base_channels * m for m in cfg.channel_mults]


def _level(cfg: AutoencoderConfig, c_in: int, c_out: int, res: int, n: int) -> list[nn.Module]:
    """n residual blocks (c_in -> c_out), each followed by attention at attn_resolutions."""
    layers, c = [], c_in
    for _ in range(n):
        layers.append(ResBlock(c, c_out))
        if res in cfg.attn_resolutions:
            layers.append(AttnBlock(c_out))
        c = c_out
    return layers


def _middle(cfg: AutoencoderConfig, c: int) -> list[nn.Module]:
    return [ResBlock(c, c), *([AttnBlock(c)] if cfg.mid_attention else []), ResBlock(c, c)]


class Encoder(nn.Module):
    """x (B, C_in, S, S) -> mean, logvar (B, c, s, s), S = s * 2**num_down."""

    def __init__(self, cfg: AutoencoderConfig):
        super().__init__()
        w = _widths(cfg)
        self.patch = cfg.patch
        self.conv_in = nn.Conv2d(cfg.in_channels * cfg.patch ** 2, w[0], 3, padding=1)
        layers, c, res = [], w[0], cfg.input_size // cfg.patch
        for i in range(cfg.num_down + 1):
            n = cfg.blocks if (i or cfg.full_res_blocks) else 0
            layers += _level(cfg, c, w[i], res, n)
            c = w[i] if n else c
            if i < cfg.num_down:
                layers.append(nn.Conv2d(c, c, 3, stride=2, padding=1))       # /2
                res //= 2
        layers += _middle(cfg, c)
        self.body = nn.Sequential(*layers)
        self.norm_out = nn.GroupNorm(_groups(c), c)
        self.conv_out = nn.Conv2d(c, 2 * cfg.latent_channels, 3, padding=1)

    def forward(self, x):
        if self.patch > 1:                                  # (B, C_in * p * p, S/p, S/p)
            x = F.pixel_unshuffle(x, self.patch)
        h = self.body(self.conv_in(x))                      # (B, w[-1], s, s)
        mean, logvar = self.conv_out(F.silu(self.norm_out(h))).chunk(2, dim=1)
        return mean, logvar.clamp(-30.0, 20.0)              # (B, c, s, s) each


class Decoder(nn.Module):
    """z (B, c, s, s) -> logits (B, C_in, S, S); sigmoid gives probabilities / pixels."""

    def __init__(self, cfg: AutoencoderConfig):
        super().__init__()
        w = _widths(cfg)
        c, res = w[-1], cfg.latent_size
        self.conv_in = nn.Conv2d(cfg.latent_channels, c, 3, padding=1)
        layers = _middle(cfg, c)
        for i in reversed(range(cfg.num_down + 1)):
            n = cfg.blocks + 1 if (i or cfg.full_res_blocks) else 0
            layers += _level(cfg, c, w[i], res, n)
            c = w[i] if n else c
            if i > 0:
                layers += [nn.Upsample(scale_factor=2, mode="nearest"),
                           nn.Conv2d(c, c, 3, padding=1)]                    # x2
                res *= 2
        self.body = nn.Sequential(*layers)
        self.norm_out = nn.GroupNorm(_groups(c), c)
        self.patch = cfg.patch
        self.conv_out = nn.Conv2d(c, cfg.in_channels * cfg.patch ** 2, 3, padding=1)

    def forward(self, z):
        out = self.conv_out(F.silu(self.norm_out(self.body(self.conv_in(z)))))
        return F.pixel_shuffle(out, self.patch) if self.patch > 1 else out


class VAE(nn.Module):
    """Encoder + decoder of one modality. Inputs and outputs are in [0, 1] (probabilities or
    pixels / 255); the networks see them mapped to [-1, 1]."""

    def __init__(self, cfg: AutoencoderConfig = AutoencoderConfig()):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)

    def encode(self, x):
        """x (B, C_in, H, W) in [0, 1] -> mean, logvar (B, c, 4, 4)."""
        return self.encoder(2.0 * x - 1.0)

    def decode_logits(self, z):
        """z (B, c, 4, 4) -> logits (B, C_in, H, W)."""
        return self.decoder(z)

    def decode(self, z):
        """z (B, c, 4, 4) -> (B, C_in, H, W) in [0, 1]."""
        return torch.sigmoid(self.decoder(z))

    def forward(self, x, sample: bool = True):
        """x -> (logits of the reconstruction, mean, logvar); z drawn from q(z|x) if sample."""
        mean, logvar = self.encode(x)
        z = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar) if sample else mean
        return self.decode_logits(z), mean, logvar


class PatchDiscriminator(nn.Module):
    """PatchGAN: stride-2 conv layers, one logit per patch; returns every layer's features."""

    def __init__(self, in_channels: int, channels: int, layers: int):
        super().__init__()
        blocks, c = [], in_channels
        for i in range(layers):
            c_out = channels * 2 ** i
            blocks.append(nn.Sequential(nn.Conv2d(c, c_out, 4, stride=2, padding=1),
                                        nn.LeakyReLU(0.2)))
            c = c_out
        self.blocks = nn.ModuleList(blocks)
        self.head = nn.Conv2d(c, 1, 3, padding=1)

    def forward(self, x):  # (B, C, h, w) -> (logits (B, 1, h/2^L, w/2^L), [features])
        feats = []
        for block in self.blocks:
            x = block(x)
            feats.append(x)
        return self.head(x), feats


class MultiScaleDiscriminator(nn.Module):
    """Patch discriminators on the input at full, 1/2, 1/4 ... resolution (pix2pixHD-style)."""

    def __init__(self, cfg: AutoencoderConfig = AutoencoderConfig()):
        super().__init__()
        self.discs = nn.ModuleList(PatchDiscriminator(cfg.in_channels, cfg.disc_channels,
                                                      cfg.disc_layers)
                                   for _ in range(cfg.disc_scales))

    def forward(self, x):
        """x (B, C, H, W) in [0, 1] -> list over scales of (logits, features)."""
        x = 2.0 * x - 1.0
        out = []
        for i, disc in enumerate(self.discs):
            out.append(disc(x if i == 0 else F.avg_pool2d(x, 2 ** i)))
        return out
