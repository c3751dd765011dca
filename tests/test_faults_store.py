"""A damaged or busy store through the CLI: one line and exit 1, or a correct result; never a
wrong figure with exit 0.

Stores are small synthetic ones (tests/conftest.py: 32 x 32 grids); the model is last-frame,
which needs no weights. Each damage is what a user's disk or a second process can do: a chunk
file deleted, bits flipped, a chunk cut short or overwritten, an edited or truncated
``zarr.json``, a build running while evaluate reads, a store rebuilt under a reader.
docs/build.md lists every case.
"""
from __future__ import annotations

import json
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import SceneSpec

import ogmbench.data.store as store_module
from ogmbench.cli.main import main
from ogmbench.data.store import OgmStore, StoreError, StoreLock, lock_path, verify_store
from ogmbench.evaluation.evaluate import EvalConfig, evaluate
from baselines.last_frame import LastFrame

SCENES = {"a": SceneSpec(frames=40, split="test"), "b": SceneSpec(frames=40, split="test")}


def run_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def evaluate_cli(store: Path, out: Path, *extra):
    return run_cli("evaluate", "--model", "last-frame", "--store", store, "--out", out,
                   "--no-progress", *extra)


def assert_one_line_error(result, *needles) -> str:
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        f"an exception escaped: {result.exception!r}\n{result.output}"
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    lines = [ln for ln in result.output.splitlines() if ln.startswith("Error:")]
    assert len(lines) == 1, result.output
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def chunk(store: OgmStore, scene: str, index: int, key: str = "ogm") -> Path:
    """The file of chunk ``index`` (along T) of a 3-d array."""
    return Path(store.path) / "scenes" / scene / key / "c" / str(index) / "0" / "0"


def metrics_of(path: Path) -> dict:
    return json.loads(path.read_text())["metrics"]


@pytest.fixture()
def store(make_store) -> OgmStore:
    return make_store(SCENES)


@pytest.fixture(scope="module")
def clean_metrics(tmp_path_factory) -> dict:
    """last-frame's metrics on an undamaged copy of the store (the same synthetic seed)."""
    from conftest import write_synthetic_store

    root = tmp_path_factory.mktemp("clean")
    write_synthetic_store(root / "s.zarr", SCENES)
    result = evaluate_cli(root / "s.zarr", root / "r.json")
    assert result.exit_code == 0, result.output
    return metrics_of(root / "r.json")


# -- damaged chunks ---------------------------------------------------------------------------

def test_a_new_store_writes_every_chunk_with_a_checksum(store):
    meta = json.loads((Path(store.path) / "scenes/a/ogm/zarr.json").read_text())
    assert {"name": "zstd", "configuration": {"level": 0, "checksum": True}} in meta["codecs"]
    assert store.scene("a").has_checksums
    for key in store.scene("a").array_keys():
        assert store.scene("a").array(key).missing_chunks() == []


@pytest.mark.parametrize("damage", ["deleted", "3 bytes flipped", "truncated", "random bytes"])
def test_a_damaged_chunk_fails_evaluate_naming_scene_array_and_frames(store, tmp_path, damage):
    target = chunk(store, "b", 1)
    data = bytearray(target.read_bytes())
    if damage == "deleted":
        target.unlink()
    elif damage == "3 bytes flipped":
        for i in (len(data) // 3, len(data) // 2, 2 * len(data) // 3):
            data[i] ^= 0x5A
        target.write_bytes(bytes(data))
    elif damage == "truncated":
        target.write_bytes(bytes(data[:len(data) // 2]))
    else:
        target.write_bytes(np.random.default_rng(0).bytes(len(data)))
    result = evaluate_cli(Path(store.path), tmp_path / "r.json")
    line = assert_one_line_error(result, "scene 'b'", "array 'ogm'", "frames 16-31")
    assert ("missing chunk file" if damage == "deleted" else "damaged chunk") in line
    assert not (tmp_path / "r.json").exists()


def test_info_verify_names_a_deleted_and_a_bit_flipped_chunk(store, tmp_path):
    chunk(store, "a", 2).unlink()
    flipped = chunk(store, "b", 0)
    data = bytearray(flipped.read_bytes())
    data[len(data) // 2] ^= 1
    flipped.write_bytes(bytes(data))
    result = run_cli("info", store.path, "--verify")
    assert result.exit_code == 1, result.output
    damaged = [ln for ln in result.output.splitlines() if ln.startswith("damaged:")]
    assert len(damaged) == 2, result.output
    assert "scene 'a', array 'ogm', frames 32-39: missing chunk file" in damaged[0]
    assert "scene 'b', array 'ogm', frames 0-15: damaged chunk" in damaged[1]
    assert "2 damaged" in result.output
    assert_one_line_error(evaluate_cli(Path(store.path), tmp_path / "r.json"), "scene 'a'")
    clean = run_cli("info", OgmStore.open(Path(store.path)).path, "--verify")
    assert clean.exit_code == 1   # still damaged: verify never repairs or hides


def test_info_verify_passes_a_sound_store(store):
    result = run_cli("info", store.path, "--verify")
    assert result.exit_code == 0, result.output
    assert "0 damaged" in result.output and "note:" not in result.output


def test_an_edited_or_truncated_zarr_json_is_one_line(store, tmp_path):
    meta = Path(store.path) / "scenes/a/ogm/zarr.json"
    doc = json.loads(meta.read_text())
    doc["shape"] = [40, 32, 31]
    meta.write_text(json.dumps(doc))
    assert_one_line_error(evaluate_cli(Path(store.path), tmp_path / "r.json"),
                          "scenes/a/ogm/zarr.json", "shape (40, 32, 31)", "expected (40, 32, 32)")
    meta.write_text(json.dumps(doc)[:25])
    assert_one_line_error(evaluate_cli(Path(store.path), tmp_path / "r.json"),
                          "scenes/a/ogm/zarr.json", "unreadable array metadata")
    group = Path(store.path) / "scenes/b/zarr.json"
    group.write_text(group.read_text()[:10])
    assert_one_line_error(run_cli("info", store.path), "scenes/b/zarr.json",
                          "unreadable scene metadata")


def test_a_store_without_checksums_is_read_with_a_note_and_a_lost_chunk_still_caught(
        make_store, tmp_path, monkeypatch, clean_metrics):
    monkeypatch.setattr(store_module, "_ARRAY_OPTIONS", {})   # how stores were written before
    old = make_store(SCENES)
    for name in ("a", "b"):
        group = old.root["scenes"][name]
        del group.attrs["chunk_checksums"]
    monkeypatch.undo()
    result = evaluate_cli(Path(old.path), tmp_path / "r.json")
    assert result.exit_code == 0, result.output
    assert "note: 2 of the 2 scenes were built before chunk checksums" in result.output
    assert metrics_of(tmp_path / "r.json") == clean_metrics
    chunk(old, "a", 1).unlink()
    assert_one_line_error(evaluate_cli(Path(old.path), tmp_path / "r2.json"), "scene 'a'",
                          "missing chunk file")


# -- readers and the writer -------------------------------------------------------------------

def _blocked_on(lock: Path) -> bool:
    """True when some process waits in flock() on ``lock`` (Linux /proc/locks: ``->`` lines)."""
    inode = os.stat(lock).st_ino
    for line in Path("/proc/locks").read_text().splitlines():
        fields = line.split()
        if "->" in fields and fields[-3].rsplit(":", 1)[-1] == str(inode):
            return True
    return False


def test_evaluate_during_a_build_fails_at_once_naming_the_pid(store, tmp_path):
    with StoreLock(store.path):   # what build-grids holds while it writes
        t0 = time.perf_counter()
        result = evaluate_cli(Path(store.path), tmp_path / "r.json")
        seconds = time.perf_counter() - t0
    assert_one_line_error(result, "a build is writing this store", f"PID {os.getpid()}",
                          "--wait")
    assert seconds < 2.0
    assert not (tmp_path / "r.json").exists()


def test_evaluate_wait_scores_the_finished_build_exactly(store, make_store, tmp_path,
                                                         clean_metrics):
    """A build holds the store and replaces it with another build; an evaluate --wait started
    meanwhile scores the new build as a clean run does, not a mixture."""
    rebuilt = make_store(SCENES)           # the same content as the clean reference
    path = Path(store.path)
    holder = StoreLock(path).acquire()
    done = threading.Event()

    def build():   # once evaluate is waiting: delete the old build, write the new, release
        deadline = time.monotonic() + 60
        while not _blocked_on(lock_path(path)) and time.monotonic() < deadline:
            time.sleep(0.01)
        shutil.rmtree(path)
        shutil.copytree(rebuilt.path, path)
        holder.release()
        done.set()

    thread = threading.Thread(target=build)
    store.root["scenes"]["a"]["ogm"][0:16] = 0   # the old build differs from the new one
    thread.start()
    result = evaluate_cli(path, tmp_path / "r.json", "--wait")
    thread.join()
    assert done.is_set() and result.exit_code == 0, result.output
    assert metrics_of(tmp_path / "r.json") == clean_metrics


def test_a_build_never_starts_under_a_reader(sim_nuscenes_root, store):
    """Not even with --overwrite, which would delete what the reader reads."""
    path = Path(store.path)
    before = sorted(p.relative_to(path) for p in path.rglob("*"))
    with StoreLock(path, shared=True):   # an evaluate, a training or an info
        result = run_cli("build-grids", "--dataset", "nuscenes", "--dataroot",
                         sim_nuscenes_root, "--version", "v1.0-mini", "--out", path,
                         "--overwrite", "--no-progress", "--workers", "1")
    assert_one_line_error(result, "the store is being read")
    assert sorted(p.relative_to(path) for p in path.rglob("*")) == before


def test_train_during_a_build_fails_at_once_naming_the_pid(make_store, tmp_path):
    from ogmbench.grid import GridSpec

    path = Path(make_store({"tr": SceneSpec(frames=40, split="train")},
                           grid=GridSpec(32, 32, 1.0)).path)
    with StoreLock(path):
        result = run_cli("train", "--model", "prednet", "--store", path, "--out",
                         tmp_path / "run", "--max-steps", "1", "--no-progress")
    assert_one_line_error(result, "a build is writing this store", f"PID {os.getpid()}")
    assert not (tmp_path / "run").exists()


def test_a_store_rebuilt_under_a_reader_that_ignores_the_lock_is_never_scored(store, tmp_path,
                                                                              make_store):
    other = make_store({"c": SceneSpec(frames=40, split="test")})
    path = Path(store.path)

    class RebuildsTheStore(LastFrame):
        """Stands for a writer that does not honour the lock (another tool, an old version)."""
        calls = 0

        def predict(self, batch, horizon, num_samples=1):
            type(self).calls += 1
            if type(self).calls == 2:
                shutil.rmtree(path)
                shutil.copytree(other.path, path)
            return super().predict(batch, horizon, num_samples)

    with pytest.raises(StoreError, match="was rebuilt .* while it was being read"):
        evaluate(RebuildsTheStore(), path, EvalConfig(batch_size=4), out=tmp_path / "r.json",
                 progress=False)
    assert not (tmp_path / "r.json").exists()


def test_readers_share_the_lock_and_the_last_one_removes_the_file(store):
    first = StoreLock(store.path, shared=True).acquire()
    second = StoreLock(store.path, shared=True).acquire()
    with pytest.raises(StoreError, match="being read"):
        StoreLock(store.path).acquire()
    first.release()
    assert lock_path(store.path).exists()
    second.release()
    assert not lock_path(store.path).exists()
    with StoreLock(store.path):   # and a writer gets it again
        pass


def test_a_reader_of_a_mistyped_path_creates_no_lock_file(tmp_path):
    result = evaluate_cli(tmp_path / "typo.zarr", tmp_path / "r.json")
    assert_one_line_error(result, "not an ogmbench store")
    assert list(tmp_path.iterdir()) == []


def test_verify_store_counts_chunks(store):
    damage, counts = verify_store(store)
    assert damage == [] and counts["scenes"] == 2 and counts["scenes_without_checksums"] == 0
    assert counts["chunks"] == 2 * 3 * 3   # ogm, timestamp_us, ego_pose: 3 chunks of 16 each
