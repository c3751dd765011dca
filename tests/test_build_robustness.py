"""build-grids under faults: bad files, bad arguments, kill -9, resuming, Ray."""
from __future__ import annotations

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


def build_cli(dataroot, out, *extra):
    return CliRunner().invoke(main, ["build-grids", "--dataset", "nuscenes", "--dataroot",
                                     str(dataroot), "--version", "v1.0-mini", "--out", str(out),
                                     "--workers", "1", "--no-progress", *extra])


@pytest.fixture()
def dataroot_copy(sim_nuscenes_root, tmp_path) -> Path:
    """A private copy of the simulated dataroot that a test may damage."""
    dst = tmp_path / "dataroot"
    shutil.copytree(sim_nuscenes_root, dst)
    return dst


def test_faulty_sweeps_are_skipped_counted_and_named(dataroot_copy, tmp_path):
    files = lidar_files(dataroot_copy)
    truncated, missing, nan_sweep = files[5], files[9], files[12]
    data = truncated.read_bytes()
    truncated.write_bytes(data[: len(data) - 7])
    missing.unlink()
    points = np.fromfile(nan_sweep, dtype=np.float32).reshape(-1, 5)
    points[:25, :3] = np.nan
    points.tofile(nan_sweep)
    out = build_cli(dataroot_copy, tmp_path / "s.zarr")
    assert out.exit_code == 0, out.output
    assert "skipped: 2 x unreadable sweep" in out.output
    assert str(truncated) in out.output and "not a whole number" in out.output
    assert str(missing) in out.output and "missing" in out.output
    assert "dropped points: 25 x non-finite" in out.output
    strict = build_cli(dataroot_copy, tmp_path / "strict.zarr", "--strict")
    assert strict.exit_code == 3 and "failed scene" in strict.output
    assert "Traceback" not in strict.output


@pytest.mark.parametrize("args, message", [
    (["--version", "v9.9"], "no nuScenes version 'v9.9'"),
    (["--workers", "0"], "--workers"),
    (["--grid-size", "127"], "--grid-size"),
])
def test_bad_arguments_give_one_line_errors(sim_nuscenes_root, tmp_path, args, message):
    runner = CliRunner()
    base = ["build-grids", "--dataset", "nuscenes", "--dataroot", str(sim_nuscenes_root),
            "--version", "v1.0-mini", "--out", str(tmp_path / "s.zarr"), "--no-progress"]
    out = runner.invoke(main, base + args)
    assert out.exit_code in (1, 2) and message in out.output
    assert "Traceback" not in out.output


def test_not_a_nuscenes_dataroot(tmp_path):
    root = tmp_path / "root"  # --out beside it: an --out inside the dataroot is refused
    (root / "v1.0-mini").mkdir(parents=True)
    (root / "v1.0-mini" / "scene.json").write_text("[]")
    out = build_cli(root, tmp_path / "s.zarr")
    assert out.exit_code == 1 and "not a readable nuScenes dataroot" in out.output
    out = build_cli(tmp_path / "nowhere", tmp_path / "s.zarr")
    assert out.exit_code == 1 and "dataroot is not a directory" in out.output


def test_rerun_skips_complete_scenes_and_never_touches_them(sim_nuscenes_root, dataroot_copy, tmp_path):
    out = tmp_path / "s.zarr"
    assert build_cli(dataroot_copy, out).exit_code == 0
    before = store_arrays(out)
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    # Damage the raw data; a rerun must not rebuild (or corrupt) complete scenes.
    for f in lidar_files(dataroot_copy)[:10]:
        f.write_bytes(b"junk")
    again = build_cli(dataroot_copy, out)
    assert again.exit_code == 0 and "already complete: 2" in again.output
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == mtimes
    after = store_arrays(out)
    assert before.keys() == after.keys() and all(np.array_equal(before[k], after[k]) for k in before)
    other = CliRunner().invoke(main, ["build-grids", "--dataset", "nuscenes", "--dataroot",
                                      str(dataroot_copy), "--version", "v1.0-mini", "--out",
                                      str(out), "--decay", "0.8", "--no-progress"])
    assert other.exit_code == 1 and "other options" in other.output


def test_kill_9_mid_build_then_rerun_equals_an_uninterrupted_build(sim_nuscenes_root, tmp_path):
    reference = tmp_path / "reference.zarr"
    assert build_cli(sim_nuscenes_root, reference).exit_code == 0
    killed = tmp_path / "killed.zarr"
    cmd = [sys.executable, "-m", "ogmbench.cli.main", "build-grids", "--dataset", "nuscenes", "--dataroot",
           str(sim_nuscenes_root), "--version", "v1.0-mini", "--out", str(killed), "--workers", "1",
           "--no-progress"]
    # The build stops itself once the first scene's arrays are all written, before the scene is
    # marked complete (a pause point, so the kill lands there on any machine), and is killed.
    paused = tmp_path / "paused.pid"
    env = {**os.environ, "OGMBENCH_PAUSE_AT": "scene-before-complete",
           "OGMBENCH_PAUSE_FILE": str(paused)}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                            cwd=Path(__file__).resolve().parents[1])
    deadline = time.time() + 120
    while not paused.exists():
        assert proc.poll() is None and time.time() < deadline, "the build never reached the pause"
        time.sleep(0.02)
    assert int(paused.read_text()) == proc.pid
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    store = OgmStore.open(killed)
    assert store.scene_names() == []                        # nothing complete ...
    assert len(store.scene_names(complete_only=False)) == 1  # ... one scene written but not marked
    out = build_cli(sim_nuscenes_root, killed)
    assert out.exit_code == 0, out.output
    ref, got = store_arrays(reference), store_arrays(killed)
    assert ref.keys() == got.keys()
    for key in ref:
        assert np.array_equal(ref[key], got[key]), key


def test_ray_executor_on_a_local_instance(sim_nuscenes_root, tmp_path):
    pytest.importorskip("ray")
    ray_out = tmp_path / "ray.zarr"
    out = CliRunner().invoke(main, ["build-grids", "--dataset", "nuscenes", "--dataroot",
                                    str(sim_nuscenes_root), "--version", "v1.0-mini", "--out",
                                    str(ray_out), "--executor", "ray", "--workers", "2",
                                    "--no-progress"])
    assert out.exit_code == 0, out.output
    serial = tmp_path / "serial.zarr"
    assert build_cli(sim_nuscenes_root, serial).exit_code == 0
    a, b = store_arrays(ray_out), store_arrays(serial)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_info_prints_splits_and_size(sim_nuscenes_store):
    out = CliRunner().invoke(main, ["info", str(sim_nuscenes_store)])
    assert out.exit_code == 0
    assert "frames" in out.output and "size on disk" in out.output
    bad = CliRunner().invoke(main, ["info", "/nonexistent.zarr"])
    assert bad.exit_code == 1 and "not an ogmbench store" in bad.output


def test_pointclouds_dataset_through_the_cli(tmp_path):
    """Any robot: .bin scans in the ego frame plus a poses CSV, built like the datasets."""
    from ogmbench.bench.synthetic import synthetic_sweep
    from ogmbench.grid import apply_transform

    scans = tmp_path / "robot" / "run1"
    scans.mkdir(parents=True)
    rows = ["timestamp,x,y,z,qw,qx,qy,qz"]
    for k in range(12):
        sweep = synthetic_sweep(n_points=8_000, seed=k)
        ego = apply_transform(sweep.ego_from_sensor, sweep.points[:3].astype(np.float64))
        pts = np.vstack([ego, sweep.points[3:4]]).T.astype(np.float32)  # N x 4, ego frame
        stamp = 1_000_000 + 100_000 * k
        pts.tofile(scans / f"{stamp}.bin")
        rows.append(f"{stamp},{0.5 * k},0,0,1,0,0,0")
    (scans / "poses.csv").write_text("\n".join(rows) + "\n")
    out = CliRunner().invoke(main, ["build-grids", "--dataset", "pointclouds", "--dataroot",
                                    str(scans), "--sensor-height", "1.84", "--out",
                                    str(tmp_path / "s.zarr"), "--cameras", "none",
                                    "--map-layers", "none", "--workers", "1", "--no-progress"])
    assert out.exit_code == 0, out.output
    store = OgmStore.open(tmp_path / "s.zarr")
    (name,) = store.scene_names()
    scene = store.scene(name)
    assert scene.num_frames == 12 and scene.camera is None and scene.map is None
    p = scene.ogm[-1] / 255.0
    assert (p < 0.2).mean() > 0.2 and (p >= 0.85).sum() > 50


def test_corrupt_tfrecord_record_is_skipped_counted_and_named(sim_waymo_root, tmp_path):
    from ogmbench.data.formats.tfrecord import iter_records

    root = tmp_path / "segments"
    shutil.copytree(sim_waymo_root, root)
    segment = sorted(root.glob("*.tfrecord"))[0]
    data = bytearray(segment.read_bytes())
    # Flip one byte inside the data of the 5th record: its data CRC no longer matches.
    offset = 0
    for _ in range(4):
        length = int.from_bytes(data[offset:offset + 8], "little")
        offset += 8 + 4 + length + 4
    data[offset + 12 + 100] ^= 0xFF
    segment.write_bytes(bytes(data))
    with pytest.raises(Exception):
        list(iter_records(str(segment)))
    out = CliRunner().invoke(main, ["build-grids", "--dataset", "waymo", "--dataroot", str(root),
                                    "--out", str(tmp_path / "w.zarr"), "--cameras", "FRONT",
                                    "--workers", "1", "--no-progress"])
    assert out.exit_code == 0, out.output
    assert "skipped: 1 x unreadable sweep" in out.output
    assert segment.name in out.output and "Traceback" not in out.output


@pytest.mark.parametrize("bad", ["../etc", "a/b", "", ".hidden", "x..y", "a\\b", "a" * 200])
def test_scene_names_are_validated_before_they_become_paths(bad, sim_nuscenes_store):
    from ogmbench.data.store import StoreError, validate_scene_name

    with pytest.raises(StoreError):
        validate_scene_name(bad)
    out = CliRunner().invoke(main, ["visualize", str(sim_nuscenes_store), "--scene", bad or "''",
                                    "--out", "/tmp/never.png"])
    assert out.exit_code != 0 and "Traceback" not in out.output


def test_valid_scene_names_pass():
    from ogmbench.data.store import safe_scene_name, validate_scene_name

    assert validate_scene_name("scene-0103") == "scene-0103"
    assert safe_scene_name("segment 12/../x") == "segment_12___x"
