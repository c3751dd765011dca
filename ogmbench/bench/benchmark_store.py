"""The fixed benchmark stores: the exact data the shipped checkpoints were trained and scored on.

``ogmbench bench store --out DIR`` simulates and builds

- ``DIR/bench.zarr``: 40 simulated nuScenes scenes of 20 s, seed 26. Splits follow
  ``hash_split`` of the scene names: 27 train, 5 val, 8 test scenes.
- ``DIR/unseen.zarr``: 12 scenes of seed 2310 (7 of them test scenes), a world the models never
  saw in training, for the generalisation check.

with the default build-grids options (Dempster-Shafer fusion, 128 x 128 at 1/3 m, CAM_FRONT,
three map layers), the same as::

    ogmbench simulate --out DIR/sim-bench --scenes 40 --seconds 20 --seed 26
    ogmbench build-grids --dataset nuscenes --dataroot DIR/sim-bench --version v1.0-mini \\
        --out DIR/bench.zarr

then writes ``DIR/<store>.fingerprint.json``: the sha256 of every scene's arrays, and a one-byte
signature of every 32 x 32-cell tile of every ``ogm`` frame. ``--check`` compares them with the
fingerprints committed in ``docs/benchmark_store.json``. The simulator and build-grids are
bit-stable across x86-64 CPUs (docs/simulator.md), so a rebuilt store is expected to be
identical. Where it is not (another numpy or OpenCV build, another kind of CPU), the check
prints per scene the arrays that differ and the drift of the grids: at most the share of cells
in the tiles whose signature differs, against ``DRIFT_TOLERANCE``.
"""
from __future__ import annotations

import base64
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ogmbench.data.store import OgmStore

VERSION = "v1.0-mini"
TILE = 32              # cells per side of an ogm tile signature
DRIFT_TOLERANCE = 0.01  # share of grid cells a rebuilt scene may differ in and still pass --check
ARRAYS = ("ogm", "camera", "map", "timestamp_us", "ego_pose",
          "boxes", "box_offsets", "box_instance", "box_category", "box_points")


@dataclass(frozen=True)
class StoreRecipe:
    """One simulated store: simulator seed and size (build-grids options are the defaults)."""

    name: str
    seed: int
    scenes: int
    seconds: float = 20.0


BENCH = StoreRecipe("bench", seed=26, scenes=40)
UNSEEN = StoreRecipe("unseen", seed=2310, scenes=12)
RECIPES = (BENCH, UNSEEN)


def store_fingerprint(path: str | Path) -> dict:
    """{scene: {split, frames, sha256 of each array's bytes}} of a store's complete scenes
    (the grids, camera, map, timestamps, poses and, in format-2 stores, the agent boxes)."""
    store = OgmStore.open(path)
    out = {}
    for name in store.scene_names():
        scene = store.scene(name)
        entry = {"split": scene.split}
        for key in ARRAYS:
            if key not in scene.group:
                continue
            arr = scene.group[key]
            data = np.ascontiguousarray(np.asarray(arr[:]))
            entry[key] = hashlib.sha256(data.tobytes()).hexdigest()
            if key == "ogm":
                entry["frames"] = int(data.shape[0])
                entry["ogm_tiles"] = base64.b64encode(ogm_tile_signatures(data)).decode()
        out[name] = entry
    return out


def ogm_tile_signatures(ogm: np.ndarray) -> bytes:
    """One byte (blake2b) per TILE x TILE tile of every frame, frame-major then row-major.

    :param ogm: <np.uint8: T, H, W> (H, W multiples of TILE, or the last tiles are smaller).
    """
    t, h, w = ogm.shape
    out = bytearray()
    for k in range(t):
        for r in range(0, h, TILE):
            for c in range(0, w, TILE):
                out += hashlib.blake2b(np.ascontiguousarray(ogm[k, r:r + TILE, c:c + TILE]).tobytes(),
                                       digest_size=1).digest()
    return bytes(out)


def scene_drift(want: dict, have: dict, shape: tuple[int, int]) -> dict:
    """How a rebuilt scene differs from its reference fingerprint: the arrays whose sha256
    differs, and the grids' drift: the differing tiles and the share of cells they hold (an upper
    bound on the share of differing cells; a tile's one-byte signature misses 1 change in 256)."""
    arrays = sorted(k for k in set(want) | set(have)
                    if k not in ("ogm_tiles", "split", "frames") and want.get(k) != have.get(k))
    out = {"arrays": arrays, "tiles": 0, "cells_at_most": 0.0}
    if "ogm" in arrays and "ogm_tiles" in want and "ogm_tiles" in have and want.get("frames") == have.get("frames"):
        a = np.frombuffer(base64.b64decode(want["ogm_tiles"]), np.uint8)
        b = np.frombuffer(base64.b64decode(have["ogm_tiles"]), np.uint8)
        h, w = shape
        rows, cols = -(-h // TILE), -(-w // TILE)
        cells = np.array([min(TILE, h - r * TILE) * min(TILE, w - c * TILE)
                          for r in range(rows) for c in range(cols)], np.float64)
        differ = (a != b).reshape(-1, rows * cols)
        out["tiles"] = int(differ.sum())
        out["cells_at_most"] = float((differ * cells).sum() / (cells.sum() * len(differ)))
    elif "ogm" in arrays:
        out["cells_at_most"] = 1.0  # no tile signatures to compare (other frames or an old reference)
    return out


def check_against(reference: dict, fingerprint: dict, shape: tuple[int, int]) -> tuple[int, list[str]]:
    """Compare a rebuilt store's fingerprint with its reference: (status, lines to print).
    Status 0 when every scene is identical, or differs only in its grids by at most
    DRIFT_TOLERANCE of the cells; else 1."""
    want, have = reference["scenes"], fingerprint["scenes"]
    lines, status = [], 0
    for name in sorted(set(want) | set(have)):
        if name not in have or name not in want:
            lines.append(f"  {name}: only in the {'reference' if name in want else 'rebuilt store'}")
            status = 1
            continue
        if want[name] == have[name]:
            continue
        d = scene_drift(want[name], have[name], shape)
        ok = d["arrays"] in ([], ["ogm"]) and d["cells_at_most"] <= DRIFT_TOLERANCE
        status |= not ok
        how = (f"at most {100 * d['cells_at_most']:.3f} % of cells ({d['tiles']} tiles of {TILE}x{TILE})"
               if "ogm_tiles" in want[name] else "unknown (the reference has no tile signatures)")
        lines.append(f"  {name}: differs in {', '.join(d['arrays']) or 'tile signatures only'}; grid drift "
                     f"{how}, {'within' if ok else 'beyond'} the tolerance of {100 * DRIFT_TOLERANCE:g} %")
    return status, lines


def build(recipe: StoreRecipe, out: Path, workers: int = 2, progress: bool = True,
          overwrite: bool = False) -> Path:
    """Simulate ``recipe`` into ``out/sim-<name>`` (unless there) and build ``out/<name>.zarr``
    (resumed, or rebuilt with ``overwrite``)."""
    from ogmbench.data.build import BuildConfig
    from ogmbench.data.build_store import build_store
    from ogmbench.data.sim.run import SimConfig, simulate
    from ogmbench.data.sources.nuscenes import NuScenesSource

    dataroot = out / f"sim-{recipe.name}"
    if not (dataroot / VERSION / "scene.json").is_file():
        simulate(SimConfig(out=str(dataroot), format="nuscenes", scenes=recipe.scenes,
                           seconds=recipe.seconds, seed=recipe.seed, workers=workers,
                           overwrite=True, version=VERSION), progress=progress)
    store = out / f"{recipe.name}.zarr"
    build_store(NuScenesSource(str(dataroot), VERSION), store, BuildConfig(), workers=workers,
                overwrite=overwrite, progress=progress)
    return store


REFERENCE_FILE = Path(__file__).resolve().parents[2] / "docs" / "benchmark_store.json"


def build_benchmark_stores(out: str | Path, workers: int = 2, only: str | None = None,
                           rebuild: bool = False, check: bool = False,
                           echo=print) -> int:
    """Build the fixed benchmark stores under ``out`` (``ogmbench bench store``), write each
    one's fingerprint beside it and, with ``check``, compare it with ``docs/benchmark_store.json``.

    :return: 0, or 1 when a store differs from its reference beyond the drift tolerance (or has
        no reference).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reference = json.loads(REFERENCE_FILE.read_text()) if REFERENCE_FILE.is_file() else {}
    status = 0
    for recipe in RECIPES:
        if only and recipe.name != only:
            continue
        store = build(recipe, out, workers, overwrite=rebuild)
        fp = {"recipe": asdict(recipe), "scenes": store_fingerprint(store)}
        (out / f"{recipe.name}.fingerprint.json").write_text(json.dumps(fp, indent=1))
        if check:
            want = reference.get(recipe.name)
            if want is None:
                echo(f"{recipe.name}: no reference fingerprint in {REFERENCE_FILE}")
                status = 1
                continue
            shape = OgmStore.open(store).grid.shape
            bad, lines = check_against(want, fp, shape)
            n = len(fp["scenes"])
            if not lines:
                echo(f"{recipe.name}: identical to the reference ({n} scenes)")
            else:
                echo(f"{recipe.name}: {len(lines)} of {n} scene(s) differ from the reference"
                     f"{' (all within the drift tolerance)' if not bad else ''}:")
                echo("\n".join(lines))
            status |= bad
    return status
