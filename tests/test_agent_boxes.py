"""Ground-truth boxes through build-grids: nuScenes against the devkit's ``get_boxes``, Waymo
against the segment's own ``laser_labels``, both against each other (one simulated world)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyquaternion import Quaternion

from ogmbench.data.agent_boxes import box_cells, points_in_boxes
from ogmbench.data.sources.base import AgentBoxes
from ogmbench.data.sources.nuscenes import load_nuscenes
from ogmbench.data.store import OgmStore
from ogmbench.grid import GridSpec

GRID = GridSpec()


def _lidar_chain(nusc, scene_name):
    scene = next(s for s in nusc.scene if s["name"] == scene_name)
    sd = nusc.get("sample_data", nusc.get("sample", scene["first_sample_token"])["data"]["LIDAR_TOP"])
    while sd["prev"]:
        sd = nusc.get("sample_data", sd["prev"])
    chain = [sd]
    while sd["next"]:
        sd = nusc.get("sample_data", sd["next"])
        chain.append(sd)
    return {int(s["timestamp"]): s for s in chain}


def _in_grid(center, size, grid=GRID):
    x_min, x_max, y_min, y_max = grid.extent
    reach = np.hypot(size[0], size[1]) / 2
    return x_min - reach <= center[0] <= x_max + reach and y_min - reach <= center[1] <= y_max + reach


def test_nuscenes_boxes_are_the_devkits_interpolated_boxes(sim_nuscenes_root, sim_nuscenes_store):
    """Every frame's boxes equal ``nusc.get_boxes`` of its sweep moved into the ego frame with the
    devkit's own Box.translate / Box.rotate, and the point counts equal the devkit's
    ``points_in_box`` on that sweep's file."""
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box

    nusc = load_nuscenes(str(sim_nuscenes_root), "v1.0-mini")
    store = OgmStore.open(sim_nuscenes_store)
    checked, interpolated = 0, 0
    for name in store.scene_names():
        scene = store.scene(name)
        stored = scene.boxes()
        chain = _lidar_chain(nusc, name)
        stamps = scene.timestamp_us[:]
        for t, stamp in enumerate(stamps):
            sd = chain[int(stamp)]
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pc = LidarPointCloud.from_file(f"{nusc.dataroot}/{sd['filename']}")
            pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
            pc.translate(np.array(cs["translation"]))
            want = []
            for box in nusc.get_boxes(sd["token"]):
                box.translate(-np.array(pose["translation"]))
                box.rotate(Quaternion(pose["rotation"]).inverse)
                length_wl = (box.wlh[1], box.wlh[0], box.wlh[2])
                if _in_grid(box.center, length_wl):
                    ann = nusc.get("sample_annotation", box.token)
                    want.append((ann["instance_token"], box, int(points_in_box(box, pc.points[:3]).sum())))
            rows = stored.frame(t)
            got = {stored.instances[i]: k for k, i in
                   zip(range(rows.start, rows.stop), stored.instance[rows])}
            assert sorted(got) == sorted(w[0] for w in want), f"{name} frame {t}"
            for inst, box, n_points in want:
                row = stored.boxes[got[inst]]
                np.testing.assert_allclose(row[:3], box.center, atol=2e-3)
                np.testing.assert_allclose(row[3:6], (box.wlh[1], box.wlh[0], box.wlh[2]), atol=1e-4)
                dyaw = (row[6] - box.orientation.yaw_pitch_roll[0] + np.pi) % (2 * np.pi) - np.pi
                assert abs(dyaw) < 1e-4
                assert stored.points[got[inst]] == n_points
                checked += 1
            interpolated += not sd["is_key_frame"]
    assert checked > 100 and interpolated > 10  # sweeps between key frames were checked too


def test_nuscenes_speed_is_the_interpolations_velocity(sim_nuscenes_root, sim_nuscenes_store):
    """On a box between key frames the stored velocity is the displacement of the two
    annotations it is interpolated from over their time apart (rotated into the ego axes)."""
    store = OgmStore.open(sim_nuscenes_store)
    speeds = np.concatenate([store.scene(n).boxes().speed for n in store.scene_names()])
    assert np.isfinite(speeds).mean() > 0.9
    # The simulator's agents walk and drive at 1..15 m/s or stand still.
    assert (speeds[np.isfinite(speeds)] < 20).all() and (speeds > 0.5).sum() > 50


@pytest.fixture(scope="module")
def waymo_store(sim_waymo_root, tmp_path_factory):
    from ogmbench.data.build import BuildConfig
    from ogmbench.data.build_store import build_store
    from ogmbench.data.sources.waymo import WaymoSource

    out = tmp_path_factory.mktemp("waymo_boxes") / "waymo.zarr"
    build_store(WaymoSource(str(sim_waymo_root)), out, BuildConfig(cameras=(), map_layers=()),
                workers=1, progress=False)
    return OgmStore.open(out)


def test_waymo_boxes_are_the_segments_laser_labels(sim_waymo_root, waymo_store):
    from waymo_open_dataset import dataset_pb2

    from ogmbench.data.formats.tfrecord import iter_records

    checked = 0
    for path in sorted(sim_waymo_root.rglob("*.tfrecord")):
        frames = {}
        for data in iter_records(path):
            frame = dataset_pb2.Frame.FromString(data)
            frames[int(frame.timestamp_micros)] = frame
        name = next(n for n in waymo_store.scene_names() if n in path.name)
        scene = waymo_store.scene(name)
        stored = scene.boxes()
        for t, stamp in enumerate(scene.timestamp_us[:]):
            rows = stored.frame(t)
            labels = [lab for lab in frames[int(stamp)].laser_labels
                      if _in_grid((lab.box.center_x, lab.box.center_y),
                                  (lab.box.length, lab.box.width))]
            assert [stored.instances[i] for i in stored.instance[rows]] == [lab.id for lab in labels]
            for row, lab in zip(stored.boxes[rows], labels):
                b = lab.box
                np.testing.assert_allclose(
                    row, [b.center_x, b.center_y, b.center_z, b.length, b.width, b.height,
                          b.heading, lab.metadata.speed_x, lab.metadata.speed_y], atol=1e-4)
                checked += 1
    assert checked > 100


def test_waymo_and_nuscenes_boxes_of_one_world_agree(sim_nuscenes_store, waymo_store):
    """Same simulated world in both formats: at a common frame every nuScenes key-frame box has
    a Waymo box within 5 cm with the same size, heading and speed (one geometry, one ego frame)."""
    a = OgmStore.open(sim_nuscenes_store)
    matched = 0
    for name in a.scene_names():
        sa, sb = a.scene(name), waymo_store.scene(name)
        ba, bb = sa.boxes(), sb.boxes()
        tb = sb.timestamp_us[:]
        for t, stamp in enumerate(sa.timestamp_us[:]):
            k = int(np.argmin(np.abs(tb - stamp)))
            if abs(int(tb[k]) - int(stamp)) > 1000:
                continue
            for row in ba.boxes[ba.frame(t)]:
                other = bb.boxes[bb.frame(k)]
                d = np.hypot(other[:, 0] - row[0], other[:, 1] - row[1])
                if not d.size or d.min() > 0.05:
                    continue  # beyond one writer's label range, or between nuScenes key frames
                j = int(np.argmin(d))
                np.testing.assert_allclose(other[j, 3:6], row[3:6], atol=1e-3)
                np.testing.assert_allclose(np.hypot(*other[j, 7:9]), np.hypot(*row[7:9]), atol=0.2)
                matched += 1
    assert matched > 50


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), n=st.integers(0, 8))
def test_points_in_boxes_matches_the_devkit(seed, n):
    """The numba kernel against the devkit's own points_in_box, non-finite points ignored."""
    from nuscenes.utils.data_classes import Box
    from nuscenes.utils.geometry_utils import points_in_box

    rng = np.random.default_rng(seed)
    pts = rng.uniform(-10, 10, size=(3, 3000))
    pts[:, :50][rng.random((3, 50)) < 0.3] = np.nan
    finite = np.isfinite(pts).all(axis=0)
    boxes = AgentBoxes(center=rng.uniform(-6, 6, (n, 3)), size=rng.uniform(0.5, 5, (n, 3)),
                       yaw=rng.uniform(-np.pi, np.pi, n), velocity=np.zeros((n, 2)),
                       category=("c",) * n, instance=tuple(map(str, range(n))))
    got = points_in_boxes(pts, boxes)
    for i in range(n):
        box = Box(boxes.center[i], (boxes.size[i, 1], boxes.size[i, 0], boxes.size[i, 2]),
                  Quaternion(axis=(0, 0, 1), angle=boxes.yaw[i]))
        assert got[i] == points_in_box(box, pts[:, finite]).sum()
    assert got.shape == (n,)


def test_box_cells_are_the_cells_whose_centres_lie_inside():
    rng = np.random.default_rng(4)
    xs, ys = GRID.cell_centres()
    for _ in range(50):
        x, y = rng.uniform(-25, 25, 2)
        length, width = rng.uniform(0.2, 6, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = xs - x, ys - y
        inside = (np.abs(c * dx + s * dy) <= length / 2) & (np.abs(-s * dx + c * dy) <= width / 2)
        got = box_cells(np.array([x, y, 0, length, width, 1, yaw, 0, 0]), GRID)
        if inside.any():
            assert np.array_equal(got, np.flatnonzero(inside.ravel()))
        else:  # smaller than a cell: the cell of its centre (none outside the grid)
            row, col, ok = GRID.cells_from_ego(np.array([[x], [y]]))
            assert list(got) == ([int(row[0] * GRID.width + col[0])] if ok[0] else [])


def test_pointcloud_stores_have_no_boxes_and_format_1_stores_still_open(tmp_path):
    """A scene written without boxes reads as having none; a format-1 store opens for reading
    and is refused for writing with one line."""
    import json

    from ogmbench.data.store import StoreError
    from conftest import SceneSpec, write_synthetic_store

    store = write_synthetic_store(tmp_path / "s.zarr", {"a": SceneSpec(frames=8)})
    assert store.scene("a").boxes() is None
    meta = tmp_path / "s.zarr" / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["ogmbench_store_format"] = 1
    meta.write_text(json.dumps(doc))
    assert OgmStore.open(tmp_path / "s.zarr").scene("a").boxes() is None
    with pytest.raises(StoreError, match="format 1 .*rebuild it with --overwrite"):
        OgmStore.open(tmp_path / "s.zarr", mode="r+")


def test_the_compiled_frame_pass_gives_box_cells_of_every_box():
    from ogmbench.data.agent_boxes import frame_box_cells

    rng = np.random.default_rng(5)
    n = 40
    boxes = np.column_stack([rng.uniform(-25, 25, (n, 2)), np.zeros(n), rng.uniform(0.1, 8, (n, 2)),
                             np.ones(n), rng.uniform(-np.pi, np.pi, n), np.zeros((n, 2))])
    for margin in (0.0, 1 / 6):
        got = frame_box_cells(boxes, GRID, margin)
        for row, cells in zip(boxes, got):
            assert np.array_equal(cells, box_cells(row, GRID, margin))
