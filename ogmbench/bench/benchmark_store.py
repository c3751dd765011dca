"""The fixed benchmark stores: the exact data the shipped checkpoints were trained and scored on.

``python -m ogmbench.bench.benchmark_store --out DIR`` simulates and builds

- ``DIR/bench.zarr``: 40 simulated nuScenes scenes of 20 s, seed 26. Splits follow
  ``hash_split`` of the scene names: 27 train, 5 val, 8 test scenes.
- ``DIR/unseen.zarr``: 12 scenes of seed 2310 (7 of them test scenes), a world the models never
  saw in training, for the generalisation check.

with the default build-grids options (Dempster-Shafer fusion, 128 x 128 at 1/3 m, CAM_FRONT,
three map layers), the same as::

    ogmbench simulate --out DIR/sim-bench --scenes 40 --seconds 20 --seed 26
    ogmbench build-grids --dataset nuscenes --dataroot DIR/sim-bench --version v1.0-mini \\
        --out DIR/bench.zarr

then writes ``DIR/<store>.fingerprint.json``: the sha256 of every scene's arrays. ``--check``
compares them with the fingerprints committed in ``docs/benchmark_store.json``, so a rebuilt store
can be shown to be the one the checkpoints saw.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

VERSION = "v1.0-mini"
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
    from ogmbench.store import OgmStore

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
        out[name] = entry
    return out


def build(recipe: StoreRecipe, out: Path, workers: int = 2, progress: bool = True,
          overwrite: bool = False) -> Path:
    """Simulate ``recipe`` into ``out/sim-<name>`` (unless there) and build ``out/<name>.zarr``
    (resumed, or rebuilt with ``overwrite``)."""
    from ogmbench.build import BuildConfig, build_store
    from ogmbench.sim.run import SimConfig, simulate
    from ogmbench.sources.nuscenes import NuScenesSource

    dataroot = out / f"sim-{recipe.name}"
    if not (dataroot / VERSION / "scene.json").is_file():
        simulate(SimConfig(out=str(dataroot), format="nuscenes", scenes=recipe.scenes,
                           seconds=recipe.seconds, seed=recipe.seed, workers=workers,
                           overwrite=True, version=VERSION), progress=progress)
    store = out / f"{recipe.name}.zarr"
    build_store(NuScenesSource(str(dataroot), VERSION), store, BuildConfig(), workers=workers,
                overwrite=overwrite, progress=progress)
    return store


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--only", choices=[r.name for r in RECIPES])
    parser.add_argument("--rebuild", action="store_true",
                        help="rebuild the stores from the simulated data already in --out")
    parser.add_argument("--check", action="store_true",
                        help="compare with docs/benchmark_store.json (exit 1 on a difference)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    reference_file = Path(__file__).resolve().parents[2] / "docs" / "benchmark_store.json"
    reference = json.loads(reference_file.read_text()) if reference_file.is_file() else {}
    status = 0
    for recipe in RECIPES:
        if args.only and recipe.name != args.only:
            continue
        store = build(recipe, args.out, args.workers, overwrite=args.rebuild)
        fp = {"recipe": asdict(recipe), "scenes": store_fingerprint(store)}
        (args.out / f"{recipe.name}.fingerprint.json").write_text(json.dumps(fp, indent=1))
        if args.check:
            want = reference.get(recipe.name)
            if want is None:
                print(f"{recipe.name}: no reference fingerprint in {reference_file}")
                status = 1
            elif want != fp:
                bad = sorted(s for s in set(want["scenes"]) | set(fp["scenes"])
                             if want["scenes"].get(s) != fp["scenes"].get(s))
                print(f"{recipe.name}: differs from the reference in {len(bad)} scene(s): "
                      f"{', '.join(bad[:5])}")
                status = 1
            else:
                print(f"{recipe.name}: identical to the reference ({len(fp['scenes'])} scenes)")
    return status


if __name__ == "__main__":
    sys.exit(main())
