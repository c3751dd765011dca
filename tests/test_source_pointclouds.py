"""Point-cloud directory source: .bin / .pcd scans plus a poses CSV."""
from __future__ import annotations

import pickle
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ogmbench.data.sources.base import FrameError, SourceError, hash_split
from ogmbench.data.sources.pointclouds import PointCloudSource, parse_extrinsic, read_scan
from ogmbench.grid import GridSpec, apply_transform

HEADER = "timestamp,x,y,z,qw,qx,qy,qz\n"


def quat_wxyz(yaw: float) -> list[float]:
    x, y, z, w = Rotation.from_euler("z", yaw).as_quat()
    return [w, x, y, z]


def write_bin(path, pts: np.ndarray) -> None:
    """pts <n, k> float32 rows of (x, y, z, intensity[, ring])."""
    np.asarray(pts, "<f4").tofile(path)


def random_scan(rng, n=50, fields=4) -> np.ndarray:
    pts = rng.uniform(-20, 20, size=(n, fields)).astype(np.float32)
    pts[:, 2] = rng.uniform(0, 2, n)
    if fields == 5:  # the ring index of a 5-field scan is a whole beam number
        pts[:, 4] = rng.integers(0, 32, n)
    return pts


def write_csv(path, rows) -> None:
    with open(path, "w") as f:
        f.write(HEADER)
        for t, xyz, q in rows:
            f.write(f"{t},{xyz[0]},{xyz[1]},{xyz[2]},{q[0]},{q[1]},{q[2]},{q[3]}\n")


def test_bin_scans_matched_by_timestamp_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    d = tmp_path / "drive-1"
    d.mkdir()
    times = [1_632_412_345_100_000 + 100_000 * k for k in range(3)]
    scans = {t: random_scan(rng) for t in times}
    for t, pts in scans.items():
        write_bin(d / f"{t}.bin", pts)
    poses = {t: ([10.0 + k, -5.0, 0.5], quat_wxyz(0.1 * k)) for k, t in enumerate(times)}
    # rows out of order, plus a row no scan uses (a faster localizer): both fine
    write_csv(d / "poses.csv", [(t, *poses[t]) for t in reversed(times)]
              + [(times[0] + 50_000, [0, 0, 0], [1, 0, 0, 0])])
    src = PointCloudSource(str(d), sensor_height=1.5)
    (info,) = src.scenes()
    assert info.name == "drive-1" and info.split == hash_split("drive-1")
    sweeps = src.open_scene(info).sweeps()
    assert [s.timestamp_us for s in sweeps] == times
    for s in sweeps:
        t = s.timestamp_us
        # default: the scans are in the ego frame; sensor frame = ego frame raised by 1.5 m
        np.testing.assert_allclose(s.ego_from_sensor[:3, 3], [0, 0, 1.5])
        pts = s.load_points()
        assert pts.dtype == np.float32 and pts.shape == (4, 50)
        np.testing.assert_allclose(apply_transform(s.ego_from_sensor, pts), scans[t].T, atol=1e-5)
        expect = np.eye(4)
        expect[:3, :3] = Rotation.from_quat([*poses[t][1][1:], poses[t][1][0]]).as_matrix()
        expect[:3, 3] = poses[t][0]
        np.testing.assert_allclose(s.global_from_ego, expect, atol=1e-12)
        assert s.path.endswith(f"{t}.bin")
    # picklable config and loaders (the pipeline's worker processes open scenes themselves)
    assert pickle.loads(pickle.dumps(src)) == src
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(sweeps[0].points))(),
                                  sweeps[0].load_points())


def test_sorted_order_matching_extrinsic_seconds_and_five_fields(tmp_path):
    rng = np.random.default_rng(1)
    names = ["scan_2.pcd.bin", "scan_10.pcd.bin", "scan_1.pcd.bin"]   # natural order 1, 2, 10
    pts = {n: random_scan(rng, 30, fields=5) for n in names}
    for n in names:
        write_bin(tmp_path / n, pts[n])
    write_csv(tmp_path / "poses.csv",
              [("12.5", [0, 0, 0], [1, 0, 0, 0]), ("12.6", [1, 0, 0], [1, 0, 0, 0]),
               ("12.700001", [2, 0, 0], [1, 0, 0, 0])])
    src = PointCloudSource(str(tmp_path), timestamp_unit="s", bin_fields=5,
                           sensor_extrinsic="0.9, 0, 1.8, 0.7071068, 0, 0, -0.7071068")
    sweeps = src.open_scene(src.scenes()[0]).sweeps()
    assert [s.timestamp_us for s in sweeps] == [12_500_000, 12_600_000, 12_700_001]
    assert [s.path.split("/")[-1] for s in sweeps] == ["scan_1.pcd.bin", "scan_2.pcd.bin",
                                                       "scan_10.pcd.bin"]
    assert [s.global_from_ego[0, 3] for s in sweeps] == [0, 1, 2]
    # with an extrinsic the scans are in the sensor frame and are handed on unchanged
    np.testing.assert_array_equal(sweeps[2].load_points(), pts["scan_10.pcd.bin"].T)
    np.testing.assert_allclose(sweeps[0].ego_from_sensor[:3, 3], [0.9, 0, 1.8])
    np.testing.assert_allclose(sweeps[0].ego_from_sensor[:2, :2], [[0, 1], [-1, 0]], atol=1e-6)
    assert parse_extrinsic([1, 2, 3, 1, 0, 0, 0]) == (1, 2, 3, 1, 0, 0, 0)
    with pytest.raises(SourceError, match="7 numbers"):
        parse_extrinsic("1,2,3")
    with pytest.raises(SourceError, match="non-zero quaternion"):
        PointCloudSource(str(tmp_path), sensor_extrinsic=(0, 0, 0, 0, 0, 0, 0))


def test_scans_and_csv_rows_that_do_not_match_are_clear_errors(tmp_path):
    rng = np.random.default_rng(2)
    for n in ("a.bin", "b.bin", "c.bin"):
        write_bin(tmp_path / n, random_scan(rng))
    write_csv(tmp_path / "poses.csv", [(0, [0, 0, 0], [1, 0, 0, 0]), (1, [0, 0, 0], [1, 0, 0, 0])])
    src = PointCloudSource(str(tmp_path))
    with pytest.raises(SourceError, match=r"has 3 scans but .*poses\.csv has 2 pose rows"):
        src.open_scene(src.scenes()[0])
    with pytest.raises(SourceError, match=r"a\.bin: file name 'a' is not a timestamp"):
        PointCloudSource(str(tmp_path), match="timestamp").open_scene(src.scenes()[0])
    # timestamp names: a scan with no row near its time
    t = tmp_path / "t"
    t.mkdir()
    for ts in (1000, 2000):
        write_bin(t / f"{ts}.bin", random_scan(rng))
    write_csv(t / "poses.csv", [(1000, [0, 0, 0], [1, 0, 0, 0]), (2600, [0, 0, 0], [1, 0, 0, 0])])
    src = PointCloudSource(str(t), match="timestamp")
    with pytest.raises(SourceError, match=r"2000\.bin: no pose row .* within 500 us .*2600"):
        src.open_scene(src.scenes()[0])
    near = PointCloudSource(str(t), match="timestamp", match_tolerance_us=600)
    assert [s.timestamp_us for s in near.open_scene(src.scenes()[0]).sweeps()] == [1000, 2600]
    # auto: names that do not find their rows, with one row per scan, fall back to sorted order
    auto = PointCloudSource(str(t))
    assert [s.path[-8:] for s in auto.open_scene(src.scenes()[0]).sweeps()] == ["1000.bin",
                                                                              "2000.bin"]
    write_bin(t / "3000.bin", random_scan(rng))
    with pytest.raises(SourceError, match=r"no pose row .*3 scans, 2 pose rows"):
        auto.open_scene(src.scenes()[0])
    (t / "3000.bin").unlink()
    # order matching needs increasing row times
    write_csv(t / "poses.csv", [(2, [0, 0, 0], [1, 0, 0, 0]), (1, [0, 0, 0], [1, 0, 0, 0])])
    with pytest.raises(SourceError, match=r"line 3: timestamps must increase"):
        PointCloudSource(str(t), match="order").open_scene(src.scenes()[0])


@pytest.mark.parametrize("text, message", [
    ("", "is empty"),
    ("timestamp,x,y,z,qw,qx,qy\n", "lacks column.*qz"),
    (HEADER + "0,1,2,3,1,0,0,0\n5,1,2,x,1,0,0,0\n", r"line 3: expected numbers"),
    (HEADER + "0,1,2,3,1,0,0,0\n0,1,2,3,1,0,0,0\n", r"timestamp 0 us appears twice"),
    (HEADER + "0,1,2,3,0,0,0,0\n", r"line 2: quaternion has zero norm"),
    (HEADER, "no pose rows"),
])
def test_bad_poses_csv(tmp_path, text, message):
    write_bin(tmp_path / "0.bin", random_scan(np.random.default_rng(3)))
    (tmp_path / "poses.csv").write_text(text)
    src = PointCloudSource(str(tmp_path))
    with pytest.raises(SourceError, match=message):
        src.open_scene(src.scenes()[0])


def test_bad_scans_and_roots(tmp_path):
    bad = tmp_path / "short.bin"
    bad.write_bytes(b"\0" * 18)
    with pytest.raises(FrameError, match=r"short\.bin: 18 bytes is not a whole number of points "
                                         r"of 4 float32"):
        read_scan(bad)
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(FrameError, match=r"empty\.bin: empty scan"):
        read_scan(tmp_path / "empty.bin")
    with pytest.raises(FrameError, match="missing.bin"):
        read_scan(tmp_path / "missing.bin")
    with pytest.raises(SourceError, match=r"^pointclouds: .*nowhere is not a directory"):
        PointCloudSource(str(tmp_path / "nowhere")).scenes()
    (tmp_path / "none").mkdir()
    with pytest.raises(SourceError, match=r"no scans \(.bin, .pcd, .ply\) in .*none"):
        PointCloudSource(str(tmp_path / "none")).scenes()
    with pytest.raises(SourceError, match="bin_fields"):
        PointCloudSource(str(tmp_path), bin_fields=3)


def test_one_scene_per_subdirectory(tmp_path):
    rng = np.random.default_rng(4)
    for scene in ("run b", "run_a"):
        d = tmp_path / scene
        d.mkdir()
        write_bin(d / "100.bin", random_scan(rng))
        write_csv(d / "poses.csv", [(100, [0, 0, 0], [1, 0, 0, 0])])
    (tmp_path / "notes").mkdir()  # no scans: not a scene
    src = PointCloudSource(str(tmp_path), split="val")
    assert [(s.name, s.split) for s in src.scenes()] == [("run_b", "val"), ("run_a", "val")]
    assert all(len(src.open_scene(s).sweeps()) == 1 for s in src.scenes())
    with pytest.raises(SourceError, match="give poses_csv as a file name"):
        PointCloudSource(str(tmp_path), poses_csv=str(tmp_path / "run_a" / "poses.csv")
                         ).open_scene(src.scenes()[0])


def test_sweeps_feed_the_occupancy_pipeline(tmp_path):
    """Ego-frame scans (default): a wall 6 m ahead ends up occupied in front of the ego."""
    from ogmbench.data.occupancy import sweep_measurement
    from ogmbench.data.raycast import OCCUPIED

    ys, zs = np.meshgrid(np.linspace(-3, 3, 61), np.linspace(0.3, 2.0, 10))
    wall = np.stack([np.full(ys.size, 6.0), ys.ravel(), zs.ravel(), np.ones(ys.size)], axis=1)
    write_bin(tmp_path / "0.bin", wall)
    write_csv(tmp_path / "poses.csv", [(0, [0, 0, 0], [1, 0, 0, 0])])
    src = PointCloudSource(str(tmp_path), sensor_height=1.7)
    (sweep,) = src.open_scene(src.scenes()[0]).sweeps()
    grid = GridSpec()
    state, _ = sweep_measurement(sweep.load_points(), sweep.ego_from_sensor, grid)
    row, col, _ = grid.cells_from_ego(np.array([[6.1], [0.0]]))
    assert state[row[0], col[0]] == OCCUPIED
    assert (state == OCCUPIED).sum() >= 15


def test_pcd_written_with_open3d(tmp_path):
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(5)
    xyz = rng.uniform(-10, 10, (40, 3)).astype(np.float32)
    inten = rng.uniform(0, 1, (40, 1)).astype(np.float32)
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(xyz)
    pc.point.intensity = o3d.core.Tensor(inten)
    assert o3d.t.io.write_point_cloud(str(tmp_path / "000.pcd"), pc)
    assert o3d.t.io.write_point_cloud(str(tmp_path / "001.ply"), pc)
    write_csv(tmp_path / "poses.csv",
              [(0, [0, 0, 0], [1, 0, 0, 0]), (100, [1, 0, 0], [1, 0, 0, 0])])
    src = PointCloudSource(str(tmp_path), sensor_extrinsic=(0, 0, 1.8, 1, 0, 0, 0))
    sweeps = src.open_scene(src.scenes()[0]).sweeps()
    assert [s.timestamp_us for s in sweeps] == [0, 100]
    for s in sweeps:
        pts = s.load_points()
        np.testing.assert_allclose(pts[:3], xyz.T, atol=1e-6)
        np.testing.assert_allclose(pts[3], inten[:, 0], atol=1e-6)
    (tmp_path / "000.pcd").write_bytes(b"garbage")
    with pytest.raises(FrameError, match=r"000\.pcd: no points read"):
        sweeps[0].load_points()


def test_without_open3d_pcd_is_a_one_line_error_and_bin_still_works(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)   # import open3d -> ImportError
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "0.pcd").write_bytes(b"x")
    write_csv(tmp_path / "p" / "poses.csv", [(0, [0, 0, 0], [1, 0, 0, 0])])
    src = PointCloudSource(str(tmp_path / "p"))
    with pytest.raises(SourceError) as exc:
        src.open_scene(src.scenes()[0])
    msg = str(exc.value)
    assert "\n" not in msg and 'pip install -e ".[open3d]"' in msg and "0.pcd" in msg
    with pytest.raises(FrameError, match=r"0\.pcd: reading \.pcd/\.ply scans needs open3d"):
        read_scan(tmp_path / "p" / "0.pcd")
    (tmp_path / "b").mkdir()
    write_bin(tmp_path / "b" / "0.bin", random_scan(np.random.default_rng(6)))
    write_csv(tmp_path / "b" / "poses.csv", [(0, [0, 0, 0], [1, 0, 0, 0])])
    src = PointCloudSource(str(tmp_path / "b"))
    assert src.open_scene(src.scenes()[0]).sweeps()[0].load_points().shape == (4, 50)


def test_the_store_records_the_sensor_height_that_ran(tmp_path):
    """With an extrinsic the sensor height is its z (1.73), never the 1.8 default; the build
    record says the segmenter took its height from ego_from_sensor, each scene which one."""
    from ogmbench.data.build import BuildConfig
    from ogmbench.data.build_store import build_store
    from ogmbench.data.store import OgmStore

    ys, zs = np.meshgrid(np.linspace(-3, 3, 61), np.linspace(-1.4, 0.3, 10))
    wall = np.stack([np.full(ys.size, 6.0), ys.ravel(), zs.ravel(), np.ones(ys.size)], axis=1)
    d = tmp_path / "drive"
    d.mkdir()
    for k in range(3):
        write_bin(d / f"{k:06d}.bin", wall)
    write_csv(d / "poses.csv", [(k * 100_000, [0, 0, 0], [1, 0, 0, 0]) for k in range(3)])
    src = PointCloudSource(str(d), sensor_extrinsic="0, 0, 1.73, 1, 0, 0, 0")
    assert src.sensor_height == 1.73
    assert PointCloudSource(str(d)).sensor_height == 1.8
    with pytest.raises(SourceError, match="contradicts the sensor_extrinsic"):
        PointCloudSource(str(d), sensor_extrinsic="0, 0, 1.73, 1, 0, 0, 0", sensor_height=1.8)
    out = tmp_path / "s.zarr"
    build_store(src, out, BuildConfig(cameras=(), map_layers=()), workers=1, progress=False)
    store = OgmStore.open(out)
    assert store.attrs["source_config"]["sensor_height"] == 1.73
    assert store.attrs["build"]["occupancy"]["ground"]["origin_height"] == "ego_from_sensor"
    assert store.scene("drive").group.attrs["ground_origin_height_m"] == [1.73]
