"""Latent dataset: a store's frames encoded once into VAE posterior means.

Written beside the store as ``<store>.lopr-latents/<autoencoder sha256[:16]>/`` (a Zarr group
per scene with ``ogm`` <float32: T, 64, 4, 4> and, when encoded, ``camera``
<float32: T, n_cam, 16, 4, 4> (every camera) and ``map`` <float32: T, n_layers, 16, 4, 4> (one
latent per layer), plus ``timestamp_us``; inputs made by ``lopr.preprocess``), so predictor training never re-runs the encoder
and a new autoencoder never reuses stale latents. A scene is marked complete last.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import zarr

from ogmbench.data.store import OgmStore
from lopr.preprocess import encode_means


def latents_path(store_path: str | Path, ae_sha256: str) -> Path:
    store_path = Path(store_path).resolve()
    return store_path.parent / f"{store_path.name}.lopr-latents" / ae_sha256[:16]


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
            means = torch.cat([encode_means(vae, m, data[i:i + batch], batch)
                               for i in range(0, len(data), batch)]).numpy().astype(np.float32)
            out[m] = means[:, 0] if m == "ogm" else means       # (T, [items,] c, 4, 4)
        g = group.require_group(name)
        g.attrs.update({"complete": False, "split": str(scene.split)})
        for key, value in out.items():
            g.create_array(key, shape=value.shape, dtype=value.dtype, overwrite=True)[...] = value
        g.attrs.update({"complete": True})
        log(f"latents: {name} ({len(out['timestamp_us'])} frames) -> {root}")
    return root


def load_latents(root: str | Path, scenes: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """{scene: {"ogm": (T, c, 4, 4), "camera"?: (T, n_cam, c, 4, 4), "map"?: (T, L, c, 4, 4),
    "timestamp_us": (T,)}} in memory."""
    group = zarr.open_group(str(root), mode="r")
    return {s: {k: np.asarray(group[s][k][:]) for k in group[s].array_keys()} for s in scenes}
