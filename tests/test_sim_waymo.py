"""The simulator's Waymo segments, read with our TFRecord reader and waymo_open_dataset.dataset_pb2."""
import math
import zlib

import cv2
import numpy as np
import pytest

from ogmbench.formats.tfrecord import TFRecordError, iter_records
from ogmbench.sim.run import SimConfig, simulate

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
    """Range image -> world points, by the recipe in formats.md (independent of the writer)."""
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
