"""LOPR training data: store frames for the autoencoders, latent windows for the predictor,
and a few decoded val windows to score IS on during predictor training.

Every dataset builds whole batches itself (``ds[[i, j, ...]]``, see
``ogmbench.training.window_batch_loader``); inputs are made by ``lopr.preprocess``.
"""
from __future__ import annotations

import numpy as np
import torch

from lopr.preprocess import as_images
from ogmbench.store import OgmStore
from ogmbench.training import TrainingError, window_batch_loader
from ogmbench.windows import WindowConfig, window_starts


def loader(dataset, batch_size: int, shuffle: bool, seed: int = 0, num_samples: int = 10**8):
    """Whole batches built by the dataset (see ogmbench.training.window_batch_loader)."""
    return window_batch_loader(dataset, batch_size, shuffle=shuffle, seed=seed,
                               num_samples=num_samples)


class FrameData(torch.utils.data.Dataset):
    """Every frame of a split's scenes, held in memory as uint8, as autoencoder inputs.

    ``ds[[i, j, ...]]`` -> {m: <float32: B, C_m, S_m, S_m>} in [0, 1] at each autoencoder's
    input size ``sizes[m]``. Camera and map frames hold several images (cameras, map layers);
    each row gives one of them, drawn with the dataset's own seeded generator, so a batch has
    one image per modality per frame.
    """

    def __init__(self, store: OgmStore, split: str, modalities, sizes: dict[str, int],
                 max_frames: int | None = None, seed: int = 0):
        names = store.scene_names(split)
        if not names:
            raise TrainingError(f"{store.path}: no complete scene of split {split!r}")
        self.modalities = [m for m in modalities
                           if all(getattr(store.scene(s), m) is not None for s in names)]
        self.sizes = sizes
        self.data = {m: np.concatenate([np.asarray(getattr(store.scene(s), m)[:]) for s in names])
                     for m in self.modalities}
        n = len(self.data["ogm"])
        self.index = (np.linspace(0, n - 1, max_frames).round().astype(int)
                      if max_frames and max_frames < n else np.arange(n))
        self.rng = np.random.default_rng(seed)

    def __len__(self):
        return len(self.index)

    def __getitem__(self, idx):
        rows = self.index[np.asarray(idx).reshape(-1)]
        out = {}
        for m in self.modalities:
            frames = self.data[m][rows]                               # (B, [items,] ...)
            if m != "ogm":                                            # one item per row
                frames = frames[np.arange(len(rows)), self.rng.integers(0, frames.shape[1],
                                                                        len(rows))][:, None]
            out[m] = as_images(m, frames, self.sizes[m])[:, 0]        # (B, C, S, S)
        return out


class LatentWindows(torch.utils.data.Dataset):
    """P + F windows of latents (gap-free, like ogmbench.windows), normalised by ``stats``.

    ``ds[[i, ...]]`` -> {"past": {"ogm": (B, P, c, 4, 4), camera/map: (B, P, items, c, 4, 4)},
    "future": (B, F, c, 4, 4)}; camera and map are past frames only.
    """

    def __init__(self, latents: dict, past: int, future: int, modalities, stats: dict):
        wcfg = WindowConfig(past=past, future=future)
        self.latents, self.past, self.future = latents, past, future
        self.modalities, self.stats = list(modalities), stats
        self.index = [(s, int(st)) for s, lat in sorted(latents.items())
                      for st in window_starts(lat["timestamp_us"], wcfg)]
        if not self.index:
            raise TrainingError(f"no window of {past}+{future} frames in the latents")

    def __len__(self):
        return len(self.index)

    def _norm(self, m, x):
        shift, scale = self.stats[m]
        return torch.from_numpy((x - shift[:, None, None]) / scale[:, None, None]).float()

    def __getitem__(self, idx):
        p, f = self.past, self.future
        wins = [self.index[i] for i in np.asarray(idx).reshape(-1)]
        past = {m: self._norm(m, np.stack([self.latents[s][m][st:st + p] for s, st in wins]))
                for m in self.modalities}
        fut = self._norm("ogm", np.stack([self.latents[s]["ogm"][st + p:st + p + f]
                                          for s, st in wins]))
        return {"past": past, "future": fut}


def latent_stats(latents: dict, modalities) -> dict:
    """Per-channel (mean, std) of the training latents, <np.float32: c> each (the channel axis
    is third from last: (N, [items,] c, 4, 4))."""
    out = {}
    for m in modalities:
        x = np.concatenate([lat[m] for lat in latents.values()])
        x = np.moveaxis(x, -3, 0).reshape(x.shape[-3], -1)              # (c, everything else)
        out[m] = (x.mean(axis=1).astype(np.float32), (x.std(axis=1) + 1e-4).astype(np.float32))
    return out


def val_probe(windows: LatentWindows, store: OgmStore, count: int) -> dict | None:
    """``count`` val windows spread evenly over ``windows``, with their ground-truth future
    OGMs for decoded IS: {"past": {m: ...}, "future": (n, F, c, 4, 4),
    "truth": <float32: n, F, H, W> probabilities}; None when count is 0."""
    if count <= 0:
        return None
    picks = np.linspace(0, len(windows) - 1, min(count, len(windows))).round().astype(int)
    batch = windows[picks]
    p, f = windows.past, windows.future
    truth = np.stack([np.asarray(store.scene(s).ogm[st + p:st + p + f])
                      for s, st in (windows.index[i] for i in picks)])
    batch["truth"] = torch.from_numpy(truth.astype(np.float32) / np.float32(255.0))
    return batch
