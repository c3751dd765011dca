"""LOPR training data: store frames for the autoencoders, latent windows for the predictor,
and a few decoded val windows to score IS on during predictor training.

Every dataset builds whole batches itself (``ds[[i, j, ...]]``, see
``ogmbench.models.training.window_batch_loader``); inputs are made by ``lopr.preprocess``.
"""
from __future__ import annotations

import numpy as np
import torch

from ogmbench.data.store import OgmStore
from ogmbench.models.frames import frames_into_last_past
from ogmbench.models.training import TrainingError, window_batch_loader
from ogmbench.models.windows import WindowConfig, window_starts
from lopr.preprocess import as_images, encode_means


def loader(dataset, batch_size: int, shuffle: bool, seed: int = 0, num_samples: int = 10**8):
    """Whole batches built by the dataset (see ogmbench.models.training.window_batch_loader)."""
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
    """P + F windows of latents (gap-free, like ogmbench.models.windows), normalised by ``stats``.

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

    def truth(self, store: OgmStore, picks) -> np.ndarray:
        """<float32: n, F, H, W> probabilities of the future frames of windows ``picks``."""
        p, f = self.past, self.future
        return np.stack([np.asarray(store.scene(s).ogm[st + p:st + p + f])
                         for s, st in (self.index[i] for i in picks)]).astype(np.float32) / 255.0


class LastPastFrameWindows(LatentWindows):
    """Latent windows whose P + F OGM frames are each resampled into the window's last past
    ego frame (by the true poses; ``LoprConfig.frame = "last_past"``), then encoded. In that
    frame the static world stands still; what moves is the agents and what the ego sees.
    Camera and map stay the past frames' own latents (conditioning).

    :param store: the store of ``latents``' scenes (frames and ego poses).
    :param vae: the OGM autoencoder.
    :param latents: ``lopr.latents.load_latents`` of the scenes (timestamps, conditioning).
    :param fill: ``ogmbench.models.ego_motion.FILLS``: the cells a frame did not see.
    :param stride: keep every ``stride``-th window (each window costs P + F encodes).
    """

    def __init__(self, store: OgmStore, vae, latents: dict, past: int, future: int,
                 modalities, stats: dict, fill: str, stride: int = 1, batch: int = 256):
        super().__init__(latents, past, future, modalities, stats)
        self.store, self.fill = store, fill
        self.index = self.index[::max(1, stride)]
        self._scene = (None, None, None)  # (name, ogm, ego_pose) of the scene last read
        self._held: dict = {}             # every scene's (ogm, ego_pose), see with_truth()
        self.truth_in_batches = False
        n = past + future
        per = max(1, batch // n)  # windows per encoder call
        encoded = []
        for i in range(0, len(self.index), per):
            x = np.concatenate([self._resampled(s, st, 0, n) for s, st in self.index[i:i + per]])
            with torch.no_grad():
                means = encode_means(vae, "ogm", x, batch)[:, 0].numpy()  # (windows * n, c, h, w)
            encoded.append(means.reshape(-1, n, *means.shape[1:]))
        self.ogm = np.concatenate(encoded).astype(np.float32)         # (N, P+F, c, h, w)

    def with_truth(self) -> "LastPastFrameWindows":
        """Also put each window's true future frames and the cells they see into its batches
        ("truth", "seen": see :meth:`truth`, :meth:`seen`). Every scene's frames are then held
        in memory, since a shuffled batch reads a new scene for almost every window."""
        self._held = {s: self._scene_arrays(s) for s in dict.fromkeys(s for s, _ in self.index)}
        self.truth_in_batches = True
        return self

    def _scene_arrays(self, scene: str) -> tuple[np.ndarray, np.ndarray]:
        """(ogm <uint8: T, H, W>, ego_pose <float64: T, 4, 4>) of ``scene``, read once for its
        run of windows (the index is ordered by scene)."""
        if scene in self._held:
            return self._held[scene]
        if self._scene[0] != scene:
            sc = self.store.scene(scene)
            self._scene = (scene, np.asarray(sc.ogm[:]), np.asarray(sc.ego_pose[:]))
        return self._scene[1], self._scene[2]

    def _in_last_past_frame(self, scene: str, start: int, first: int, last: int
                            ) -> tuple[np.ndarray, np.ndarray]:
        """Frames ``start + first .. start + last - 1`` of a window in its last past frame by
        their true poses, and the cells each sees (``ogmbench.models.frames
        .frames_into_last_past``): (<float32: n, H, W>, <bool: n, H, W>)."""
        ogm, pose = self._scene_arrays(scene)
        frames = ogm[start + first:start + last].astype(np.float32) / 255.0
        return frames_into_last_past(frames, pose[start + first:start + last],
                                     pose[start + self.past - 1], self.store.grid, self.fill)

    def _resampled(self, scene: str, start: int, first: int, last: int) -> np.ndarray:
        """Frames ``start + first .. start + last - 1`` of a window in its last past frame,
        <float32: n, H, W>."""
        return self._in_last_past_frame(scene, start, first, last)[0]

    def _seen_mask(self, scene: str, start: int, first: int, last: int) -> np.ndarray:
        """<bool: n, H, W>: the cells of the last past frame that each of those frames sees
        (all four interpolation neighbours inside the frame's grid)."""
        return self._in_last_past_frame(scene, start, first, last)[1]

    def __getitem__(self, idx):
        p = self.past
        picks = np.asarray(idx).reshape(-1)
        wins = [self.index[i] for i in picks]
        past = {m: self._norm(m, np.stack([self.latents[s][m][st:st + p] for s, st in wins]))
                for m in self.modalities if m != "ogm"}
        past["ogm"] = self._norm("ogm", self.ogm[picks, :p])
        out = {"past": past, "future": self._norm("ogm", self.ogm[picks, p:])}
        if self.truth_in_batches:
            out["truth"] = torch.from_numpy(self.truth(self.store, picks))
            out["seen"] = torch.from_numpy(self.seen(picks))
        return out

    def truth(self, store: OgmStore, picks) -> np.ndarray:
        """The future frames of windows ``picks`` in their last past frames,
        <float32: n, F, H, W>."""
        p, f = self.past, self.future
        return np.stack([self._resampled(s, st, p, p + f) for s, st in
                         (self.index[i] for i in picks)])

    def seen(self, picks) -> np.ndarray:
        """<bool: n, F, H, W>: the cells of each window's last past frame that its future
        frame t sees (the rest of a resampled frame is ``fill``)."""
        p, f = self.past, self.future
        return np.stack([self._seen_mask(s, st, p, p + f) for s, st in
                         (self.index[i] for i in picks)])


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
    "truth": <float32: n, F, H, W> probabilities, and for LastPastFrameWindows "seen"
    <bool: n, F, H, W>}; None when count is 0."""
    if count <= 0:
        return None
    picks = np.linspace(0, len(windows) - 1, min(count, len(windows))).round().astype(int)
    batch = windows[picks]
    batch["truth"] = torch.from_numpy(windows.truth(store, picks))
    if isinstance(windows, LastPastFrameWindows):
        batch["seen"] = torch.from_numpy(windows.seen(picks))
    return batch
