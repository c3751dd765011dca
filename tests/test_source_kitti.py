"""KITTI odometry / SemanticKITTI source (``--dataset kitti``) and ``bench ground --dataset kitti``,
on a hand-made three-scan sequence: a flat road patch and a wall ahead."""
from __future__ import annotations

import json
import pickle
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from ogmbench.cli.main import main
from ogmbench.data.sources import open_source
from ogmbench.data.sources.base import FrameError, SourceError, hash_split
from ogmbench.data.sources.kitti import DEFAULT_SENSOR_HEIGHT, KittiSource, read_labels
from ogmbench.data.store import OgmStore, uint8_to_probability
from ogmbench.grid import GridSpec, invert_transform

GRID = GridSpec()
#: velodyne (x forward, y left, z up) -> camera (x right, y down, z forward), KITTI's axes,
#: with the lever arm of KITTI's sequence-00 calibration.
R_CAM_FROM_VELO = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_CAM_FROM_VELO = np.array([-0.012, -0.054, -0.292])
WALL_X0 = 10.1      # the wall's distance ahead of the velodyne at scan 0 (m; off cell edges)
STEP = 0.5          # forward motion per scan (m)
ROAD, BUILDING = 40, 50


def tr_matrix(rotation=R_CAM_FROM_VELO, translation=T_CAM_FROM_VELO) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rotation, translation
    return m


def row12(m: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(m)[:3].reshape(-1))


def scene_points(x_wall: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """(<n, 4> float32 x, y, z, reflectance in the velodyne frame, <n> uint32 labels): a road
    patch on the ground plane z = -height from 1.5 m to the wall, and the wall at x_wall."""
    xs, ys = np.meshgrid(np.arange(1.5, x_wall - 0.3, 0.2), np.arange(-3.0, 3.01, 0.2))
    road = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, -height), np.full(xs.size, 0.3)], 1)
    ys, zs = np.meshgrid(np.arange(-4.0, 4.01, 0.1), np.linspace(-height + 0.2, 1.0, 12))
    wall = np.stack([np.full(ys.size, x_wall), ys.ravel(), zs.ravel(), np.full(ys.size, 0.6)], 1)
    pts = np.vstack([road, wall]).astype("<f4")
    labels = np.concatenate([np.full(len(road), ROAD, np.uint32),
                             np.full(len(wall), BUILDING | (7 << 16), np.uint32)])  # instance 7
    return pts, labels.astype("<u4")


def make_kitti(root, sequence="00", height=DEFAULT_SENSOR_HEIGHT, tr=None, scans=3):
    """A KITTI-layout sequence: scans, calib (P0..P3 and Tr), poses (camera frame), times and
    labels. The car drives STEP metres forward (camera z) per scan towards a static wall."""
    tr = tr_matrix() if tr is None else tr
    d = root / "sequences" / sequence
    (d / "velodyne").mkdir(parents=True)
    (d / "labels").mkdir()
    p = "7.188560e+02 0 6.071928e+02 0 0 7.188560e+02 1.852157e+02 0 0 0 1 0"
    (d / "calib.txt").write_text("".join(f"P{k}: {p}\n" for k in range(4)) + f"Tr: {row12(tr)}\n")
    poses, times = [], []
    for i in range(scans):
        pts, labels = scene_points(WALL_X0 - STEP * i, height)
        pts.tofile(d / "velodyne" / f"{i:06d}.bin")
        labels.tofile(d / "labels" / f"{i:06d}.label")
        cam = np.eye(4)
        cam[2, 3] = STEP * i          # forward in the camera frame is +z
        poses.append(row12(cam))
        times.append(f"{0.1 * i:.6e}")
    (d / "poses.txt").write_text("\n".join(poses) + "\n")
    (d / "times.txt").write_text("\n".join(times) + "\n")
    return d


def build(root, out, *extra):
    return CliRunner().invoke(main, ["build-grids", "--dataset", "kitti", "--dataroot", str(root),
                                     "--out", str(out), "--cameras", "none", "--map-layers", "none",
                                     "--workers", "1", "--no-progress", *extra])


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    make_kitti(root)
    return root


@pytest.fixture(scope="module")
def built(kitti_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("stores") / "k.zarr"
    res = build(kitti_root, out)
    assert res.exit_code == 0, res.output
    return out, res


# ----- the source ------------------------------------------------------------------------------
def test_scenes_sweeps_and_lazy_points(kitti_root):
    src = open_source("kitti", str(kitti_root))
    assert isinstance(src, KittiSource) and src.sensor_height == DEFAULT_SENSOR_HEIGHT
    (info,) = src.scenes()
    assert info.name == "kitti-00" and info.split == hash_split("kitti-00")
    reader = src.open_scene(info)
    sweeps = reader.sweeps()
    assert [s.timestamp_us for s in sweeps] == [0, 100_000, 200_000]
    assert reader.camera_images("CAM_FRONT") == [] and reader.map_rasterizer(GRID, ("x",)) is None
    for i, s in enumerate(sweeps):
        pts = s.load_points()
        want, labels = scene_points(WALL_X0 - STEP * i, DEFAULT_SENSOR_HEIGHT)
        assert pts.dtype == np.float32 and pts.shape == (4, len(want))
        np.testing.assert_array_equal(pts, want.T)           # handed on in the velodyne frame
        np.testing.assert_allclose(s.ego_from_sensor, np.array(
            [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, DEFAULT_SENSOR_HEIGHT], [0, 0, 0, 1]]))
        assert s.boxes is None and s.path.endswith(f"{i:06d}.bin")
        sem = read_labels(reader.label_paths[i], pts.shape[1])
        np.testing.assert_array_equal(sem, labels & 0xFFFF)   # instance bits dropped
        assert set(np.unique(sem)) == {ROAD, BUILDING}
    # picklable config and loaders (worker processes open scenes themselves)
    assert pickle.loads(pickle.dumps(src)) == src
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(sweeps[1].points))(),
                                  sweeps[1].load_points())


def test_sequence_selection_and_splits(tmp_path):
    for seq in ("00", "08", "11"):
        make_kitti(tmp_path, seq, scans=1)
    assert [s.name for s in KittiSource(str(tmp_path)).scenes()] == ["kitti-00", "kitti-08", "kitti-11"]
    assert [s.name for s in KittiSource(str(tmp_path), sequences="8, 0").scenes()] == ["kitti-00", "kitti-08"]
    assert [s.split for s in KittiSource(str(tmp_path), split="semantickitti").scenes()] == \
        ["train", "val", "test"]
    assert {s.split for s in KittiSource(str(tmp_path), split="val").scenes()} == {"val"}
    with pytest.raises(SourceError, match=r"sequence\(s\) 05 not in .*found 00, 08, 11"):
        KittiSource(str(tmp_path), sequences=("05",)).scenes()
    with pytest.raises(SourceError, match="split must be one of"):
        KittiSource(str(tmp_path), split="training")
    with pytest.raises(SourceError, match="sensor_height must be a number > 0"):
        KittiSource(str(tmp_path), sensor_height=-1.0)
    with pytest.raises(SourceError, match="has no sequences/ folder"):
        KittiSource(str(tmp_path / "sequences")).scenes()


def test_camera_poses_become_lidar_and_ego_poses(tmp_path):
    """Independent of the source's formula: camera +z (forward) is ego +x, camera +x (right) is
    ego -y, camera +y (down) is ego -z, and a turn to the right about the camera's y axis (down)
    is a negative yaw about the ego's z axis (up), whatever Tr's lever arm."""
    theta = 0.3
    d = make_kitti(tmp_path, scans=4)
    cams = [np.eye(4) for _ in range(4)]
    cams[1][2, 3] = 1.0                                              # 1 m forward
    cams[2][:3, 3] = (1.0, 2.0, 0.0)                                 # 1 m right, 2 m down
    cams[3][:3, :3] = Rotation.from_euler("y", theta).as_matrix()    # x -> -z: turning right
    (d / "poses.txt").write_text("\n".join(row12(c) for c in cams) + "\n")
    h = 1.6
    src = KittiSource(str(tmp_path), sensor_height=h)
    s = src.open_scene(src.scenes()[0]).sweeps()
    g0 = s[0].global_from_ego
    # scan 0: the camera frame of scan 0 is the identity, the global frame the velodyne's at scan
    # 0, so the ego (on the ground) sits h below the global origin
    np.testing.assert_allclose(g0, np.diag([1.0, 1, 1, 1]) + np.array(
        [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, -h], [0, 0, 0, 0]]), atol=1e-12)
    rel = [invert_transform(g0) @ x.global_from_ego for x in s]
    np.testing.assert_allclose(rel[1][:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rel[1][:3, 3], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(rel[2][:3, 3], [0.0, -1.0, -2.0], atol=1e-12)
    yaw = np.arctan2(rel[3][1, 0], rel[3][0, 0])
    assert yaw == pytest.approx(-theta, abs=1e-12)
    np.testing.assert_allclose(rel[3][2, :3], [0, 0, 1], atol=1e-12)   # a pure yaw
    # the velodyne turns about the camera, Tr's lever arm away: its position moves accordingly
    lever = T_CAM_FROM_VELO                              # the velodyne origin in the camera frame
    cam_pos = cams[3][:3, :3] @ lever                    # ... at scan 3, in the camera-0 frame
    velo_pos = R_CAM_FROM_VELO.T @ (cam_pos - T_CAM_FROM_VELO)   # ... in the velodyne-0 frame
    assert np.linalg.norm(velo_pos) > 0.05
    np.testing.assert_allclose(rel[3][:3, 3], velo_pos, atol=1e-12)


def test_truncated_scan_and_bad_files_are_named(tmp_path):
    d = make_kitti(tmp_path)
    scan = d / "velodyne" / "000001.bin"
    scan.write_bytes(scan.read_bytes()[:-5])
    src = KittiSource(str(tmp_path))
    sweeps = src.open_scene(src.scenes()[0]).sweeps()
    with pytest.raises(FrameError, match=r"000001\.bin: \d+ bytes is not a whole number of points"):
        sweeps[1].load_points()
    sweeps[0].load_points()
    far = np.array([[300.0, 0, 0, 0.5]], "<f4")
    far.tofile(d / "velodyne" / "000002.bin")
    with pytest.raises(FrameError, match=r"000002\.bin: implausible sweep"):
        sweeps[2].load_points()
    (d / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(SourceError, match=r"calib\.txt has no 'Tr:' line"):
        src.scenes()
    shutil.rmtree(tmp_path / "sequences")
    make_kitti(tmp_path)
    (d / "times.txt").write_text("0.0\n0.1\n0.2\n0.3\n")
    with pytest.raises(SourceError, match=r"times\.txt has 4 times but .* has 3 scans"):
        src.scenes()
    (d / "poses.txt").unlink()
    with pytest.raises(SourceError, match=r"poses\.txt is missing"):
        src.scenes()


# ----- through the CLI: the grid, the recorded options, bad input --------------------------------
def test_build_grids_wall_occupied_road_free(built):
    out, res = built
    store = OgmStore.open(out)
    assert store.attrs["source"] == "kitti"
    (name,) = store.scene_names()
    scene = store.scene(name)
    assert name == "kitti-00" and scene.num_frames == 3 and scene.camera is None
    np.testing.assert_allclose(scene.ego_pose[2][:3, 3], [2 * STEP, 0, -DEFAULT_SENSOR_HEIGHT],
                               atol=1e-9)
    p = uint8_to_probability(np.asarray(scene.ogm[-1]))
    x_wall = WALL_X0 - 2 * STEP                           # the wall in the last frame's ego frame
    xs, ys = GRID.cell_centres()
    wall = (np.abs(xs - x_wall) < GRID.resolution / 2) & (np.abs(ys) < 3.5)
    road = (xs > 4.0) & (xs < x_wall - 1.0) & (np.abs(ys) < 2.0)
    assert wall.sum() >= 15 and road.sum() >= 100
    print(f"wall cells p >= 0.85: {(p[wall] >= 0.85).mean():.3f}; road cells p < 0.2: "
          f"{(p[road] < 0.2).mean():.3f}")
    assert (p[wall] >= 0.85).mean() >= 0.9
    assert (p[road] < 0.2).mean() >= 0.95
    beyond = (xs > x_wall + 2.0) & (xs < x_wall + 6.0) & (np.abs(ys) < 2.0)
    assert np.all((p[beyond] >= 0.2) & (p[beyond] < 0.85))  # behind the wall: unknown


def test_store_records_the_sensor_height_used(built, kitti_root, tmp_path):
    out, _ = built
    assert OgmStore.open(out).attrs["source_config"]["sensor_height"] == DEFAULT_SENSOR_HEIGHT
    out2 = tmp_path / "h.zarr"
    res = build(kitti_root, out2, "--sensor-height", "1.95", "--sequences", "0")
    assert res.exit_code == 0, res.output
    config = OgmStore.open(out2).attrs["source_config"]
    assert config["sensor_height"] == 1.95 and config["sequences"] == ["00"]
    assert config["dataroot"] == str(kitti_root.resolve())
    pose = OgmStore.open(out2).scene("kitti-00").ego_pose[0]
    assert pose[2, 3] == pytest.approx(-1.95)                 # the height used for the poses too
    info = CliRunner().invoke(main, ["info", str(out2)])
    assert info.exit_code == 0, info.output
    printed = json.loads(info.output[: info.output.rindex("}") + 1])
    assert printed["source_config"]["sensor_height"] == 1.95
    # the build options say where the segmenter's height comes from, not GroundParams' default,
    # and the scene records the height that ran
    assert printed["build"]["occupancy"]["ground"]["origin_height"] == "ego_from_sensor"
    assert OgmStore.open(out2).scene("kitti-00").group.attrs["ground_origin_height_m"] == [1.95]
    assert '"sensor_height": 1.95' in info.output


def test_truncated_scan_is_a_counted_named_skip(kitti_root, tmp_path):
    root = tmp_path / "k"
    shutil.copytree(kitti_root, root)
    scan = root / "sequences" / "00" / "velodyne" / "000001.bin"
    scan.write_bytes(scan.read_bytes()[:-5])
    res = build(root, tmp_path / "t.zarr")
    assert res.exit_code == 0, res.output
    assert "skipped: 1 x unreadable sweep" in res.output
    assert "skipped: 1 x frame dropped (its sweep unreadable)" in res.output
    assert "000001.bin" in res.output and "not a whole number of points" in res.output
    assert OgmStore.open(tmp_path / "t.zarr").scene("kitti-00").num_frames == 2


def test_poses_one_line_short_is_one_line_error(kitti_root, tmp_path):
    root = tmp_path / "k"
    shutil.copytree(kitti_root, root)
    poses = root / "sequences" / "00" / "poses.txt"
    poses.write_text("\n".join(poses.read_text().splitlines()[:-1]) + "\n")
    res = build(root, tmp_path / "p.zarr")
    assert res.exit_code != 0 and "Traceback" not in res.output
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr
    assert "poses.txt" in lines[0] and "2 poses" in lines[0] and "3 scans" in lines[0]
    assert not (tmp_path / "p.zarr").exists()


def test_kitti_only_options_are_refused_elsewhere(tmp_path):
    res = CliRunner().invoke(main, ["build-grids", "--dataset", "pointclouds", "--dataroot",
                                    str(tmp_path), "--out", str(tmp_path / "o.zarr"),
                                    "--sequences", "00"])
    assert res.exit_code == 2 and "--sequences" in res.output


# ----- bench ground --dataset kitti ----------------------------------------------------------------
def test_bench_ground_kitti_scores_road_as_ground(kitti_root):
    res = CliRunner().invoke(main, ["bench", "ground", "--dataset", "kitti", "--dataroot",
                                    str(kitti_root), "--sequences", "00"])
    assert res.exit_code == 0, res.output
    out = res.output
    assert "precision" in out and "recall" in out and "F1" in out
    assert "40 road" in out and "72 terrain" in out and "not scored: 0 unlabeled, 1 outlier" in out
    try:
        import pypatchworkpp  # noqa: F401
    except ImportError:
        assert "patchworkpp: not installed" in out
    else:
        assert "\npatchworkpp " in out
    res = CliRunner().invoke(main, ["bench", "ground", "--dataset", "kitti", "--dataroot",
                                    str(kitti_root), "--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)["ground"]["kitti"]
    assert r["sweeps"] == 3 and r["scenes"] == ["kitti-00"] and r["skipped"] == 0
    m = r["methods"]["ogmbench"]
    n_road = sum(int((scene_points(WALL_X0 - STEP * i, DEFAULT_SENSOR_HEIGHT)[1] == ROAD).sum())
                 for i in range(3))
    # every road point is scored (none within the 1 m minimum range), and the bands add up
    assert m["all"]["ground_points"] == n_road
    assert sum(b["ground_points"] for b in m["bands"].values()) == n_road
    assert m["bands"]["0-10"]["ground_points"] > 0.9 * n_road and m["bands"][">50"]["ground_points"] == 0
    assert m["all"]["ground_recall"] >= 0.95 and m["all"]["ground_precision"] >= 0.95
    assert m["all"]["ground_f1"] >= 0.95 and m["class_correct"]["road"] >= 0.95
    assert m["class_correct"]["building"] >= 0.9


def test_bench_ground_kitti_bad_input(tmp_path):
    res = CliRunner().invoke(main, ["bench", "ground", "--dataset", "kitti"])
    assert res.exit_code == 2 and "--dataroot" in res.output
    res = CliRunner().invoke(main, ["bench", "ground", "--dataset", "kitti", "--dataroot",
                                    str(tmp_path)])
    assert res.exit_code == 1 and "no sequences/ folder" in res.output and "Traceback" not in res.output
    d = make_kitti(tmp_path, scans=1)
    shutil.rmtree(d / "labels")
    res = CliRunner().invoke(main, ["bench", "ground", "--dataset", "kitti", "--dataroot",
                                    str(tmp_path)])
    assert res.exit_code == 1 and "no SemanticKITTI labels" in res.output
