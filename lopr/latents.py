"""Latent dataset: a store's frames encoded once into VAE posterior means.

Written beside the store as ``<store>.lopr-latents/<autoencoder sha256[:16]>/`` (a Zarr group
per scene with ``ogm`` <float32: T, 64, 4, 4> and, when encoded, ``camera`` / ``map``
<float32: T, 16, 4, 4>, plus ``timestamp_us``), so predictor training never re-runs the encoder
and a new autoencoder never reuses stale latents. A scene is marked complete last.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import zarr

from ogmbench.store import OgmStore


def latents_path(store_path: str | Path, ae_sha256: str) -> Path:
    store_path = Path(store_path).resolve()
    return store_path.parent / f"{store_path.name}.lopr-latents" / ae_sha256[:16]


def _frames_to_input(m: str, frames: np.ndarray, size: int) -> torch.Tensor:
    if m == "ogm":
        x = torch.from_numpy(frames).float()[:, None] / 255.0     # (n, 1, H, W)
    elif m == "camera":
        x = torch.from_numpy(frames[:, 0]).float() / 255.0         # first camera (n, 3, H, W)
    else:
        x = torch.from_numpy(frames).float() / 255.0               # (n, L, H, W)
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="area")
    return x


@torch.no_grad()
def encode_store(store: OgmStore | str | Path, autoencoders: dict, ae_sha256: str,
                 batch: int = 64, log=print) -> Path:
    """Encode every complete scene of ``store`` (all splits) with ``autoencoders``
    ({modality: VAE}); scenes already encoded are kept. :return: the latents' root."""
    store = store if isinstance(store, OgmStore) else OgmStore.open(store)
    root = latents_path(store.path, ae_sha256)
    group = zarr.open_group(str(root), mode="a")
    for name in store.scene_names(None):
        if name in group and group[name].attrs.get("complete"):
            continue
        scene = store.scene(name)
        out = {"timestamp_us": np.asarray(scene.timestamp_us[:])}
        for m, vae in autoencoders.items():
            arr = getattr(scene, m)
            if arr is None:
                continue
            data = np.asarray(arr[:])
            size = 4 * 2 ** vae.cfg.num_down
            means = [vae.encode(_frames_to_input(m, data[i:i + batch], size))[0]
                     for i in range(0, len(data), batch)]
            out[m] = torch.cat(means).numpy().astype(np.float32)
        g = group.require_group(name)
        g.attrs.update({"complete": False, "split": str(scene.split)})
        for key, value in out.items():
            g.create_array(key, shape=value.shape, dtype=value.dtype, overwrite=True)[...] = value
        g.attrs.update({"complete": True})
        log(f"latents: {name} ({len(out['timestamp_us'])} frames) -> {root}")
    return root


def load_latents(root: str | Path, scenes: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """{scene: {"ogm": (T, 64, 4, 4), "camera"?, "map"?, "timestamp_us": (T,)}} in memory."""
    group = zarr.open_group(str(root), mode="r")
    return {s: {k: np.asarray(group[s][k][:]) for k in group[s].array_keys()} for s in scenes}
