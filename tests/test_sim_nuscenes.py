"""The simulator's nuScenes dataroot, read back with the real nuscenes-devkit."""
import math
import os

import cv2
import numpy as np
import pytest

from ogmbench.data.sim import labels as L
from ogmbench.data.sim.run import SimConfig, simulate
from ogmbench.grid import apply_transform, invert_transform, transform_matrix

SECONDS = 2.0
SCENES = 2


@pytest.fixture(scope="module")
def nusc(tmp_path_factory):
    from nuscenes.nuscenes import NuScenes

    root = str(tmp_path_factory.mktemp("ns") / "dataroot")
    simulate(SimConfig(out=root, scenes=SCENES, seconds=SECONDS, seed=3, workers=1, camera_width=192,
                       camera_height=108), progress=False)
    return NuScenes(version="v1.0-mini", dataroot=root, verbose=False)


def _chain(nusc, sd_token):
    sd = nusc.get("sample_data", sd_token)
    while sd["prev"]:
        sd = nusc.get("sample_data", sd["prev"])
    out = [sd]
    while sd["next"]:
        sd = nusc.get("sample_data", sd["next"])
        out.append(sd)
    return out


def test_tables_and_scenes(nusc):
    assert len(nusc.scene) == SCENES
    assert {c["name"] for c in nusc.category} >= {"flat.driveable_surface", "flat.sidewalk", "vehicle.car"}
    assert all(c["index"] == L.INDEX[c["name"]] for c in nusc.category)
    for log in nusc.log:
        assert log["location"] in ("boston-seaport", "singapore-onenorth", "singapore-queenstown",
                                   "singapore-hollandvillage")
    for sc in nusc.scene:
        assert sc["nbr_samples"] == int(SECONDS * 2) + 1
        assert "simulated" in sc["description"]


def test_lidar_chain_points_and_lidarseg(nusc):
    from nuscenes.utils.data_classes import LidarPointCloud

    for sc in nusc.scene:
        first = nusc.get("sample", sc["first_sample_token"])
        chain = _chain(nusc, first["data"]["LIDAR_TOP"])
        assert chain[0]["token"] == first["data"]["LIDAR_TOP"]
        assert len(chain) == int(SECONDS * 20) + 1
        ts = np.array([sd["timestamp"] for sd in chain])
        assert np.all(np.diff(ts) == 50_000)
        samples = {s["token"]: s for s in nusc.sample if s["scene_token"] == sc["token"]}
        for sd in chain:
            assert sd["sample_token"] in samples  # the chain never leaves its scene
            smp = samples[sd["sample_token"]]
            assert sd["filename"].startswith("samples/" if sd["is_key_frame"] else "sweeps/")
            if sd["is_key_frame"]:
                assert smp["timestamp"] == sd["timestamp"]
            else:  # a sweep points at the next sample in time
                assert smp["timestamp"] > sd["timestamp"]
                assert not smp["prev"] or samples[smp["prev"]]["timestamp"] < sd["timestamp"]
            pc = LidarPointCloud.from_file(os.path.join(nusc.dataroot, sd["filename"]))
            assert pc.points.shape[0] == 4 and pc.points.shape[1] > 5000
            labels = np.fromfile(_lidarseg_file(nusc, sd["token"]), dtype=np.uint8)
            assert len(labels) == pc.points.shape[1]
            raw = np.fromfile(os.path.join(nusc.dataroot, sd["filename"]), dtype=np.float32).reshape(-1, 5)
            assert raw[:, 4].min() >= 0 and raw[:, 4].max() <= 31
            assert 0 <= raw[:, 3].min() and raw[:, 3].max() <= 255


def _lidarseg_file(nusc, sd_token):
    rec = next(r for r in nusc.lidarseg if r["sample_data_token"] == sd_token)
    return os.path.join(nusc.dataroot, rec["filename"])


def _points_global(nusc, sd):
    raw = np.fromfile(os.path.join(nusc.dataroot, sd["filename"]), dtype=np.float32).reshape(-1, 5)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    ego_from_sensor = transform_matrix(cs["translation"], cs["rotation"])
    global_from_ego = transform_matrix(ep["translation"], ep["rotation"])
    return apply_transform(global_from_ego @ ego_from_sensor, raw[:, :3].T.astype(np.float64)), raw


def test_sensor_mounting(nusc):
    sd = nusc.get("sample_data", nusc.sample[0]["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    m = transform_matrix(cs["translation"], cs["rotation"])
    assert abs(cs["translation"][2] - 1.84) < 0.05
    assert abs(math.degrees(math.atan2(m[1, 0], m[0, 0])) + 90) < 1.0   # yawed -90 degrees
    raw = np.fromfile(os.path.join(nusc.dataroot, sd["filename"]), dtype=np.float32).reshape(-1, 5)
    elev = np.degrees(np.arctan2(raw[:, 2], np.hypot(raw[:, 0], raw[:, 1])))
    assert -31.0 < elev.min() < -30.0 and 10.0 < elev.max() < 11.0
    assert len(np.unique(raw[:, 4])) == 32


def test_ground_returns_on_ground_plane(nusc):
    for s in nusc.sample[:3]:
        sd = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
        pts, _ = _points_global(nusc, sd)
        lab = np.fromfile(_lidarseg_file(nusc, sd["token"]), dtype=np.uint8)
        ground = np.isin(lab, L.GROUND_CLASSES)
        assert ground.mean() > 0.2 and (~ground).sum() > 1000
        assert np.all(np.abs(pts[2, ground]) < 0.12), np.abs(pts[2, ground]).max()
        assert np.mean(pts[2, ~ground] > 0.3) > 0.5  # obstacles stand up from the ground
        assert {L.DRIVEABLE, L.SIDEWALK} <= set(np.unique(lab).tolist())


def test_box_points_lie_on_box_surface(nusc):
    checked = 0
    for s in nusc.sample:
        sd = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
        pts, _ = _points_global(nusc, sd)
        for ann_tok in s["anns"]:
            ann = nusc.get("sample_annotation", ann_tok)
            w, l, h = ann["size"]
            box_from_global = invert_transform(transform_matrix(ann["translation"], ann["rotation"]))
            local = apply_transform(box_from_global, pts)
            half = np.array([l / 2, w / 2, h / 2])[:, None]
            near = np.all(np.abs(local) <= half + 0.15, axis=0)
            if ann["num_lidar_pts"] < 5:
                continue
            depth = np.min(half - np.abs(local[:, near]), axis=0)  # distance inside to nearest face
            assert near.sum() >= 0.9 * ann["num_lidar_pts"]
            assert np.all(depth < 0.1), (ann["category_name"], depth.max())
            checked += 1
    assert checked >= 5


def test_annotations_instances(nusc):
    assert len(nusc.sample_annotation) > 10
    for inst in nusc.instance:
        a = nusc.get("sample_annotation", inst["first_annotation_token"])
        n = 1
        while a["next"]:
            b = nusc.get("sample_annotation", a["next"])
            assert b["prev"] == a["token"] and b["instance_token"] == inst["token"]
            a, n = b, n + 1
        assert n == inst["nbr_annotations"] and a["token"] == inst["last_annotation_token"]


def test_camera_front(nusc):
    for sc in nusc.scene:
        first = nusc.get("sample", sc["first_sample_token"])
        chain = _chain(nusc, first["data"]["CAM_FRONT"])
        assert len(chain) == int(SECONDS * 12) + 1
        cs = nusc.get("calibrated_sensor", chain[0]["calibrated_sensor_token"])
        K = np.array(cs["camera_intrinsic"])
        assert K.shape == (3, 3) and K[0, 2] == chain[0]["width"] / 2
        img = cv2.imread(os.path.join(nusc.dataroot, chain[0]["filename"]))
        assert img.shape == (chain[0]["height"], chain[0]["width"], 3)
        assert img.std() > 10  # not blank


def test_map_expansion_mask(nusc):
    from nuscenes.map_expansion.map_api import NuScenesMap

    for sc in nusc.scene:
        log = nusc.get("log", sc["log_token"])
        m = NuScenesMap(dataroot=nusc.dataroot, map_name=log["location"])
        assert m.json_obj["simulated"] is True
        s = nusc.get("sample", sc["first_sample_token"])
        ep = nusc.get("ego_pose", nusc.get("sample_data", s["data"]["LIDAR_TOP"])["ego_pose_token"])
        x, y = ep["translation"][:2]
        layers = ["drivable_area", "ped_crossing", "walkway", "stop_line", "lane"]
        mask = m.get_map_mask((x, y, 40.0, 40.0), 0.0, layers, (128, 128))
        assert mask.shape == (5, 128, 128)
        assert mask[0, 63:65, 63:65].all()           # the ego stands on drivable area
        assert mask[4, 63:65, 63:65].any()           # in a lane
        big = m.get_map_mask((x, y, 400.0, 400.0), 0.0, layers, (200, 200))
        assert big[2].any()                          # sidewalks along the road


def test_annotation_poses_equal_the_devkits_get_boxes(nusc):
    """build-grids' box interpolation (libm arithmetic) against the devkit's own get_boxes, on
    every LIDAR_TOP sample_data: key frames and the interpolated sweeps between them."""
    from ogmbench.data.sources.nuscenes import annotation_poses

    interpolated = 0
    for sd in nusc.sample_data:
        if sd["channel"] != "LIDAR_TOP":
            continue
        ours, theirs = annotation_poses(nusc, sd["token"]), nusc.get_boxes(sd["token"])
        assert [a["token"] for a, _, _ in ours] == [b.token for b in theirs]
        for (_, centre, q), box in zip(ours, theirs):
            qb = box.orientation.q * (1 if np.dot(q, box.orientation.q) >= 0 else -1)
            np.testing.assert_allclose(centre, box.center, rtol=0, atol=1e-9)
            np.testing.assert_allclose(q, qb, rtol=0, atol=1e-12)
        interpolated += not sd["is_key_frame"] and len(ours) > 0
    assert interpolated > 10


def test_devkit_lidarseg_calls_run(nusc, tmp_path):
    """The devkit finds a sweep's labels by its sample_data token, as in the real dataset."""
    import matplotlib

    matplotlib.use("Agg")
    lidar = [sd for sd in nusc.sample_data if sd["channel"] == "LIDAR_TOP"]
    assert all(nusc.get("lidarseg", sd["token"])["sample_data_token"] == sd["token"] for sd in lidar)
    key = next(sd for sd in lidar if sd["is_key_frame"])
    nusc.render_sample_data(key["token"], show_lidarseg=True, out_path=str(tmp_path / "ls.png"), verbose=False)
    nusc.render_pointcloud_in_image(key["sample_token"], show_lidarseg=True, out_path=str(tmp_path / "pc.png"),
                                    verbose=False)
    assert (tmp_path / "ls.png").stat().st_size > 0 and (tmp_path / "pc.png").stat().st_size > 0
    nusc.get_sample_lidarseg_stats(key["sample_token"], sort_by="count")
    counts = np.bincount(np.fromfile(os.path.join(nusc.dataroot, nusc.get("lidarseg", key["token"])["filename"]),
                                     np.uint8))
    assert counts.sum() == len(np.fromfile(os.path.join(nusc.dataroot, key["filename"]), np.float32)) // 5


def test_every_devkit_map_location_loads(nusc):
    from nuscenes.map_expansion.map_api import NuScenesMap, locations

    used = {nusc.get("log", s["log_token"])["location"] for s in nusc.scene}
    for name in locations:
        m = NuScenesMap(dataroot=nusc.dataroot, map_name=name)
        assert (len(m.drivable_area) > 0) == (name in used)


def test_devkit_egoposes_on_map_test_passes(nusc, monkeypatch):
    """The devkit's own map test (nuscenes/map_expansion/tests/test_all_maps.py): every ego pose
    of every scene on the drivable area of its location's map."""
    import unittest

    from nuscenes.map_expansion.tests.test_all_maps import TestAllMaps

    monkeypatch.setenv("NUSCENES", nusc.dataroot)
    result = unittest.TestResult()
    TestAllMaps("test_egoposes_on_map").run(result)
    assert result.testsRun == 1 and not result.failures and not result.errors, result.failures + result.errors
