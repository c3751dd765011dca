"""Shared test fixtures: tiny synthetic stores written directly with ``OgmStore.write_scene``."""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

# the research and maintenance scripts (not installed) that tests check
_SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"
for _folder in (_SCRIPTS, _SCRIPTS / "experiments"):
    if str(_folder) not in sys.path:
        sys.path.insert(0, str(_folder))

from ogmbench.data.store import OgmStore, probability_to_uint8
from ogmbench.grid import GridSpec


@dataclass
class SceneSpec:
    """One synthetic scene.

    :param frames: T.
    :param split: store split.
    :param gaps_after: frame indices i after which the step i -> i+1 is 300 ms (a gap).
    :param jitter_us: uniform timestamp jitter added to every frame (kept below a gap).
    :param occupied: draw moving occupied blobs (False: free and unknown cells only).
    :param start_us: first timestamp (distinct per scene makes timestamps identify frames).
    """

    frames: int = 60
    split: str = "test"
    gaps_after: tuple[int, ...] = ()
    jitter_us: int = 0
    occupied: bool = True
    start_us: int | None = None
    extra: dict = field(default_factory=dict)


def synthetic_ogm(frames: int, grid: GridSpec, rng: np.random.Generator,
                  occupied: bool = True) -> np.ndarray:
    """Moving blobs on a free disc in unknown surroundings, with a static wall.

    :return: <np.float32: T, H, W> probabilities.
    """
    h, w = grid.shape
    rows, cols = np.mgrid[0:h, 0:w]
    free = (rows - h / 2) ** 2 + (cols - w / 2) ** 2 < (0.45 * min(h, w)) ** 2
    base = np.where(free, 0.05, 0.5).astype(np.float32)
    if occupied:
        base[h // 8, w // 4: 3 * w // 4] = 0.97  # a wall along the top (ego left)
    out = np.repeat(base[None], frames, axis=0)
    if occupied:
        n_blobs = 3
        pos = rng.uniform([h * 0.25, w * 0.25], [h * 0.75, w * 0.75], size=(n_blobs, 2))
        vel = rng.uniform(-0.8, 0.8, size=(n_blobs, 2))
        size = max(1, h // 32)
        for t in range(frames):
            for (r0, c0), (vr, vc) in zip(pos, vel):
                r = int(r0 + vr * t) % h
                c = int(c0 + vc * t) % w
                out[t, max(r - size, 0): r + size + 1, max(c - size, 0): c + size + 1] = 0.95
    return out


def write_synthetic_store(path: Path, scenes: dict[str, SceneSpec], *,
                          grid: GridSpec = GridSpec(32, 32, 1.0), camera: bool = False,
                          map: bool = False, seed: int = 0) -> OgmStore:
    """A store of synthetic scenes. Camera and map pixels encode the frame index (``t % 256``),
    so a test can tell which frames reached a model."""
    store = OgmStore.create(path, source="synthetic-test", grid=grid)
    rng = np.random.default_rng(seed)
    h, w = grid.shape
    for i, (name, spec) in enumerate(sorted(scenes.items())):
        t = spec.frames
        start = spec.start_us if spec.start_us is not None else 1_000_000_000 * (i + 1)
        steps = np.full(t, 100_000, dtype=np.int64)
        steps[0] = 0
        for g in spec.gaps_after:
            steps[g + 1] = 300_000
        ts = start + np.cumsum(steps)
        if spec.jitter_us:
            ts = ts + rng.integers(-spec.jitter_us, spec.jitter_us + 1, size=t)
        pose = np.tile(np.eye(4), (t, 1, 1))
        pose[:, 0, 3] = np.arange(t) * 1.0
        frame_code = (np.arange(t) % 256).astype(np.uint8)
        cam = (np.broadcast_to(frame_code[:, None, None, None, None], (t, 1, 3, h, w)).copy()
               if camera else None)
        mp = (np.broadcast_to(frame_code[:, None, None, None], (t, 3, h, w)).copy()
              if map else None)
        store.write_scene(name, ogm=probability_to_uint8(synthetic_ogm(t, grid, rng, spec.occupied)),
                          timestamp_us=ts, ego_pose=pose, split=spec.split, camera=cam, map=mp,
                          **spec.extra)
    return store


@pytest.fixture
def make_store(tmp_path):
    """Factory: ``make_store({"a": SceneSpec(...)}, grid=..., camera=..., map=...)``."""
    counter = iter(range(10**6))

    def factory(scenes: dict[str, SceneSpec], **kwargs) -> OgmStore:
        return write_synthetic_store(tmp_path / f"store{next(counter)}.zarr", scenes, **kwargs)

    return factory


# --------------------------------------------------------------------------------------------
# Simulated raw datasets (session-scoped: simulating costs seconds)
# --------------------------------------------------------------------------------------------

SIM_SEED = 11
SIM_SCENES = 2
SIM_SECONDS = 4.0


def _simulate(tmp_path_factory, fmt: str, folder: str) -> Path:
    from ogmbench.data.sim.run import SimConfig, simulate

    out = tmp_path_factory.mktemp(f"sim_{fmt}") / folder
    simulate(SimConfig(out=str(out), format=fmt, scenes=SIM_SCENES, seconds=SIM_SECONDS,
                       seed=SIM_SEED, workers=2), progress=False)
    return out


@pytest.fixture(scope="session")
def sim_nuscenes_root(tmp_path_factory) -> Path:
    """A simulated nuScenes dataroot (version v1.0-mini): 2 scenes of 4 s."""
    return _simulate(tmp_path_factory, "nuscenes", "dataroot")


@pytest.fixture(scope="session")
def sim_waymo_root(tmp_path_factory) -> Path:
    """The same simulated world as ``sim_nuscenes_root``, written as Waymo segments."""
    return _simulate(tmp_path_factory, "waymo", "segments")


@pytest.fixture(scope="session")
def sim_nuscenes_store(sim_nuscenes_root, tmp_path_factory) -> Path:
    """``sim_nuscenes_root`` built into a store with the default options."""
    from ogmbench.data.build import BuildConfig
    from ogmbench.data.build_store import build_store
    from ogmbench.data.sources.nuscenes import NuScenesSource

    out = tmp_path_factory.mktemp("stores") / "nuscenes.zarr"
    summary = build_store(NuScenesSource(str(sim_nuscenes_root), "v1.0-mini"), out,
                          BuildConfig(), workers=1, progress=False)
    assert not summary.failed
    return out


def lidar_files(root: Path, scene_index: int = 0) -> list[Path]:
    """The LIDAR_TOP sweep files of a scene of a (simulated) nuScenes dataroot, in order."""
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes("v1.0-mini", str(root), verbose=False)
    scene = nusc.scene[scene_index]
    sd = nusc.get("sample_data", nusc.get("sample", scene["first_sample_token"])["data"]["LIDAR_TOP"])
    files = [root / sd["filename"]]
    while sd["next"]:
        sd = nusc.get("sample_data", sd["next"])
        files.append(root / sd["filename"])
    return files


def store_arrays(path) -> dict:
    """{(scene, array name): array} of a store's grid, camera, map, time and pose arrays."""
    store = OgmStore.open(path)
    out = {}
    for name in store.scene_names():
        scene = store.scene(name)
        for key in ("ogm", "camera", "map", "timestamp_us", "ego_pose"):
            arr = getattr(scene, key)
            if arr is not None:
                out[(name, key)] = np.asarray(arr[...])
    return out
