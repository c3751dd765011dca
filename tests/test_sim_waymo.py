"""The simulator's Waymo segments, read with our TFRecord reader and waymo_open_dataset.dataset_pb2."""
import math
import zlib

import cv2
import numpy as np
import pytest

from ogmbench.data.formats.tfrecord import TFRecordError, iter_records
from ogmbench.data.sim.run import SimConfig, simulate

dataset_pb2 = pytest.importorskip("waymo_open_dataset.dataset_pb2")


@pytest.fixture(scope="module")
def segment(tmp_path_factory):
    out = tmp_path_factory.mktemp("waymo")
    simulate(SimConfig(out=str(out), format="waymo", scenes=1, seconds=1.0, seed=5, workers=1,
                       camera_width=192, camera_height=108), progress=False)
    files = sorted(out.glob("*.tfrecord"))
    assert len(files) == 1
    frames = [dataset_pb2.Frame.FromString(r) for r in iter_records(files[0])]
    return files[0], frames


def _matrix(blob):
    m = dataset_pb2.MatrixFloat.FromString(zlib.decompress(blob))
    return np.array(m.data, np.float32).reshape(list(m.shape.dims))


def _points(frame):
    """Range image -> world points, by the recipe in docs/sources.md (independent of the writer)."""
    calib = next(c for c in frame.context.laser_calibrations if c.name == dataset_pb2.LaserName.TOP)
    laser = next(l for l in frame.lasers if l.name == dataset_pb2.LaserName.TOP)
    ri = _matrix(laser.ri_return1.range_image_compressed)
    H, W, _ = ri.shape
    ext = np.array(calib.extrinsic.transform).reshape(4, 4)
    incl = np.array(calib.beam_inclinations)[::-1]            # row 0 is the highest beam
    az = ((W - np.arange(W) - 0.5) / W * 2 - 1) * math.pi - math.atan2(ext[1, 0], ext[0, 0])
    E, A = np.meshgrid(incl, az, indexing="ij")
    r = ri[..., 0]
    ok = r > 0
    p = np.stack([r * np.cos(E) * np.cos(A), r * np.cos(E) * np.sin(A), r * np.sin(E), np.ones_like(r)], -1)[ok]
    pose = np.array(frame.pose.transform).reshape(4, 4)
    return (pose @ ext @ p.T)[:3], (ext @ p.T)[:3], ri


def test_frames_and_context(segment):
    _, frames = segment
    assert len(frames) == 11
    ts = np.array([f.timestamp_micros for f in frames])
    assert np.all(np.diff(ts) == 100_000)                         # 10 Hz
    f0 = frames[0]
    calib = f0.context.laser_calibrations[0]
    assert calib.name == dataset_pb2.LaserName.TOP and len(calib.beam_inclinations) == 64
    assert len(f0.map_features) > 0 and all(len(f.map_features) == 0 for f in frames[1:])
    kinds = {f.WhichOneof("feature_data") for f in f0.map_features}
    assert {"lane", "road_edge"} <= kinds
    img = cv2.imdecode(np.frombuffer(f0.images[0].image, np.uint8), cv2.IMREAD_COLOR)
    assert f0.images[0].name == dataset_pb2.CameraName.FRONT and img.shape == (108, 192, 3)


def test_range_image_geometry(segment):
    _, frames = segment
    for fr in frames[::5]:
        world, vehicle, ri = _points(fr)
        assert ri.shape == (64, 2650, 4)
        assert (ri[..., 0] > 0).mean() > 0.5
        # the lowest beams see the ground plane around the car: z = 0 in the world
        low = world[:, np.abs(world[2]) < 0.1]
        assert low.shape[1] > 0.2 * world.shape[1]
        assert world[2].min() > -0.12
        # every labelled box holds points near its surface
        for lab in fr.laser_labels:
            b = lab.box
            c, s = math.cos(b.heading), math.sin(b.heading)
            dx, dy = vehicle[0] - b.center_x, vehicle[1] - b.center_y
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            lz = vehicle[2] - b.center_z
            inside = (np.abs(lx) < b.length / 2 + 0.1) & (np.abs(ly) < b.width / 2 + 0.1) & (np.abs(lz) < b.height / 2 + 0.1)
            assert inside.sum() >= 0.9 * lab.num_lidar_points_in_box


def test_reader_checks_crc(segment, tmp_path):
    path, _ = segment
    raw = bytearray(path.read_bytes())
    raw[100] ^= 0xFF
    bad = tmp_path / "bad.tfrecord"
    bad.write_bytes(bytes(raw))
    with pytest.raises(TFRecordError, match=r"bad\.tfrecord: data CRC mismatch in record at byte offset 0"):
        list(iter_records(bad))


@pytest.fixture(scope="module")
def segment_all(tmp_path_factory):
    out = tmp_path_factory.mktemp("waymo_all")
    simulate(SimConfig(out=str(out), format="waymo", scenes=1, seconds=1.0, seed=2, workers=1,
                       camera_width=192, camera_height=108, lasers="all"), progress=False)
    files = sorted(out.glob("*.tfrecord"))
    return out, [dataset_pb2.Frame.FromString(r) for r in iter_records(files[0])]


def _int_matrix(blob):
    m = dataset_pb2.MatrixInt32.FromString(zlib.decompress(blob))
    return np.array(m.data, np.int32).reshape(list(m.shape.dims))


def test_all_lasers_two_returns_and_camera_projections(segment_all):
    _, frames = segment_all
    names = [dataset_pb2.LaserName.TOP, dataset_pb2.LaserName.FRONT, dataset_pb2.LaserName.SIDE_LEFT,
             dataset_pb2.LaserName.SIDE_RIGHT, dataset_pb2.LaserName.REAR]
    calib = {c.name: c for c in frames[0].context.laser_calibrations}
    assert sorted(calib) == names
    assert len(calib[names[0]].beam_inclinations) == 64
    for n in names[1:]:  # short-range lasers: uniform rows, -90..+30 deg
        assert len(calib[n].beam_inclinations) == 0
        assert math.isclose(math.degrees(calib[n].beam_inclination_min), -90, abs_tol=1e-6)
        assert math.isclose(math.degrees(calib[n].beam_inclination_max), 30, abs_tol=1e-6)
    second = 0
    for f in frames:
        lasers = {l.name: l for l in f.lasers}
        assert sorted(lasers) == names
        for n, l in lasers.items():
            r1 = _matrix(l.ri_return1.range_image_compressed)
            r2 = _matrix(l.ri_return2.range_image_compressed)
            assert r1.shape == r2.shape == ((64, 2650, 4) if n == names[0] else (200, 600, 4))
            assert (r1[..., 0] > 0).sum() > 100
            second += int((r2[..., 0] > 0).sum())
            # a second return lies behind the first one of the same beam
            both = (r1[..., 0] > 0) & (r2[..., 0] > 0)
            assert np.all(r2[..., 0][both] > r1[..., 0][both] - 0.1), (r2[..., 0][both] - r1[..., 0][both]).min()
            for ri, img in ((l.ri_return1, r1), (l.ri_return2, r2)):
                cp = _int_matrix(ri.camera_projection_compressed)
                assert cp.shape == img.shape[:2] + (6,)
                assert np.all(cp[img[..., 0] <= 0] == 0)
            if n != dataset_pb2.LaserName.REAR:  # REAR looks away from the FRONT camera
                assert (_int_matrix(l.ri_return1.camera_projection_compressed)[..., 0] == 1).any(), n
    assert second > 0


def test_camera_projection_matches_the_calibration(segment_all):
    _, frames = segment_all
    f = frames[3]
    cam = f.context.camera_calibrations[0]
    fu, fv, cu, cv_ = cam.intrinsic[:4]
    cam_from_vehicle = np.linalg.inv(np.array(cam.extrinsic.transform).reshape(4, 4))
    _, p_vehicle, ri = _points(f)
    laser = next(l for l in f.lasers if l.name == dataset_pb2.LaserName.TOP)
    cp = _int_matrix(laser.ri_return1.camera_projection_compressed)[ri[..., 0] > 0]
    pc = cam_from_vehicle @ np.vstack([p_vehicle, np.ones(p_vehicle.shape[1])])
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cu - fu * pc[1] / pc[0]
        v = cv_ - fv * pc[2] / pc[0]
    inside = (pc[0] > 0.1) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    # away from pixel borders (float32 ranges vs the writer's float64 rays)
    clear = inside & (np.abs(u - np.round(u)) > 1e-3) & (np.abs(v - np.round(v)) > 1e-3)
    assert clear.sum() > 100
    assert np.all(cp[clear, 0] == dataset_pb2.CameraName.FRONT)
    np.testing.assert_array_equal(cp[clear, 1], np.floor(u[clear]).astype(int))
    np.testing.assert_array_equal(cp[clear, 2], np.floor(v[clear]).astype(int))
    edge = ~inside & ((u < -1) | (u > cam.width + 1) | (v < -1) | (v > cam.height + 1) | (pc[0] < 0))
    assert np.all(cp[edge] == 0)


def test_reader_gives_five_lasers_times_two_returns(segment_all):
    from ogmbench.data.sources.waymo import WaymoSource, frame_points

    out, frames = segment_all
    src = WaymoSource(str(out), lasers="all", returns=(1, 2))
    reader = src.open_scene(src.scenes()[0])
    pts = reader.sweeps()[2].load_points()
    expect = {}
    for l in frames[2].lasers:
        n1 = int((_matrix(l.ri_return1.range_image_compressed)[..., 0] > 0).sum())
        n2 = int((_matrix(l.ri_return2.range_image_compressed)[..., 0] > 0).sum())
        expect[l.name] = n1 + n2
    ids, counts = np.unique(pts[5].astype(int), return_counts=True)
    assert dict(zip(ids.tolist(), counts.tolist())) == expect and len(expect) == 5
    only_first = frame_points(frames[2], ("TOP",), (1,))
    only_second = frame_points(frames[2], ("TOP",), (2,))
    assert only_first.shape[1] + only_second.shape[1] == int((pts[5] == 1).sum())


def test_build_grids_with_all_lasers_and_both_returns(segment_all, tmp_path):
    from click.testing import CliRunner

    from ogmbench.cli.main import main
    from ogmbench.data.store import OgmStore

    out, _ = segment_all
    ogm = {}
    for tag, args in (("top1", ["--lasers", "TOP", "--returns", "1"]),
                      ("all12", ["--lasers", "all", "--returns", "1,2"])):
        res = CliRunner().invoke(main, ["build-grids", "--dataset", "waymo", "--dataroot", str(out),
                                        "--out", str(tmp_path / f"{tag}.zarr"), "--workers", "1",
                                        "--grid-size", "64", "--cameras", "none", "--map-layers", "none",
                                        "--no-progress", *args])
        assert res.exit_code == 0, res.output
        store = OgmStore.open(tmp_path / f"{tag}.zarr")
        ogm[tag] = np.asarray(store.scene(store.scene_names()[0]).ogm[:])
    assert ogm["top1"].shape == ogm["all12"].shape
    # the short-range lasers see the ground right beside the car, which TOP's lowest beam misses
    assert not np.array_equal(ogm["top1"], ogm["all12"])
    res = CliRunner().invoke(main, ["build-grids", "--dataset", "waymo", "--dataroot", str(out),
                                    "--out", str(tmp_path / "bad.zarr"), "--returns", "3"])
    assert res.exit_code == 2 and "--returns" in res.output
