"""The one place that turns stored frames into LOPR autoencoder inputs, used by autoencoder
training, the latent cache and the forecaster, so that training and inference see the same.

Per modality, frames of N time steps become N x items images in [0, 1] at the autoencoder's
input size (area resize, only when the size differs):

- ``ogm``    <uint8 or float32: N, H, W> (uint8 is the store's ``round(255 p)``; float32 is a
  probability, as the evaluator's windows give it) -> <float32: N, 1, 1, S, S>;
- ``camera`` <uint8: N, n_cam, 3, H, W> -> <float32: N, n_cam, 3, S, S>: every camera the
  store holds, each its own image (the authors encode each camera on its own);
- ``map``    <uint8: N, n_layers, H, W> -> <float32: N, n_layers, 1, S, S>: one image per map
  layer (the authors keep a latent per layer: drivable area, ped crossing, stop line).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

MODALITIES = ("ogm", "camera", "map")


def as_images(modality: str, frames, size: int) -> torch.Tensor:
    """Stored frames -> <float32: N, items, C, size, size> in [0, 1] (see the module doc)."""
    x = torch.as_tensor(np.asarray(frames)) if not torch.is_tensor(frames) else frames
    scale = 255.0 if x.dtype == torch.uint8 else 1.0
    x = x.to(torch.float32) / scale
    if modality == "ogm":
        x = x[:, None, None]                     # (N, 1, 1, H, W)
    elif modality == "map":
        x = x[:, :, None]                        # (N, L, 1, H, W)
    elif modality != "camera":
        raise ValueError(f"unknown LOPR modality {modality!r}; known: {MODALITIES}")
    n, items = x.shape[:2]
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x.flatten(0, 1), size=(size, size), mode="area")
        x = x.reshape(n, items, *x.shape[1:])
    return x


def encode_means(vae, modality: str, frames, batch: int = 256) -> torch.Tensor:
    """Posterior means of stored frames: <float32: N, items, c, h, w> (ogm: items = 1)."""
    x = as_images(modality, frames, vae.cfg.input_size)
    n, items = x.shape[:2]
    flat = x.flatten(0, 1)
    means = torch.cat([vae.encode(flat[i:i + batch])[0] for i in range(0, len(flat), batch)])
    return means.reshape(n, items, *means.shape[1:])
