"""The benchmark-store recipe's fingerprints: equal for equal stores, and they see a change."""
import numpy as np

from ogmbench.bench.benchmark_store import (BENCH, DRIFT_TOLERANCE, TILE, UNSEEN, check_against,
                                            store_fingerprint)
from ogmbench.data.sources.base import hash_split
from ogmbench.grid import GridSpec
from tests.conftest import SceneSpec, write_synthetic_store


def test_fingerprint_is_reproducible_and_sees_one_changed_cell(tmp_path):
    scenes = {"a": SceneSpec(frames=12, split="train"), "b": SceneSpec(frames=9, split="test")}
    one = write_synthetic_store(tmp_path / "one.zarr", scenes, seed=3)
    two = write_synthetic_store(tmp_path / "two.zarr", scenes, seed=3)
    fp = store_fingerprint(one.path)
    assert fp == store_fingerprint(two.path)
    assert fp["a"]["frames"] == 12 and fp["b"]["split"] == "test"
    ogm = two.scene("b").group["ogm"]
    cell = np.asarray(ogm[3, 5, 7])
    ogm[3, 5, 7] = (int(cell) + 1) % 256
    changed = store_fingerprint(two.path)
    assert changed["a"] == fp["a"] and changed["b"]["ogm"] != fp["b"]["ogm"]


def test_recipes_give_the_documented_splits():
    """27 train / 5 val / 8 test scenes for the benchmark store, 7 test scenes unseen."""
    def splits(recipe):
        names = [f"scene-sim{recipe.seed % 100000:05d}-{i:04d}" for i in range(recipe.scenes)]
        return {s: sum(hash_split(n) == s for n in names) for s in ("train", "val", "test")}
    assert splits(BENCH) == {"train": 27, "val": 5, "test": 8}
    assert splits(UNSEEN)["test"] == 7


def test_check_reports_drift_per_scene_against_the_tolerance(tmp_path):
    scenes = {"a": SceneSpec(frames=12, split="train"), "b": SceneSpec(frames=9, split="test")}
    grid = GridSpec(128, 128, 0.5)  # 16 tiles a frame
    ref = write_synthetic_store(tmp_path / "ref.zarr", scenes, seed=3, grid=grid)
    new = write_synthetic_store(tmp_path / "new.zarr", scenes, seed=3, grid=grid)
    want = {"scenes": store_fingerprint(ref.path)}
    shape = ref.grid.shape
    assert check_against(want, {"scenes": store_fingerprint(new.path)}, shape) == (0, [])

    ogm = new.scene("b").group["ogm"]
    frame = np.asarray(ogm[4])
    frame[0, 0] ^= 1                  # one cell in one tile: drift = one tile's share, passes
    ogm[4] = frame
    status, lines = check_against(want, {"scenes": store_fingerprint(new.path)}, shape)
    tile_share = TILE * TILE / (9 * shape[0] * shape[1])
    assert tile_share <= DRIFT_TOLERANCE
    assert status == 0 and len(lines) == 1 and "scene b" not in lines[0] and lines[0].startswith("  b:")
    assert f"{100 * tile_share:.3f} %" in lines[0] and "(1 tiles" in lines[0] and "within" in lines[0]

    frame = np.asarray(ogm[5])
    frame[:] ^= 1                     # a whole frame: beyond the tolerance, fails
    ogm[5] = frame
    status, lines = check_against(want, {"scenes": store_fingerprint(new.path)}, shape)
    assert status == 1 and "beyond" in lines[0]

    poses = new.scene("a").group["ego_pose"]
    p = np.asarray(poses[:])
    p[0, 0, 3] += 1e-9                # another array than the grids differs: fails
    poses[:] = p
    status, lines = check_against(want, {"scenes": store_fingerprint(new.path)}, shape)
    assert status == 1 and any(line.startswith("  a: differs in ego_pose") for line in lines)
