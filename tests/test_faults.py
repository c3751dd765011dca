"""Fault injection through the CLI: nothing lost, nothing mixed, one line, no traceback.

Each test reproduces one defect found on the main branch before this module existed (the issue
"Nothing lost, nothing mixed, no traceback") and checks both the message and that no file was
lost. Raw data is a hard-linked copy of the session's simulated nuScenes dataroot (2 scenes of
4 s): a test that damages a file replaces it (unlink, write) so the shared original is never
touched. docs/build.md lists every case and what it gives.
"""
from __future__ import annotations

import errno
import hashlib
import json
import multiprocessing as mp
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from ogmbench.cli.main import main
from ogmbench.data.store import OgmStore
from tests.conftest import lidar_files, store_arrays

REPO = Path(__file__).resolve().parents[1]
SCENE_0 = "scene-sim00011-0000"   # the simulated dataroot's scenes (tests/conftest.py: seed 11)
FAST = ("--cameras", "none", "--map-layers", "none")


# ---------------------------------------------------------------------------------------------
# helpers (written against the documented layout, not imported, so that this module also runs
# against code that predates it and shows which defects that code has)
# ---------------------------------------------------------------------------------------------

def lock_path(out: Path) -> Path:
    """Where docs/build.md says a store's writer lock lives."""
    return out.with_name(out.name + ".lock")


def is_store(path: Path) -> bool:
    """A folder whose zarr.json carries the store marker attribute."""
    try:
        doc = json.loads((path / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    return "ogmbench_store_format" in doc.get("attributes", {})


def build(dataroot, out, *extra):
    return CliRunner().invoke(main, ["build-grids", "--dataset", "nuscenes", "--dataroot",
                                     str(dataroot), "--version", "v1.0-mini", "--out", str(out),
                                     "--workers", "1", "--no-progress", *extra])


def build_cmd(dataroot, out, *extra) -> list[str]:
    return [sys.executable, "-m", "ogmbench.cli.main", "build-grids", "--dataset", "nuscenes",
            "--dataroot", str(dataroot), "--version", "v1.0-mini", "--out", str(out),
            "--workers", "1", "--no-progress", *extra]


def assert_one_line_error(result, *needles, exit_code: int = 1) -> str:
    """The run failed with ``exit_code``, printed one ``Error:`` line holding every needle, and
    no traceback (CliRunner keeps an escaped exception in ``result.exception``)."""
    assert not isinstance(result.exception, Exception) or isinstance(result.exception, SystemExit), \
        f"an exception escaped: {result.exception!r}\n{result.output}"
    assert result.exit_code == exit_code, result.output
    lines = [ln for ln in result.output.splitlines() if ln.startswith("Error:")]
    assert len(lines) == 1, result.output
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def tree_digest(root: Path) -> dict:
    """relative path -> sha256 of every file under ``root`` (folders as None)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
    return out


def assert_same_arrays(a, b) -> None:
    got, want = store_arrays(a), store_arrays(b)
    assert got.keys() == want.keys()
    for key in want:
        assert got[key].dtype == want[key].dtype and got[key].tobytes() == want[key].tobytes(), key


def linked_copy(src: Path, dst: Path) -> Path:
    """A copy of ``src`` made of hard links (instant); replace, never edit, a file in it."""
    shutil.copytree(src, dst, copy_function=os.link)
    return dst


def replace_file(path: Path, data: bytes) -> None:
    path.unlink()
    path.write_bytes(data)


@pytest.fixture()
def dataroot(sim_nuscenes_root, tmp_path) -> Path:
    return linked_copy(sim_nuscenes_root, tmp_path / "raw" / "dataroot")


@pytest.fixture(scope="module")
def reference(sim_nuscenes_root, tmp_path_factory) -> dict:
    """Clean builds with the default options, and with FAST (no cameras, no maps)."""
    root = tmp_path_factory.mktemp("reference")
    refs = {}
    for key, extra in (("default", ()), ("fast", FAST)):
        out = root / f"{key}.zarr"
        result = build(sim_nuscenes_root, out, *extra)
        assert result.exit_code == 0, result.output
        refs[key] = out
    return refs


# ---------------------------------------------------------------------------------------------
# 1. data loss: --out that is not a store, or overlaps the dataroot
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("overwrite", [(), ("--overwrite",)], ids=["plain", "overwrite"])
@pytest.mark.parametrize("where, needle", [("equal", "is the dataroot"),
                                           ("inside", "is inside the dataroot"),
                                           ("containing", "contains the dataroot")])
def test_out_overlapping_the_dataroot_is_refused_and_nothing_is_lost(dataroot, where, needle,
                                                                     overwrite):
    out = {"equal": dataroot, "inside": dataroot / "samples" / "grids.zarr",
           "containing": dataroot.parent}[where]
    watched = dataroot.parent
    before = tree_digest(watched)
    result = build(dataroot, out, *overwrite)
    assert_one_line_error(result, needle, str(out))
    assert tree_digest(watched) == before


@pytest.mark.parametrize("overwrite", [(), ("--overwrite",)], ids=["plain", "overwrite"])
def test_a_copy_of_a_dataroot_as_out_is_left_intact(sim_nuscenes_root, tmp_path, overwrite):
    copy = linked_copy(sim_nuscenes_root, tmp_path / "copy")
    before = tree_digest(copy)
    result = build(sim_nuscenes_root, copy, *overwrite)
    assert_one_line_error(result, str(copy), "not an ogmbench store")
    assert tree_digest(copy) == before


@pytest.mark.parametrize("overwrite", [(), ("--overwrite",)], ids=["plain", "overwrite"])
def test_a_folder_of_unrelated_files_as_out_is_left_intact(sim_nuscenes_root, tmp_path,
                                                           overwrite):
    folder = tmp_path / "thesis"
    (folder / "chapters").mkdir(parents=True)
    (folder / "chapters" / "one.tex").write_text("\\chapter{One}\n")
    (folder / "zarr.json").write_text('{"zarr_format": 3, "node_type": "group", "attributes": {}}')
    before = tree_digest(folder)
    result = build(sim_nuscenes_root, folder, *overwrite)
    assert_one_line_error(result, str(folder), "not an ogmbench store")
    assert tree_digest(folder) == before


def test_out_naming_an_existing_file_is_one_line(sim_nuscenes_root, tmp_path):
    target = tmp_path / "notes.txt"
    target.write_text("keep me")
    assert_one_line_error(build(sim_nuscenes_root, target, "--overwrite"), str(target),
                          "existing file")
    assert target.read_text() == "keep me"


def test_overwrite_replaces_a_store_with_a_clean_build(sim_nuscenes_root, reference, tmp_path):
    out = tmp_path / "s.zarr"
    assert build(sim_nuscenes_root, out, "--decay", "0.5", *FAST).exit_code == 0
    result = build(sim_nuscenes_root, out, "--overwrite", *FAST)
    assert result.exit_code == 0, result.output
    assert_same_arrays(out, reference["fast"])
    assert OgmStore.open(out).attrs["build"]["fusion"]["decay"] == 0.9


# ---------------------------------------------------------------------------------------------
# 2. mixed stores: the writer lock, prepare_store races, recorded options
# ---------------------------------------------------------------------------------------------

def test_a_second_build_on_a_store_being_written_fails_at_once_and_the_store_stays_clean(
        sim_nuscenes_root, reference, tmp_path):
    """Build A holds the lock (it stops itself after its first scene, at a pause point, so the
    overlap is certain); build B, with --overwrite and other options, fails at once naming A's
    PID; A then goes on and the store equals a clean build."""
    out = tmp_path / "shared.zarr"
    paused = tmp_path / "paused.pid"
    env = {**os.environ, "OGMBENCH_PAUSE_AT": "build-scene-written",
           "OGMBENCH_PAUSE_FILE": str(paused)}
    a = subprocess.Popen(build_cmd(sim_nuscenes_root, out, *FAST), cwd=REPO, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lock = lock_path(out)
    deadline = time.time() + 120
    while not paused.exists():
        assert a.poll() is None and time.time() < deadline, "build A never reached the pause"
        time.sleep(0.02)
    assert int(paused.read_text()) == a.pid and lock.read_text().strip() == str(a.pid)
    try:
        b = subprocess.run(build_cmd(sim_nuscenes_root, out, "--overwrite", "--fusion",
                                     "log_odds", *FAST),
                           cwd=REPO, capture_output=True, text=True, timeout=120)
    finally:
        os.kill(a.pid, signal.SIGCONT)
    a_out, _ = a.communicate(timeout=300)
    assert a.returncode == 0, a_out
    assert b.returncode == 1, b.stdout + b.stderr
    errors = [ln for ln in b.stderr.splitlines() if ln.startswith("Error:")]
    assert len(errors) == 1 and "Traceback" not in b.stderr, b.stderr
    assert f"PID {a.pid}" in errors[0] and "another build" in errors[0]
    assert OgmStore.open(out).attrs["build"]["fusion"]["mode"] == "dempster_shafer"
    assert_same_arrays(out, reference["fast"])
    assert not lock.exists()  # released (and removed) by the process that held it


def _tiny_scans(root: Path) -> Path:
    """A pointclouds scene of 3 scans (for store tests that need a source but no grids)."""
    root.mkdir(parents=True)
    rng = np.random.default_rng(0)
    rows = ["timestamp,x,y,z,qw,qx,qy,qz"]
    for k in range(3):
        pts = np.column_stack([rng.uniform(-20, 20, (500, 3)),
                               rng.uniform(0, 1, 500)]).astype(np.float32)
        pts.tofile(root / f"{1_000_000 + 100_000 * k}.bin")
        rows.append(f"{1_000_000 + 100_000 * k},{k},0,0,1,0,0,0")
    (root / "poses.csv").write_text("\n".join(rows) + "\n")
    return root


def _prepare(args):
    """One process of the race: prepare_store with its own fusion mode, at the barrier."""
    scans, out, mode, barrier = args
    from ogmbench.data.build import BuildConfig
    from ogmbench.data.build_store import prepare_store
    from ogmbench.data.store import StoreError
    from ogmbench.data.fusion import FusionParams
    from ogmbench.data.sources.pointclouds import PointCloudSource

    config = BuildConfig(fusion=FusionParams(mode=mode), cameras=(), map_layers=())
    barrier.wait(timeout=60)  # both processes call prepare_store at the same moment
    try:
        prepare_store(PointCloudSource(scans), out, config, overwrite=True)
        return mode, "ok"
    except StoreError as exc:
        return mode, str(exc)


def test_prepare_store_called_at_once_by_two_processes_never_fails_or_mixes(tmp_path):
    scans = _tiny_scans(tmp_path / "scans")
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager, ctx.Pool(2) as pool:
        outcomes = []
        for attempt in range(5):
            out = tmp_path / f"race{attempt}.zarr"
            barrier = manager.Barrier(2)
            outcomes.append((out, pool.map(_prepare, [(scans, out, "dempster_shafer", barrier),
                                                      (scans, out, "log_odds", barrier)],
                                           chunksize=1)))
    for out, results in outcomes:
        ok = [mode for mode, status in results if status == "ok"]
        refused = [status for _, status in results if status != "ok"]
        assert ok, results
        assert all("another build is writing this store" in s for s in refused), results
        store = OgmStore.open(out)  # a whole store, attributes from one writer
        assert store.attrs["build"]["fusion"]["mode"] in ok
        assert json.loads((out / "zarr.json").read_text())["attributes"]["ogmbench_store_format"]


def test_resuming_with_another_dataroot_is_refused_listing_the_difference(
        sim_nuscenes_root, dataroot, tmp_path):
    out = tmp_path / "s.zarr"
    assert build(sim_nuscenes_root, out, "--scene", SCENE_0, *FAST).exit_code == 0
    line = assert_one_line_error(build(dataroot, out, *FAST), "source_config.dataroot",
                                 str(dataroot))
    assert "other options" in line
    line = assert_one_line_error(build(sim_nuscenes_root, out, "--fusion", "log_odds",
                                       "--grid-size", "64", *FAST),
                                 "build.fusion.mode", "build.grid.height")
    assert OgmStore.open(out).attrs["source_config"]["dataroot"] == str(sim_nuscenes_root)


# ---------------------------------------------------------------------------------------------
# 3. code execution on resume
# ---------------------------------------------------------------------------------------------

class _Payload:
    """Unpickling this creates the file it names: proof that code ran."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _tiny_training(make_store, tmp_path) -> tuple[str, Path]:
    from tests.conftest import SceneSpec
    from ogmbench.grid import GridSpec

    store = make_store({"tr": SceneSpec(frames=50, split="train"),
                        "va": SceneSpec(frames=40, split="val")}, grid=GridSpec(32, 32, 1.0))
    config = tmp_path / "cfg.json"
    config.write_text(json.dumps({
        "stack_sizes": [1, 4, 8], "r_stack_sizes": [1, 4, 8], "a_filt_sizes": [3, 3],
        "ahat_filt_sizes": [3, 3, 3], "r_filt_sizes": [3, 3, 3], "max_steps": 2,
        "batch_size": 2, "val_windows": 2, "val_every": 2, "checkpoint_every": 2,
        "num_threads": 1}))
    return str(store.path), config


def test_a_crafted_pickle_last_ckpt_does_not_execute_on_resume(make_store, tmp_path,
                                                              monkeypatch):
    import torch

    store, config = _tiny_training(make_store, tmp_path)
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    marker = tmp_path / "code-ran"
    torch.save({"state_dict": {}, "epoch": 0, "payload": _Payload(str(marker))},
               run / "checkpoints" / "last.ckpt")
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    result = CliRunner().invoke(main, ["train", "--model", "prednet", "--store", store,
                                       "--config", str(config), "--out", str(run), "--resume",
                                       "--no-progress"])
    assert_one_line_error(result, "last.ckpt", "refusing to unpickle")
    assert not marker.exists(), "the checkpoint's pickle ran code"


def test_lightning_resumes_with_weights_only_whatever_the_caller_passes(monkeypatch, tmp_path):
    import pytorch_lightning as pl

    from ogmbench.models.training import TrainRequest, lightning_trainer

    seen = {}
    monkeypatch.setattr(pl.Trainer, "fit", lambda self, *a, **kw: seen.update(kw))
    trainer = lightning_trainer(TrainRequest(model="m", store="s", out=str(tmp_path),
                                             accelerator="cpu", progress=False), tmp_path, 1)
    trainer.fit(None, ckpt_path="x.ckpt")
    assert seen["weights_only"] is True
    trainer.fit(None, ckpt_path="x.ckpt", weights_only=False)
    assert seen["weights_only"] is True


def test_a_real_lightning_checkpoint_still_resumes(make_store, tmp_path, monkeypatch):
    store, config = _tiny_training(make_store, tmp_path)
    run = tmp_path / "run"
    args = ["train", "--model", "prednet", "--store", store, "--config", str(config), "--out",
            str(run), "--no-progress"]
    first = CliRunner().invoke(main, args)
    assert first.exit_code == 0, first.output
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    again = CliRunner().invoke(main, args + ["--resume"])  # the same config, as resume asks
    assert again.exit_code == 0, again.output
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["resumed_from_step"] == 2 and summary["steps"] == 2


# ---------------------------------------------------------------------------------------------
# 4. garbage that passes: plausibility checks on sweeps
# ---------------------------------------------------------------------------------------------

def test_a_random_bytes_sweep_is_skipped_counted_and_named(dataroot, tmp_path):
    victim = lidar_files(dataroot)[7]
    size = victim.stat().st_size
    replace_file(victim, np.random.default_rng(4).bytes(size))
    result = build(dataroot, tmp_path / "s.zarr", *FAST)
    assert result.exit_code == 0, result.output
    assert "skipped: 1 x implausible sweep" in result.output
    assert str(victim) in result.output
    strict = build(dataroot, tmp_path / "strict.zarr", "--strict", *FAST)
    assert strict.exit_code == 3 and str(victim) in strict.output
    assert "Traceback" not in strict.output


@pytest.mark.parametrize("damage, reason", [
    (lambda p: p[:, :3].__setitem__(slice(None), np.nan), "no finite coordinate"),
    (lambda p: p[5].__setitem__(0, 1e6), "from the sensor"),
    (lambda p: p[5].__setitem__(3, 300.0), "intensities"),
    (lambda p: p[5].__setitem__(3, np.inf), "intensities"),
    (lambda p: p[5].__setitem__(4, 32.0), "ring indices"),
    (lambda p: p[5].__setitem__(4, 3.5), "ring indices"),
])
def test_each_plausibility_check_names_the_file(dataroot, damage, reason):
    from ogmbench.data.sources.base import FrameError
    from ogmbench.data.sources.nuscenes import read_lidar_points

    victim = lidar_files(dataroot)[3]
    good = read_lidar_points(str(victim))  # the undamaged sweep passes
    assert good.shape[0] == 4 and good.shape[1] > 100
    points = np.fromfile(victim, dtype=np.float32).reshape(-1, 5)
    damage(points)
    replace_file(victim, points.tobytes())
    with pytest.raises(FrameError, match=reason) as info:
        read_lidar_points(str(victim))
    assert str(victim) in str(info.value) and info.value.reason == "implausible"


def test_valid_sweeps_read_exactly_as_the_devkit_reads_them(sim_nuscenes_root):
    from nuscenes.utils.data_classes import LidarPointCloud

    from ogmbench.data.sources.nuscenes import read_lidar_points

    for path in lidar_files(sim_nuscenes_root)[:5]:
        ours, devkit = read_lidar_points(str(path)), LidarPointCloud.from_file(str(path)).points
        assert ours.dtype == devkit.dtype and np.array_equal(ours, devkit)


# ---------------------------------------------------------------------------------------------
# 5. one line where there was a traceback
# ---------------------------------------------------------------------------------------------

def test_a_huge_grid_is_refused_before_the_store_is_created(sim_nuscenes_root, tmp_path):
    out = tmp_path / "huge.zarr"
    assert_one_line_error(build(sim_nuscenes_root, out, "--grid-size", "100000"),
                          "--grid-size 100000", "GiB")
    assert not out.exists() and not lock_path(out).exists()


def test_a_read_only_file_system_is_one_line(sim_nuscenes_root, tmp_path, monkeypatch):
    import zarr

    real = zarr.open_group

    def read_only(store, *args, mode="a", **kwargs):
        if mode == "w":
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(store))
        return real(store, *args, mode=mode, **kwargs)

    monkeypatch.setattr("ogmbench.data.store.zarr.open_group", read_only)
    out = tmp_path / "s.zarr"
    assert_one_line_error(build(sim_nuscenes_root, out, *FAST), str(out),
                          "Read-only file system")


def test_a_full_disk_is_one_line_and_a_rerun_after_freeing_space_equals_a_clean_build(
        sim_nuscenes_root, reference, tmp_path, monkeypatch):
    import zarr

    real = zarr.Array.__setitem__
    calls = {"n": 0}

    def fills_up(self, key, value):
        calls["n"] += 1
        if calls["n"] > 10:  # 10 arrays per scene (5 of them boxes): the second does not fit
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(self, key, value)

    out = tmp_path / "s.zarr"
    with monkeypatch.context() as m:
        m.setattr(zarr.Array, "__setitem__", fills_up)
        line = assert_one_line_error(build(sim_nuscenes_root, out), str(out),
                                     "No space left on device")
    assert "rerun resumes" in line
    assert len(OgmStore.open(out).scene_names()) == 1
    again = build(sim_nuscenes_root, out)
    assert again.exit_code == 0 and "already complete: 1" in again.output, again.output
    assert_same_arrays(out, reference["default"])


def test_evaluate_with_an_unknown_device_is_a_usage_line(make_store):
    from tests.conftest import SceneSpec

    store = make_store({"a": SceneSpec(frames=40)})
    result = CliRunner().invoke(main, ["evaluate", "--model", "last-frame", "--store",
                                       str(store.path), "--device", "banana", "--no-progress"])
    assert_one_line_error(result, "--device", "banana", exit_code=2)


def test_simulate_waymo_without_the_protos_names_the_install_command(tmp_path, monkeypatch):
    for name in [m for m in sys.modules if m.startswith("waymo_open_dataset")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "waymo_open_dataset", None)  # import fails
    out = tmp_path / "segments"
    result = CliRunner().invoke(main, ["simulate", "--format", "waymo", "--out", str(out),
                                       "--scenes", "1", "--seconds", "1", "--workers", "1",
                                       "--no-progress"])
    assert_one_line_error(result, "pip install --no-deps waymo-open-dataset-tf-2-12-0==1.6.7")
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# 6. minor
# ---------------------------------------------------------------------------------------------

def test_a_truncated_sample_data_json_is_named(sim_nuscenes_root, tmp_path):
    root = linked_copy(sim_nuscenes_root, tmp_path / "dataroot")
    table = root / "v1.0-mini" / "sample_data.json"
    replace_file(table, table.read_bytes()[:1000])
    out = tmp_path / "s.zarr"
    assert_one_line_error(build(root, out), str(table))
    assert not out.exists()


def test_a_deleted_maps_folder_is_fine_without_map_layers(sim_nuscenes_root, reference,
                                                          tmp_path):
    root = linked_copy(sim_nuscenes_root, tmp_path / "dataroot")
    shutil.rmtree(root / "maps")
    out = tmp_path / "s.zarr"
    result = build(root, out, *FAST)
    assert result.exit_code == 0, result.output
    assert_same_arrays(out, reference["fast"])


def test_a_fatal_error_leaves_no_empty_store_behind(dataroot, tmp_path):
    shutil.rmtree(dataroot / "maps" / "expansion")
    out = tmp_path / "s.zarr"
    assert_one_line_error(build(dataroot, out, "--cameras", "none"), "map expansion")
    assert not out.exists() and not lock_path(out).exists()


def test_a_bad_scene_name_is_skipped_and_reported(sim_nuscenes_root, tmp_path):
    out = tmp_path / "s.zarr"
    result = build(sim_nuscenes_root, out, "--scene", SCENE_0, "--scene", "scene-nope", *FAST)
    assert result.exit_code == 3, result.output
    assert "failed scene scene-nope: not in the dataroot" in result.output
    assert "Traceback" not in result.output
    assert OgmStore.open(out).scene_names() == [SCENE_0]
    only_bad = tmp_path / "none.zarr"
    assert_one_line_error(build(sim_nuscenes_root, only_bad, "--scene", "scene-nope"),
                          "scene-nope", SCENE_0)
    assert not only_bad.exists()
    strict = tmp_path / "strict.zarr"
    assert_one_line_error(build(sim_nuscenes_root, strict, "--strict", "--scene", SCENE_0,
                                "--scene", "scene-nope"), "scene-nope")
    assert not strict.exists()


# ---------------------------------------------------------------------------------------------
# the error hierarchy
# ---------------------------------------------------------------------------------------------

def test_every_user_facing_error_is_an_ogmbench_error():
    from ogmbench import errors
    from ogmbench.evaluation import evaluate
    from ogmbench.evaluation import figures
    from ogmbench.models import registry as forecaster
    from ogmbench.evaluation import leaderboard
    from ogmbench.models import windows
    from ogmbench.data.formats import tfrecord
    from ogmbench.data.sim import run

    for cls in (errors.StoreError, errors.SourceError, errors.FrameError, errors.BuildError,
                errors.TrainingError, forecaster.ForecasterError, forecaster.CheckpointError,
                windows.WindowError, leaderboard.LeaderboardError, figures.FigureError,
                evaluate.ResultsFormatError, run.SimulationError, tfrecord.TFRecordError):
        assert issubclass(cls, errors.OgmbenchError), cls


def test_the_cli_shows_a_bug_with_its_traceback():
    import click

    from ogmbench.cli._user_errors import user_errors
    from ogmbench.errors import StoreError

    with pytest.raises(click.ClickException, match="^first line$"):
        with user_errors():
            raise StoreError("first line\nsecond line")
    with pytest.raises(ValueError, match="a bug"):
        with user_errors():
            raise ValueError("a bug")


def test_a_bug_while_processing_a_sweep_is_not_counted_as_an_unreadable_sweep(
        sim_nuscenes_root, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise ValueError("an internal bug")

    monkeypatch.setattr("ogmbench.data.build.sweep_measurement", broken)
    result = build(sim_nuscenes_root, tmp_path / "s.zarr", *FAST)
    assert isinstance(result.exception, ValueError) and "an internal bug" in str(result.exception)
    assert "unreadable sweep" not in result.output
    assert not is_store(tmp_path / "s.zarr")
