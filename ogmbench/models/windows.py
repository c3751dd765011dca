"""Windows of P past + F future frames over a store, as a torch ``Dataset``.

A window lies inside one scene and inside one gap-free run of frames: every step between two of
its consecutive frames is 100 ms within ``WindowConfig.gap_tolerance_us`` (10 Hz, see
``docs/evaluation.md``).
Windows are ordered by scene name, then by start frame, so index ``i`` means the same window on
every run and machine.

Each item is a dict with two separate parts (``ds[i]``; ``ds[[i, j, ...]]`` gives the same dict
with a leading batch axis, see ``WindowDataset.__getitem__``)::

    {"past":   {"ogm": <np.float32: P, H, W>, "timestamp_us": <np.int64: P>,
                "camera": <np.uint8: P, n_cam, 3, H, W>   (only when asked),
                "map":    <np.uint8: P, n_layers, H, W>   (only when asked),
                "ego_pose": <np.float32: P, 3>          (only when asked),
                "past_boxes": <np.float32: P, N, 5>, "past_box_instance": <np.int64: P, N>
                                                        (only when asked)},
     "future": {"ogm": <np.float32: F, H, W>, "timestamp_us": <np.int64: F>},
     "scene": str, "start": int, "index": int}

``past`` is read from frames ``start .. start+P-1`` only and is the only thing a model may see;
camera, map and ego pose are read for past frames only (the published LOPR loader leaked future
map and camera frames; here no code path reads them). ``future`` is the ground truth.

Ground-truth boxes (stores of format 2 built from a source with boxes) of the future frames are
never part of an item or a batch: the evaluator asks for them with
:meth:`WindowDataset.future_boxes`, after the model has predicted, to score the agent metrics.
A model that declares the ``past_boxes`` input (a perception oracle: what a tracker would give
at the last past frame) gets the boxes of the PAST frames only: ``past_boxes`` columns x, y,
length, width, yaw, in the last past ego frame (as ``ego_pose``), padded with NaN rows to the
batch's largest count N, and ``past_box_instance`` the box's instance index in its scene (-1
for padding), which links one agent's boxes across frames. The stored velocities are left out:
the devkit derives them from the neighbouring annotations, the next one included, so they
carry the future.

``ego_pose`` is (x, y, yaw) of each past ego pose expressed in the frame of the *last* past ego
pose (x forward, y left, metres; yaw radians, counter-clockwise), so row P-1 is (0, 0, 0) and a
forward-driving ego has negative x in the earlier rows. It is the planar part of
``inv(global_from_ego[last]) @ global_from_ego[i]`` of the store's ``ego_pose``.

Reading: arrays are read in whole Zarr chunks (16 frames along T) into a bounded LRU cache of
decoded uint8 blocks, so overlapping windows decode each chunk once. Zarr handles are opened once
per scene and kept. Measured throughput is in ``docs/evaluation.md``.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from ogmbench import libm
from ogmbench.data.store import OgmStore, StoreError
from ogmbench.errors import OgmbenchError

FRAME_PERIOD_US = 100_000  # 10 Hz


class WindowError(OgmbenchError, ValueError):
    """Windows that cannot be made: no scene of the split, no gap-free run long enough, ..."""


@dataclass(frozen=True)
class WindowConfig:
    """Which windows to cut and what to read for them.

    :param past: P, observed frames given to the model (5 = 0.5 s).
    :param future: F, ground-truth frames to predict (30 = 3.0 s for evaluation, 15 for training).
    :param stride: Frames between the starts of consecutive windows of a scene.
    :param camera: Read the camera of past frames.
    :param map: Read the map rasters of past frames.
    :param ego_pose: Read the ego poses of past frames (relative to the last past pose).
    :param past_boxes: Read the ground-truth boxes of past frames (a perception oracle's input).
    :param gap_tolerance_us: A step between consecutive frames that differs from 100 ms by more
        than this is a gap; no window spans a gap.
    :param future_uint8: Give the future grids in the store's encoding, <np.uint8> with
        p = q / 255, not as float32 probabilities. The evaluator scores them so (the metrics class
        uint8 exactly as the probabilities it encodes) and skips decoding frames it has scored.
    """

    past: int = 5
    future: int = 30
    stride: int = 1
    camera: bool = False
    map: bool = False
    ego_pose: bool = False
    past_boxes: bool = False
    gap_tolerance_us: int = 25_000
    future_uint8: bool = False

    def __post_init__(self) -> None:
        for name in ("past", "future", "stride"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise WindowError(f"WindowConfig.{name} must be a positive integer, got {value!r}")
        if not 0 <= self.gap_tolerance_us < FRAME_PERIOD_US:
            raise WindowError("WindowConfig.gap_tolerance_us must be in [0, 100000)")

    @property
    def length(self) -> int:
        return self.past + self.future

    @classmethod
    def for_evaluation(cls, **overrides) -> "WindowConfig":
        """The evaluation protocol's windows: 5 past, 30 future, stride 1."""
        return cls(**{"past": 5, "future": 30, **overrides})

    @classmethod
    def for_inputs(cls, inputs, **fields) -> "WindowConfig":
        """Windows that read what a forecaster's ``inputs`` list (camera, map, ego pose, past
        boxes) and nothing else; ``fields`` are the other fields."""
        return cls(camera="camera" in inputs, map="map" in inputs, ego_pose="ego_pose" in inputs,
                   past_boxes="past_boxes" in inputs, **fields)

    @classmethod
    def for_training(cls, **overrides) -> "WindowConfig":
        """Training windows: 5 past, 15 future (the paper trains on 1.5 s and rolls out to 3 s)."""
        return cls(**{"past": 5, "future": 15, **overrides})


def gap_free_runs(timestamp_us: np.ndarray, tolerance_us: int = 25_000) -> list[tuple[int, int]]:
    """Maximal runs of frames whose consecutive steps are all 100 ms (within ``tolerance_us``).

    :param timestamp_us: <np.int64: T>.
    :return: ``[(first, end), ...]`` half-open frame ranges covering all T frames, in order.
    """
    ts = np.asarray(timestamp_us, dtype=np.int64)
    if ts.size == 0:
        return []
    ok = np.abs(np.diff(ts) - FRAME_PERIOD_US) <= tolerance_us  # step i -> i+1 is regular
    breaks = np.flatnonzero(~ok) + 1  # a new run starts after every irregular step
    edges = [0, *breaks.tolist(), len(ts)]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:])]


def window_starts(timestamp_us: np.ndarray, config: WindowConfig) -> np.ndarray:
    """Start frames of the windows of one scene: ``config.stride`` apart inside each gap-free run.

    :return: <np.int64: n> sorted.
    """
    starts = []
    for first, end in gap_free_runs(timestamp_us, config.gap_tolerance_us):
        last_start = end - config.length
        if last_start >= first:
            starts.append(np.arange(first, last_start + 1, config.stride, dtype=np.int64))
    return np.concatenate(starts) if starts else np.zeros(0, dtype=np.int64)


class _ChunkCache:
    """LRU cache of decoded Zarr chunks along T, bounded in bytes."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self._blocks: OrderedDict[tuple, np.ndarray] = OrderedDict()

    def frames(self, key: str, array, start: int, stop: int) -> np.ndarray:
        """``array[start:stop]`` assembled from cached chunks (read whole on a miss)."""
        chunk = array.chunks[0]
        parts = []
        for c in range(start // chunk, (stop - 1) // chunk + 1):
            block = self._get(key, c, array, chunk)
            lo = max(start - c * chunk, 0)
            hi = min(stop - c * chunk, block.shape[0])
            parts.append(block[lo:hi])
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def _get(self, key: str, c: int, array, chunk: int) -> np.ndarray:
        block = self._blocks.get((key, c))
        if block is not None:
            self._blocks.move_to_end((key, c))
            return block
        block = np.asarray(array[c * chunk:(c + 1) * chunk])
        self._blocks[(key, c)] = block
        self.bytes += block.nbytes
        while self.bytes > self.max_bytes and len(self._blocks) > 1:
            _, old = self._blocks.popitem(last=False)
            self.bytes -= old.nbytes
        return block


class WindowDataset(Dataset):
    """Windows of one split of a store (see the module docstring for items and guarantees).

    :param store: An :class:`OgmStore` or the path of one.
    :param split: Scene split to use (``"test"``, ``"train"``, ...); ``None`` takes every scene.
    :param config: Window shape and what to read.
    :param scenes: Restrict to these scene names (must be complete scenes of the split).
    :param max_windows: Keep only the first ``max_windows`` windows of the deterministic order.
    :param cache_bytes: Bound of the decoded-chunk cache (per process; each DataLoader worker has
        its own).
    """

    def __init__(self, store: OgmStore | str | Path, split: str | None = "test",
                 config: WindowConfig | None = None, *, scenes: list[str] | None = None,
                 max_windows: int | None = None, cache_bytes: int = 1 << 30):
        self.store = store if isinstance(store, OgmStore) else OgmStore.open(store)
        self.split = split
        self.config = config or WindowConfig.for_evaluation()
        self.grid = self.store.grid
        names = self.store.scene_names(split)
        if not names:
            present = _split_counts(self.store)
            shown = ", ".join(f"{k} ({v})" for k, v in sorted(present.items())) or "none"
            raise StoreError(f"{self.store.path}: no complete scene of split {split!r} "
                             f"(complete scenes by split: {shown})")
        if scenes is not None:
            missing = sorted(set(scenes) - set(names))
            if missing:
                raise StoreError(f"{self.store.path}: scenes {missing} are not complete scenes of "
                                 f"split {split!r}")
            names = sorted(set(scenes))
        self._scenes = {}
        index_scene, index_start = [], []
        for si, name in enumerate(names):
            scene = self.store.scene(name)
            self._check_modalities(scene)
            starts = window_starts(np.asarray(scene.timestamp_us[:]), self.config)
            self._scenes[name] = scene
            index_scene.append(np.full(len(starts), si, dtype=np.int64))
            index_start.append(starts)
        self.scene_order = names
        self._index_scene = np.concatenate(index_scene)
        self._index_start = np.concatenate(index_start)
        if max_windows is not None:
            if max_windows < 1:
                raise WindowError(f"max_windows must be positive, got {max_windows}")
            self._index_scene = self._index_scene[:max_windows]
            self._index_start = self._index_start[:max_windows]
        if len(self._index_start) == 0:
            raise WindowError(f"{self.store.path}: no window of {self.config.past}+"
                              f"{self.config.future} gap-free frames in the {len(names)} scene(s) "
                              f"of split {split!r}")
        self._cache = _ChunkCache(cache_bytes)
        self._arrays: dict[tuple[str, str], object] = {}
        self._boxes: dict[str, object] = {}

    def _check_modalities(self, scene) -> None:
        for wanted, key in ((self.config.camera, "camera"), (self.config.map, "map")):
            if wanted and getattr(scene, key) is None:
                raise StoreError(f"{self.store.path}: scene {scene.name!r} has no {key} "
                                 f"(build the store with {key}s or evaluate a model that does not "
                                 f"ask for them)")

    # -- index --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._index_start)

    def window(self, index: int) -> tuple[str, int]:
        """(scene name, start frame) of window ``index``."""
        return self.scene_order[self._index_scene[index]], int(self._index_start[index])

    def windows(self) -> list[tuple[str, int]]:
        """(scene, start) of every window, in order."""
        return [self.window(i) for i in range(len(self))]

    # -- ground-truth boxes (evaluator only) ------------------------------------------------------
    @property
    def has_boxes(self) -> bool:
        """True when every scene of the dataset has ground-truth box arrays."""
        return all(scene.has_boxes for scene in self._scenes.values())

    def future_frames(self, index: int) -> tuple[str, range]:
        """(scene, store frame indices) of the FUTURE frames of window ``index``."""
        scene, start = self.window(index)
        first = start + self.config.past
        return scene, range(first, first + self.config.future)

    def scene_boxes(self, scene: str):
        """The :class:`~ogmbench.data.store.SceneBoxes` of a scene (read once, kept), or None."""
        if scene not in self._boxes:
            self._boxes[scene] = self._scenes[scene].boxes()
        return self._boxes[scene]

    def truth_ogm(self, scene: str) -> np.ndarray:
        """<np.uint8: T, H, W> every stored OGM of a scene, through the chunk cache (the
        evaluator's truth side of the agent metrics; never handed to a model)."""
        return self._frames(scene, "ogm", 0, self._scenes[scene].num_frames)

    def future_boxes(self, index: int) -> list[np.ndarray]:
        """Boxes of the F future frames of window ``index``, for scoring: <np.float32: n_t, 9>
        each (columns :data:`ogmbench.data.store.BOX_COLUMNS`). Never handed to a model; past
        frames' boxes are not offered at all."""
        scene, frames = self.future_frames(index)
        boxes = self.scene_boxes(scene)
        if boxes is None:
            raise StoreError(f"{self.store.path}: scene {scene!r} has no ground-truth boxes")
        return [boxes.boxes[boxes.frame(t)] for t in frames]

    def truth_global_from_ego(self, scene: str, start: int, stop: int) -> np.ndarray:
        """<np.float64: stop - start, 4, 4> the stored ego poses of frames ``start:stop`` of a
        scene, future frames included: the truth side (the evaluator's motion metrics, trainers'
        labels); a model sees past poses only, through ``ego_pose``."""
        return np.asarray(self._frames(scene, "ego_pose", start, stop), np.float64)

    # -- reading ------------------------------------------------------------------------------
    def _array(self, scene: str, key: str):
        handle = self._arrays.get((scene, key))
        if handle is None:  # open once, keep: opening a zarr array reads its metadata
            handle = getattr(self._scenes[scene], key)
            self._arrays[(scene, key)] = handle
        return handle

    def _frames(self, scene: str, key: str, start: int, stop: int) -> np.ndarray:
        return self._cache.frames(f"{scene}/{key}", self._array(scene, key), start, stop)

    def read_past(self, index: int) -> dict:
        """Model input of window ``index``: arrays of its past frames only."""
        return _unbatch(self.read_batch([index])["past"])

    def read_future(self, index: int) -> dict:
        """Ground truth of window ``index``: OGMs and timestamps of its future frames."""
        return _unbatch(self.read_batch([index])["future"])

    def __getitem__(self, index):
        """One window (``index`` an int) or a whole batch (``index`` a sequence of ints).

        A batch is the same dict with a leading B axis on every array (``scene`` a list),
        built straight into one array per key: no per-item arrays and no torch collate (whose
        multi-threaded ``torch.stack`` contends with numba's metric threads on a small machine).
        Load batches with ``DataLoader(ds, sampler=BatchSampler(...), batch_size=None)``.
        """
        if isinstance(index, (list, tuple, np.ndarray, range)):
            return self.read_batch(index)
        if not -len(self) <= index < len(self):
            raise IndexError(index)
        batch = self.read_batch([index % len(self)])
        return {"past": _unbatch(batch["past"]), "future": _unbatch(batch["future"]),
                "scene": batch["scene"][0], "start": int(batch["start"][0]),
                "index": int(batch["index"][0])}

    def read_batch(self, indices) -> dict:
        """Windows ``indices`` stacked: past ``ogm`` <np.float32: B, P, H, W>, future ``ogm``
        <np.float32: B, F, H, W> (<np.uint8> with ``future_uint8``), timestamps <np.int64: B, P> / <B, F>, camera/map <B, P, ...>
        and ego_pose <np.float32: B, P, 3> when asked, ``scene`` list of B names, ``start`` and ``index`` <np.int64: B>."""
        indices = [int(i) for i in indices]
        for i in indices:
            if not 0 <= i < len(self):
                raise IndexError(i)
        p, f = self.config.past, self.config.future
        h, w = self.grid.shape
        b = len(indices)
        past_ogm = np.empty((b, p, h, w), np.float32)
        future_ogm = np.empty((b, f, h, w), np.uint8 if self.config.future_uint8 else np.float32)
        past_ts = np.empty((b, p), np.int64)
        future_ts = np.empty((b, f), np.int64)
        extra = {key: None for key in ("camera", "map") if getattr(self.config, key)}
        past_pose = np.empty((b, p, 3), np.float32) if self.config.ego_pose else None
        scenes, starts = [], np.empty(b, np.int64)
        for j, i in enumerate(indices):
            scene, start = self.window(i)
            scenes.append(scene)
            starts[j] = start
            first = start + p  # past: start .. first-1; future: first .. first+f-1
            # float32(q) / float32(255), exactly as uint8_to_probability
            np.divide(self._frames(scene, "ogm", start, first), np.float32(255.0),
                      out=past_ogm[j], dtype=np.float32)
            if self.config.future_uint8:
                future_ogm[j] = self._frames(scene, "ogm", first, first + f)
            else:
                np.divide(self._frames(scene, "ogm", first, first + f), np.float32(255.0),
                          out=future_ogm[j], dtype=np.float32)
            past_ts[j] = self._frames(scene, "timestamp_us", start, first)
            future_ts[j] = self._frames(scene, "timestamp_us", first, first + f)
            for key in extra:
                frames = self._frames(scene, key, start, first)
                if extra[key] is None:
                    extra[key] = np.empty((b, *frames.shape), frames.dtype)
                extra[key][j] = frames
            if self.config.ego_pose:
                past_pose[j] = poses_in_last_frame(self._frames(scene, "ego_pose", start, first))
        if self.config.ego_pose:
            extra["ego_pose"] = past_pose
        if self.config.past_boxes:
            extra["past_boxes"], extra["past_box_instance"] = self._past_boxes(scenes, starts)
        past = {"ogm": past_ogm, "timestamp_us": past_ts, **extra}
        return {"past": past, "future": {"ogm": future_ogm, "timestamp_us": future_ts},
                "scene": scenes, "start": starts, "index": np.asarray(indices, np.int64)}

    def _past_boxes(self, scenes: list[str], starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(<np.float32: B, P, N, 5>, <np.int64: B, P, N>): the past frames' boxes in the last
        past ego frame and their instance indices (see the module docstring)."""
        p = self.config.past
        per_window = []
        for scene, start in zip(scenes, starts.tolist()):
            boxes = self.scene_boxes(scene)
            if boxes is None:
                raise StoreError(f"{self.store.path}: scene {scene!r} has no ground-truth boxes "
                                 "(a model with the past_boxes input needs a store built from a "
                                 "source with boxes)")
            pose = poses_in_last_frame(self._frames(scene, "ego_pose", start, start + p)
                                       ).astype(np.float64)
            frames = []
            for t in range(p):   # frame start + t's boxes, moved from its ego frame to the last
                rows = boxes.frame(start + t)
                b = boxes.boxes[rows].astype(np.float64)
                c, s = libm.cos(np.full(1, pose[t, 2]))[0], libm.sin(np.full(1, pose[t, 2]))[0]
                moved = np.stack([c * b[:, 0] - s * b[:, 1] + pose[t, 0],
                                  s * b[:, 0] + c * b[:, 1] + pose[t, 1],
                                  b[:, 3], b[:, 4], b[:, 6] + pose[t, 2]], axis=1)
                frames.append((moved, boxes.instance[rows]))
            per_window.append(frames)
        n = max(1, max(len(f[1]) for frames in per_window for f in frames))
        out = np.full((len(scenes), p, n, 5), np.nan, np.float32)
        instance = np.full((len(scenes), p, n), -1, np.int64)
        for j, frames in enumerate(per_window):
            for t, (moved, inst) in enumerate(frames):
                out[j, t, :len(inst)] = moved
                instance[j, t, :len(inst)] = inst
        return out, instance

    # DataLoader workers get a pickled copy: drop open handles and cached blocks on the way.
    def __getstate__(self):
        state = self.__dict__.copy()
        state["_arrays"] = {}
        state["_boxes"] = {}
        state["_cache"] = _ChunkCache(self._cache.max_bytes)
        return state


def poses_in_last_frame(global_from_ego: np.ndarray) -> np.ndarray:
    """Planar poses of a sequence in the frame of its last pose.

    :param global_from_ego: <np.float64: P, 4, 4>.
    :return: <np.float32: P, 3> (x, y, yaw) of ``inv(global_from_ego[-1]) @ global_from_ego[i]``;
        the last row is exactly (0, 0, 0). Roll and pitch are dropped, as in the grids.
    """
    m = np.asarray(global_from_ego, dtype=np.float64)
    r_last, t_last = m[-1, :3, :3], m[-1, :3, 3]
    rel_r = np.einsum("ji,pjk->pik", r_last, m[:, :3, :3])  # R_last^T R_i
    rel_t = np.einsum("ji,pj->pi", r_last, m[:, :3, 3] - t_last)  # R_last^T (t_i - t_last)
    out = np.empty((len(m), 3), np.float32)
    out[:, 0] = rel_t[:, 0]
    out[:, 1] = rel_t[:, 1]
    out[:, 2] = libm.arctan2(rel_r[:, 1, 0], rel_r[:, 0, 0])
    out[-1] = 0.0
    return out


def _unbatch(arrays: dict) -> dict:
    return {key: value[0] for key, value in arrays.items()}


def _split_counts(store: OgmStore) -> dict[str, int]:
    counts: dict[str, int] = {}
    for name in store.scene_names(None):
        split = str(store.scene(name).split)
        counts[split] = counts.get(split, 0) + 1
    return counts
