"""build-grids' fast paths give the bits of the code they replace.

Each fast path (the nuScenes boxes of a sweep gathered once per key frame and interpolated in
one compiled pass, the compiled plausibility pass, the compiled map lookup, the points counted
in boxes straight from the sensor frame, the camera's channel swap, the devkit imported without
scikit-learn) is checked here against the per-element code it replaced, kept in this file as the
reference, for exact equality; the boxes also against the devkit's own ``get_boxes`` / ``Box``.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from ogmbench import libm
from ogmbench.data.sources.base import SweepLimits, _check_sweep, _surely_plausible, check_sweep
from ogmbench.errors import FrameError
from ogmbench.grid import GridSpec, apply_transform, invert_transform, rotation_from_quaternion

GRID = GridSpec()


# --------------------------------------------------------------------------------------------
# nuScenes boxes
# --------------------------------------------------------------------------------------------

def reference_boxes_at(nusc, sample_data_token, global_from_ego):
    """The per-box code ``NuScenesSceneReader.boxes_at`` ran before (one annotation at a time
    through ``annotation_poses``, ``rotation_from_quaternion`` and ``box_velocity``)."""
    from ogmbench.data.sources.nuscenes import annotation_poses

    sd = nusc.get("sample_data", sample_data_token)
    sample = nusc.get("sample", sd["sample_token"])
    boxes = annotation_poses(nusc, sample_data_token)
    prev_by_instance, dt = {}, 0.0
    if sample["prev"] and not sd["is_key_frame"]:
        prev = nusc.get("sample", sample["prev"])
        dt = (sample["timestamp"] - prev["timestamp"]) * 1e-6
        for token in prev["anns"]:
            ann = nusc.get("sample_annotation", token)
            prev_by_instance[ann["instance_token"]] = ann
    ego_from_global = invert_transform(global_from_ego)
    rot = ego_from_global[:3, :3]
    n = len(boxes)
    centre_global, x_axis, v_global, size = (np.zeros((n, 3)) for _ in range(4))
    for i, (ann, centre, q_wxyz) in enumerate(boxes):
        centre_global[i] = centre
        x_axis[i] = rotation_from_quaternion(q_wxyz)[:, 0]
        w, length, h = ann["size"]
        size[i] = (length, w, h)
        before = prev_by_instance.get(ann["instance_token"])
        if before is not None and dt > 0:
            v_global[i] = (np.asarray(ann["translation"]) - np.asarray(before["translation"])) / dt
        else:
            v_global[i] = nusc.box_velocity(ann["token"])
    center = libm.matmul(centre_global, rot.T) + ego_from_global[:3, 3]
    heading = libm.matmul(x_axis, rot.T)
    yaw = libm.arctan2(heading[:, 1], heading[:, 0])
    velocity = libm.matmul(v_global, rot.T)[:, :2]
    return center, size, yaw, velocity, [a["instance_token"] for a, _, _ in boxes]


def _same_bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_boxes_of_every_sweep_equal_the_per_box_code_and_the_devkit(sim_nuscenes_root):
    from pyquaternion import Quaternion

    from ogmbench.data.sources.nuscenes import NuScenesSource

    source = NuScenesSource(str(sim_nuscenes_root), "v1.0-mini")
    nusc = source.nusc
    interpolated = 0
    for info in source.scenes():
        reader = source.open_scene(info)
        chain = {s["timestamp"]: s for s in reader._chain("LIDAR_TOP")}
        for sweep in reader.sweeps():
            sd = chain[sweep.timestamp_us]
            got = sweep.load_boxes()
            center, size, yaw, velocity, instance = reference_boxes_at(nusc, sd["token"],
                                                                       sweep.global_from_ego)
            assert list(got.instance) == instance
            for mine, theirs in ((got.center, center), (got.size, size), (got.yaw, yaw),
                                 (got.velocity, velocity)):
                assert _same_bits(mine, theirs), sd["token"]
            # and the devkit's own boxes, moved into the ego frame by its Box methods
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            for k, box in enumerate(nusc.get_boxes(sd["token"])):
                box.translate(-np.array(pose["translation"]))
                box.rotate(Quaternion(pose["rotation"]).inverse)
                np.testing.assert_allclose(got.center[k], box.center, rtol=0, atol=1e-6)
                np.testing.assert_allclose(got.size[k], box.wlh[[1, 0, 2]], rtol=0, atol=0)
                dyaw = (got.yaw[k] - box.orientation.yaw_pitch_roll[0] + np.pi) % (2 * np.pi) - np.pi
                assert abs(dyaw) < 1e-9
            interpolated += not sd["is_key_frame"] and len(got) > 0
    assert interpolated > 10


def _random_quaternions(rng, n):
    q = rng.normal(size=(n, 4)) * rng.uniform(0.2, 3.0, size=(n, 1))   # not unit: normalised inside
    return q


def test_interpolation_kernel_has_the_bits_of_np_interp_and_slerp(seed=7):
    from ogmbench.data.sources.nuscenes import interpolate_annotations, slerp_wxyz

    rng = np.random.default_rng(seed)
    n = 400
    q0 = _random_quaternions(rng, n)
    q1 = _random_quaternions(rng, n)
    q1[:60] = q0[:60] * rng.uniform(0.5, 2.0, size=(60, 1)) + rng.normal(scale=1e-3, size=(60, 4))  # lerp branch
    q1[60:90] = -q0[60:90]                                         # the other sign of one rotation
    q1[90:100] = q0[90:100]                                        # the same annotation twice
    c0 = rng.uniform(-2000, 2000, size=(n, 3))
    c1 = c0 + rng.normal(scale=3.0, size=(n, 3))
    c1[:20] = c0[:20]
    t0, t1 = 1_533_151_603_547_590, 1_533_151_604_047_590
    for t in (t0, t1, t0 + 1, t0 + 49_999, t0 + 250_000, t1 - 3):
        amount = (t - t0) / (t1 - t0)
        centre, q = interpolate_annotations(c0, c1, q0, q1, float(t), float(t0), float(t1), float(amount))
        want_c = np.array([[np.interp(t, [t0, t1], [a, b]) for a, b in zip(lo, hi)] for lo, hi in zip(c0, c1)])
        want_q = np.array([slerp_wxyz(a, b, amount) for a, b in zip(q0, q1)])
        assert _same_bits(centre, want_c), t
        assert _same_bits(q, want_q), t


def test_x_axes_have_the_bits_of_rotation_from_quaternion():
    from ogmbench.data.sources.nuscenes import quaternion_x_axes

    rng = np.random.default_rng(3)
    q = _random_quaternions(rng, 500) * 10.0 ** rng.uniform(-3, 3, size=(500, 1))
    want = np.array([rotation_from_quaternion(row)[:, 0] for row in q])
    assert _same_bits(quaternion_x_axes(q), want)
    with pytest.raises(ValueError, match="zero norm"):   # its checks too
        quaternion_x_axes(np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="4 finite numbers"):
        quaternion_x_axes(np.array([[np.nan, 0, 0, 1.0]]))


# --------------------------------------------------------------------------------------------
# points in boxes, straight from the sensor frame
# --------------------------------------------------------------------------------------------

def test_points_in_boxes_from_the_sensor_frame_equal_the_transform_route():
    from ogmbench.data.agent_boxes import ego_points_finite, points_in_boxes, points_in_boxes_sensor
    from ogmbench.data.sources.base import AgentBoxes
    from ogmbench.grid import transform_matrix

    rng = np.random.default_rng(5)
    ego_from_sensor = transform_matrix((0.94, 0.01, 1.84), (0.7071, 0.0012, -0.0009, 0.7071))
    n_boxes = 30
    center = np.column_stack([rng.uniform(-20, 20, n_boxes), rng.uniform(-20, 20, n_boxes),
                              rng.uniform(0, 2, n_boxes)])
    size = rng.uniform(0.5, 6, size=(n_boxes, 3))
    yaw = rng.uniform(-np.pi, np.pi, n_boxes)
    boxes = AgentBoxes(center, size, yaw, np.zeros((n_boxes, 2)), ("car",) * n_boxes,
                       tuple(str(i) for i in range(n_boxes)))
    # points in and around the boxes, many on their faces (where rounding decides)
    k = rng.integers(0, n_boxes, 20000)
    local = rng.uniform(-0.6, 0.6, size=(20000, 3)) * size[k]
    local[:5000, 0] = np.sign(local[:5000, 0]) * size[k[:5000], 0] / 2
    c, s = np.cos(yaw[k]), np.sin(yaw[k])
    ego = np.column_stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1],
                           local[:, 2]]) + center[k]
    sensor = apply_transform(invert_transform(ego_from_sensor), ego.T)
    points = np.vstack([sensor, rng.uniform(0, 255, (1, sensor.shape[1]))]).astype(np.float32)
    points[0, ::97] = np.nan
    points[2, ::131] = np.inf
    old_ego = apply_transform(ego_from_sensor, np.asarray(points, np.float64)[:3])
    finite = np.isfinite(old_ego).all(axis=0)
    assert _same_bits(ego_points_finite(points, ego_from_sensor), np.ascontiguousarray(old_ego[:, finite]))
    want = points_in_boxes(old_ego, boxes)
    assert want.sum() > 5000
    assert _same_bits(points_in_boxes_sensor(points, ego_from_sensor, boxes), want)
    assert _same_bits(points_in_boxes_sensor(points.astype(np.float64), ego_from_sensor, boxes), want)
    assert len(points_in_boxes_sensor(points, ego_from_sensor, AgentBoxes.empty())) == 0


# --------------------------------------------------------------------------------------------
# plausibility
# --------------------------------------------------------------------------------------------

def _limits():
    from ogmbench.data.sources.kitti import HDL64_LIMITS
    from ogmbench.data.sources.nuscenes import LIDAR_TOP_LIMITS
    from ogmbench.data.sources.pointclouds import SCAN_LIMITS
    from ogmbench.data.sources.waymo.range_image import WAYMO_LIMITS

    # and limits no float32 holds exactly, where NumPy's float32 comparison decides
    odd = SweepLimits(max_range_m=0.1, intensity=(0.1, 0.7), rings=3, ring_row=4)
    return [LIDAR_TOP_LIMITS, WAYMO_LIMITS, SCAN_LIMITS, HDL64_LIMITS, odd]


def _outcome(fn, pts, limits):
    try:
        fn(pts, "f.bin", limits)
    except FrameError as exc:
        return str(exc)
    return None


@pytest.mark.parametrize("limits", _limits(), ids=lambda l: f"{l.max_range_m:g}m")
def test_compiled_plausibility_pass_agrees_with_the_checks(limits):
    rng = np.random.default_rng(11)
    lo, hi = limits.intensity
    r = limits.max_range_m
    n = 500

    def sweep():
        xyz = rng.uniform(-r, r, size=(3, n))
        inten = rng.uniform(max(lo, -1e3), min(hi, 1e3), size=(1, n))
        ring = rng.integers(0, limits.rings or 32, size=(1, n)).astype(float)
        return np.vstack([xyz, inten, ring])

    f32 = np.float32
    faults = {
        "valid": lambda p: None,
        "one NaN coordinate": lambda p: p.__setitem__((1, 3), np.nan),
        "every xyz NaN": lambda p: p.__setitem__((slice(0, 3),), np.nan),
        "far": lambda p: p.__setitem__((2, 7), r * 1.5),
        "at the range limit": lambda p: p.__setitem__((0, 7), f32(r)),
        "just past the range limit": lambda p: p.__setitem__((0, 7), np.nextafter(f32(r), f32(np.inf))),
        "intensity inf": lambda p: p.__setitem__((3, 9), np.inf),
        "intensity NaN": lambda p: p.__setitem__((3, 9), np.nan),
        "intensity at the top": lambda p: p.__setitem__((3, 9), f32(hi) if np.isfinite(hi) else 1e30),
        "intensity below": lambda p: p.__setitem__((3, 9), np.nextafter(f32(lo), f32(-np.inf))),
        "ring too high": lambda p: p.__setitem__((4, 2), (limits.rings or 32)),
        "ring not whole": lambda p: p.__setitem__((4, 2), 1.5),
        "ring NaN": lambda p: p.__setitem__((4, 2), np.nan),
        "ring negative": lambda p: p.__setitem__((4, 2), -1.0),
    }
    fast_used = 0
    for name, fault in faults.items():
        for dtype in (np.float32, np.float64):
            base = sweep()
            fault(base)
            for pts in (base.astype(dtype), np.asfortranarray(base.astype(dtype)),
                        base.astype(dtype)[:4]):
                want = _outcome(_check_sweep, pts, limits)
                assert _outcome(check_sweep, pts, limits) == want, name
                if _surely_plausible(pts, limits):
                    assert want is None, name   # the fast path never passes a bad sweep
                    fast_used += 1
    assert fast_used > 10


def test_plausibility_of_an_empty_or_odd_sweep_is_unchanged():
    from ogmbench.data.sources.nuscenes import LIDAR_TOP_LIMITS

    for pts in (np.zeros((5, 0), np.float32), np.zeros((3, 10), np.float32), np.zeros((5, 4), np.int32),
                np.zeros((5, 4), ">f4")):
        assert _outcome(check_sweep, pts, LIDAR_TOP_LIMITS) == _outcome(_check_sweep, pts, LIDAR_TOP_LIMITS)


# --------------------------------------------------------------------------------------------
# map rasters, cameras
# --------------------------------------------------------------------------------------------

def reference_sample(raster, rotation, translation):
    """``MapRaster.sample`` as NumPy array expressions (the code the compiled pass replaced)."""
    r, t = rotation, translation
    gx = r[0, 0] * raster._cells_x + r[0, 1] * raster._cells_y + t[0]
    gy = r[1, 0] * raster._cells_x + r[1, 1] * raster._cells_y + t[1]
    col = np.floor((gx - raster.x0) / raster.grid.resolution).astype(np.int64)
    row = np.floor((gy - raster.y0) / raster.grid.resolution).astype(np.int64)
    n, rows, cols = raster.layers.shape
    inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    out = np.zeros((n, row.size), dtype=np.uint8)
    out[:, inside] = raster.layers[:, row[inside], col[inside]]
    return out.reshape(n, *raster.grid.shape)


def test_map_lookup_equals_the_numpy_expressions():
    from ogmbench.data.sources.map_raster import MapRaster

    rng = np.random.default_rng(2)
    for grid in (GRID, GridSpec(64, 96, 0.5)):
        layers = (rng.random((3, 260, 300)) < 0.4).astype(np.uint8)
        raster = MapRaster(layers, 1234.56789, -987.654321, grid)
        for _ in range(40):
            yaw = rng.uniform(-np.pi, np.pi)
            rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
            # some poses put part of the grid off the raster
            translation = np.array([raster.x0 + rng.uniform(-10, 110), raster.y0 + rng.uniform(-10, 95)])
            got = raster.sample(rotation, translation)
            assert _same_bits(got, reference_sample(raster, rotation, translation))
        pose = np.eye(4)
        pose[:2, 3] = raster.x0 + 50, raster.y0 + 40
        assert _same_bits(raster(pose), reference_sample(raster, pose[:2, :2], pose[:2, 3]))


def test_decode_rgb_gives_the_flipped_bgr_bytes(tmp_path):
    import cv2

    from ogmbench.data.sources.base import decode_rgb

    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 256, (225, 400, 3), dtype=np.uint8), (5, 5), 0)
    path = tmp_path / "im.jpg"
    cv2.imwrite(str(path), image)
    for reduce, flag in ((1, cv2.IMREAD_COLOR), (2, cv2.IMREAD_REDUCED_COLOR_2)):
        want = np.ascontiguousarray(cv2.imread(str(path), flag)[:, :, ::-1])
        assert _same_bits(decode_rgb(str(path), reduce, "im"), want)
        assert _same_bits(decode_rgb(path.read_bytes(), reduce, "im"), want)


# --------------------------------------------------------------------------------------------
# the devkit without scikit-learn
# --------------------------------------------------------------------------------------------

def test_the_devkit_is_imported_without_scikit_learn_and_still_gets_it_on_use():
    code = """
import sys
from ogmbench.data.sources.nuscenes import import_devkit
import_devkit()
from nuscenes.nuscenes import NuScenes
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.utils.splits import create_splits_scenes
assert "sklearn" not in sys.modules, "the devkit imported scikit-learn"
import nuscenes.nuscenes as devkit
d = devkit.sklearn.metrics.pairwise.euclidean_distances([[0.0, 0.0]], [[3.0, 4.0]])
assert float(d[0, 0]) == 5.0 and type(sys.modules["sklearn"]).__name__ == "module"
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
