"""The benchmark-store recipe's fingerprints: equal for equal stores, and they see a change."""
import numpy as np

from ogmbench.bench.benchmark_store import BENCH, UNSEEN, store_fingerprint
from ogmbench.sources.base import hash_split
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
