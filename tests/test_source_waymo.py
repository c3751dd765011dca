"""Waymo source: tiny segments written here with dataset_pb2, read back through WaymoSource.

The range images are rendered by the test's own ray caster (a flat ground z = 0 and a wall at
x = WALL_X in the vehicle frame, seen by a laser with a known yawed/pitched extrinsic), so the
recovered points are checked against the scene they came from, not against the adapter's formula.
"""
from __future__ import annotations

import math
import pickle
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ogmbench.data.formats.tfrecord import write_records
from ogmbench.data.sources.base import FrameError, SourceError, hash_split
from ogmbench.data.sources.waymo import (WaymoSource, row_inclinations, scene_name_from_path)
from ogmbench.grid import GridSpec

pb = pytest.importorskip("waymo_open_dataset.dataset_pb2")
from waymo_open_dataset.protos import map_pb2  # noqa: E402

H, W = 16, 120
WALL_X = 8.0
MAX_RANGE = 40.0
INCL_ASC = np.radians(np.linspace(-25.0, 5.0, H))       # as Waymo stores them: lowest first


def yaw_pitch_matrix(t, yaw=0.0, pitch=0.0, roll=0.0) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    m[:3, 3] = t
    return m


E_TOP = yaw_pitch_matrix((1.5, 0.2, 2.0), yaw=0.3, pitch=0.02)
E_FRONT = yaw_pitch_matrix((4.0, 0.0, 0.8), yaw=0.0, pitch=-0.1)


def render(e: np.ndarray, incl_rows: np.ndarray, width: int, wall_x: float = WALL_X) -> np.ndarray:
    """The test's own range image: <np.float32: H, W, 4>, range -1 where nothing is hit.

    Row i looks at inclination incl_rows[i]; column j at laser azimuth
    ((W - j - 0.5) / W * 2 - 1) * pi - yaw(E) (docs/sources.md).
    """
    h = len(incl_rows)
    img = np.zeros((h, width, 4), np.float32)
    img[..., 0] = -1.0
    yaw = math.atan2(e[1, 0], e[0, 0])
    o = e[:3, 3]
    for i in range(h):
        for j in range(width):
            az = ((width - j - 0.5) / width * 2 - 1) * math.pi - yaw
            d_s = np.array([math.cos(incl_rows[i]) * math.cos(az),
                            math.cos(incl_rows[i]) * math.sin(az), math.sin(incl_rows[i])])
            d = e[:3, :3] @ d_s
            ts = []
            if d[2] < -1e-9:
                ts.append(-o[2] / d[2])
            if d[0] > 1e-9:
                ts.append((wall_x - o[0]) / d[0])
            t = min([t for t in ts if t > 0], default=np.inf)
            if t <= MAX_RANGE:
                img[i, j, 0] = t
                img[i, j, 1] = 0.25 + 0.5 * (i % 2)
                img[i, j, 2] = 0.1
    return img


def matrix_float(arr: np.ndarray) -> bytes:
    m = pb.MatrixFloat()
    m.data.extend(np.asarray(arr, np.float32).ravel().tolist())
    m.shape.dims.extend(arr.shape)
    return zlib.compress(m.SerializeToString())


def make_frame(t_us: int, pose: np.ndarray = np.eye(4), *, top_image=None, pixel_pose=None,
               uniform=None, with_top=True, front_image=None, jpeg: bytes | None = None,
               map_features=(), map_offset=None, second_return=False) -> "pb.Frame":
    f = pb.Frame()
    f.context.name = "ctx_test"
    f.timestamp_micros = t_us
    f.pose.transform.extend(np.asarray(pose, np.float64).ravel().tolist())
    c = f.context.laser_calibrations.add()
    c.name = 1
    c.extrinsic.transform.extend(E_TOP.ravel().tolist())
    if uniform is None:
        c.beam_inclinations.extend(INCL_ASC.tolist())
    c.beam_inclination_min = float(INCL_ASC[0] if uniform is None else uniform[0])
    c.beam_inclination_max = float(INCL_ASC[-1] if uniform is None else uniform[1])
    if with_top:
        las = f.lasers.add()
        las.name = 1
        img = top_image if top_image is not None else render(E_TOP, INCL_ASC[::-1], W)
        las.ri_return1.range_image_compressed = matrix_float(img)
        if second_return:
            las.ri_return2.range_image_compressed = matrix_float(img)
        if pixel_pose is not None:
            las.ri_return1.range_image_pose_compressed = matrix_float(pixel_pose)
    if front_image is not None:
        c2 = f.context.laser_calibrations.add()
        c2.name = 2
        c2.extrinsic.transform.extend(E_FRONT.ravel().tolist())
        c2.beam_inclination_min = -0.5
        c2.beam_inclination_max = 0.2
        las = f.lasers.add()
        las.name = 2
        las.ri_return1.range_image_compressed = matrix_float(front_image)
        if second_return:
            las.ri_return2.range_image_compressed = matrix_float(front_image)
    if jpeg is not None:
        cc = f.context.camera_calibrations.add()
        cc.name = 1
        cc.width, cc.height = 32, 24
        im = f.images.add()
        im.name = 1
        im.image = jpeg
    for mf in map_features:
        f.map_features.append(mf)
    if map_offset is not None:
        f.map_pose_offset.x, f.map_pose_offset.y, f.map_pose_offset.z = map_offset
    return f


def write_segment(path: Path, frames) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_records(path, [fr.SerializeToString() for fr in frames])
    return path


def only_reader(root, **kw):
    src = WaymoSource(str(root), **kw)
    (info,) = src.scenes()
    return src, src.open_scene(info)


def on_scene(points_vehicle: np.ndarray, wall_x: float = WALL_X) -> np.ndarray:
    """True where a vehicle-frame point lies on the ground plane or on the wall."""
    return (np.abs(points_vehicle[2]) < 2e-3) | (np.abs(points_vehicle[0] - wall_x) < 2e-3)


# ----------------------------------------------------------------------------------------------

def test_points_lie_on_the_rendered_ground_and_wall(tmp_path):
    img = render(E_TOP, INCL_ASC[::-1], W)
    seg = write_segment(tmp_path / "seg.tfrecord", [make_frame(1_000_000, top_image=img)])
    _, reader = only_reader(seg)
    (sweep,) = reader.sweeps()
    pts = sweep.load_points()
    assert pts.dtype == np.float32 and pts.shape == (6, int((img[..., 0] > 0).sum()))
    np.testing.assert_allclose(sweep.ego_from_sensor, E_TOP)
    np.testing.assert_allclose(sweep.global_from_ego, np.eye(4))
    assert sweep.timestamp_us == 1_000_000
    # sensor frame: distance from the laser origin equals the range
    valid = img[..., 0] > 0
    np.testing.assert_allclose(np.linalg.norm(pts[:3], axis=0), img[..., 0][valid], rtol=1e-5)
    veh = E_TOP[:3, :3] @ pts[:3].astype(np.float64) + E_TOP[:3, 3:4]
    assert on_scene(veh).all()
    assert (np.abs(veh[0] - WALL_X) < 2e-3).sum() > 20 and (np.abs(veh[2]) < 2e-3).sum() > 200
    # Waymo's column order: the first half of the columns looks left of the laser (+y), the
    # second half right; rows go from the highest beam down.
    rows, cols = np.nonzero(valid)
    rel_y = veh[1] - E_TOP[1, 3]
    inner = (cols > 1) & (cols < W // 2 - 2)
    assert (rel_y[inner] > 0).all()
    inner = (cols > W // 2 + 1) & (cols < W - 2)
    assert (rel_y[inner] < 0).all()
    ground_row = rows[np.abs(veh[2]) < 2e-3]
    assert ground_row.min() > 0  # the top row (+5 deg, ~2 m up) never sees the ground
    np.testing.assert_allclose(pts[3], img[..., 1][valid])
    assert (pts[5] == 1).all()


def test_uniform_inclinations_are_bin_centres_highest_first(tmp_path):
    lo, hi = -0.4, 0.1
    expect = hi - (np.arange(H) + 0.5) * (hi - lo) / H
    np.testing.assert_allclose(row_inclinations([], lo, hi, H), expect)
    np.testing.assert_allclose(row_inclinations(INCL_ASC, 0, 0, H), INCL_ASC[::-1])
    img = render(E_TOP, expect, W)
    seg = write_segment(tmp_path / "seg.tfrecord",
                        [make_frame(5, top_image=img, uniform=(lo, hi))])
    _, reader = only_reader(seg)
    pts = reader.sweeps()[0].load_points().astype(np.float64)
    rows, _ = np.nonzero(img[..., 0] > 0)
    incl = np.arctan2(pts[2], np.hypot(pts[0], pts[1]))
    np.testing.assert_allclose(incl, expect[rows], atol=1e-5)
    veh = E_TOP[:3, :3] @ pts[:3] + E_TOP[:3, 3:4]
    assert on_scene(veh).all()


def test_per_pixel_pose_moves_points_by_the_pose_difference(tmp_path):
    yaw_f = float(np.float32(0.7))
    t_f = np.array([1200.0, -800.0, 15.0])
    frame_pose = yaw_pitch_matrix(t_f, yaw=yaw_f)
    img = render(E_TOP, INCL_ASC[::-1], W)
    pose_img = np.zeros((H, W, 6), np.float32)
    pose_img[..., 2] = yaw_f
    pose_img[..., 3:] = t_f
    shifted = np.arange(W) >= W // 2
    d_world = np.array([0.5, -0.25, 0.125])
    pose_img[:, shifted, 2] = np.float32(yaw_f + 0.01)
    pose_img[:, shifted, 3:] = (t_f + d_world).astype(np.float32)
    seg = write_segment(tmp_path / "seg.tfrecord", [
        make_frame(0, frame_pose, top_image=img),
        make_frame(100_000, frame_pose, top_image=img, pixel_pose=pose_img)])
    _, reader = only_reader(seg)
    plain, corrected = (s.load_points().astype(np.float64) for s in reader.sweeps())
    _, cols = np.nonzero(img[..., 0] > 0)
    moved = shifted[cols]
    # pixels whose pose equals the frame pose do not move
    np.testing.assert_allclose(corrected[:3, ~moved], plain[:3, ~moved], atol=1e-4)
    # the others: laser = inv(E) inv(F) P E laser, with P built independently by scipy
    p_pix = yaw_pitch_matrix(t_f + d_world, yaw=float(np.float32(yaw_f + 0.01)))
    m = np.linalg.inv(E_TOP) @ np.linalg.inv(frame_pose) @ p_pix @ E_TOP
    expect = m[:3, :3] @ plain[:3, moved] + m[:3, 3:4]
    np.testing.assert_allclose(corrected[:3, moved], expect, atol=2e-3)
    # and the move is the world offset seen from the vehicle (about 0.56 m), not nothing
    shift = np.linalg.norm(corrected[:3, moved] - plain[:3, moved], axis=0)
    assert shift.min() > 0.4


def test_other_lasers_are_expressed_in_the_top_frame_and_second_returns(tmp_path):
    front_incl = 0.2 - (np.arange(8) + 0.5) * 0.7 / 8
    front = render(E_FRONT, front_incl, 40)
    seg = write_segment(tmp_path / "seg.tfrecord",
                        [make_frame(0, front_image=front, second_return=True)])
    _, reader = only_reader(seg, lasers=("TOP", "FRONT"), returns=(1, 2))
    pts = reader.sweeps()[0].load_points().astype(np.float64)
    n_top = int((render(E_TOP, INCL_ASC[::-1], W)[..., 0] > 0).sum())
    n_front = int((front[..., 0] > 0).sum())
    assert n_front > 0
    assert pts.shape[1] == 2 * n_top + 2 * n_front
    assert (pts[5] == 1).sum() == 2 * n_top and (pts[5] == 2).sum() == 2 * n_front
    veh = E_TOP[:3, :3] @ pts[:3] + E_TOP[:3, 3:4]
    assert on_scene(veh).all()
    with pytest.raises(FrameError, match="laser FRONT"):
        only_reader(write_segment(tmp_path / "b" / "seg.tfrecord", [make_frame(0)]),
                    lasers=("TOP", "FRONT"))[1].sweeps()[0].load_points()


def test_missing_laser_and_bad_range_image_raise_frame_error(tmp_path):
    bad = make_frame(100_000)
    bad.lasers[0].ri_return1.range_image_compressed = b"not zlib at all"
    seg = write_segment(tmp_path / "seg-x.tfrecord",
                        [make_frame(0), make_frame(200_000, with_top=False), bad])
    _, reader = only_reader(seg)
    sweeps = reader.sweeps()
    assert [s.timestamp_us for s in sweeps] == [0, 100_000, 200_000]
    assert sweeps[0].load_points().shape[1] > 0
    # sweeps come in time order: record 2 (t = 100 ms) before record 1 (t = 200 ms)
    with pytest.raises(FrameError, match=r"seg-x\.tfrecord: record 1: laser TOP is missing"):
        sweeps[2].load_points()
    with pytest.raises(FrameError, match=r"seg-x\.tfrecord: record 2: .*not zlib"):
        sweeps[1].load_points()


def _record_offsets(path: Path) -> list[int]:
    data = path.read_bytes()
    offs, o = [], 0
    while o < len(data):
        offs.append(o)
        (n,) = struct.unpack("<Q", data[o:o + 8])
        o += 16 + n
    return offs


def test_crc_corruption_names_file_record_and_offset(tmp_path):
    seg = write_segment(tmp_path / "seg-c.tfrecord", [make_frame(i * 100_000) for i in range(3)])
    offs = _record_offsets(seg)
    raw = bytearray(seg.read_bytes())
    raw[offs[1] + 12 + 40] ^= 0xFF                     # a byte of record 1's data
    seg.write_bytes(bytes(raw))
    _, reader = only_reader(seg)
    sweeps = reader.sweeps()
    assert [s.timestamp_us for s in sweeps] == [0, 100_000, 200_000]  # time interpolated
    sweeps[0].load_points()
    sweeps[2].load_points()
    with pytest.raises(FrameError, match=rf"seg-c\.tfrecord: record 1: data CRC mismatch .*"
                                         rf"offset {offs[1]}"):
        sweeps[1].load_points()
    # a broken length field loses the framing: the records after it cannot be found
    raw = bytearray(seg.read_bytes())
    raw[offs[1] + 12 + 40] ^= 0xFF
    raw[offs[1] + 2] ^= 0x01
    seg.write_bytes(bytes(raw))
    _, reader = only_reader(seg)
    sweeps = reader.sweeps()
    assert len(sweeps) == 2
    with pytest.raises(FrameError, match=rf"record 1: length CRC mismatch .*offset {offs[1]}"):
        sweeps[1].load_points()
    # nothing readable at all: the scene cannot be opened
    raw[offs[0] + 3] ^= 0x01
    seg.write_bytes(bytes(raw))
    with pytest.raises(SourceError, match=r"seg-c\.tfrecord: no readable frame"):
        only_reader(seg)[1].sweeps()


def test_front_camera_is_decoded_as_rgb(tmp_path):
    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[:, :16] = (230, 20, 10)      # red left
    rgb[:, 16:] = (10, 20, 230)      # blue right
    ok, jpg = cv2.imencode(".jpg", rgb[:, :, ::-1])
    assert ok
    seg = write_segment(tmp_path / "seg.tfrecord", [make_frame(7, jpeg=jpg.tobytes())])
    _, reader = only_reader(seg)
    (im,) = reader.camera_images("CAM_FRONT")
    assert im.timestamp_us == 7 and im.channel == "FRONT"
    out = im.load()
    assert out.shape == (24, 32, 3) and out.dtype == np.uint8
    assert out[12, 4, 0] > 200 and out[12, 4, 2] < 50
    assert out[12, 28, 2] > 200 and out[12, 28, 0] < 50
    # decoded at reduced scale when the pipeline asks only for a smaller image
    (half,) = reader.camera_images("FRONT", min_size=(12, 16))
    small = half.load()
    assert small.shape == (12, 16, 3) and small[6, 2, 0] > 200 and small[6, 14, 2] > 200
    assert reader.camera_images("FRONT", min_size=(13, 16))[0].load().shape == (24, 32, 3)
    assert reader.camera_images("SIDE_LEFT") == []
    with pytest.raises(SourceError, match="unknown camera"):
        reader.camera_images("CAM_BACK_LEFTISH")


# ----- maps ---------------------------------------------------------------------------------

def map_polygon_feature(fid: int, ring_map: np.ndarray, kind: str = "crosswalk"):
    mf = map_pb2.MapFeature()
    mf.id = fid
    target = getattr(mf, kind).polygon
    for x, y in ring_map:
        p = target.add()
        p.x, p.y, p.z = float(x), float(y), 0.0
    return mf


def map_line_feature(fid: int, line_map: np.ndarray, kind: str):
    mf = map_pb2.MapFeature()
    mf.id = fid
    target = getattr(mf, kind).polyline
    for x, y in line_map:
        p = target.add()
        p.x, p.y, p.z = float(x), float(y), 0.0
    return mf


def test_map_raster_orientation_offset_and_derived_layers(tmp_path):
    yaw, t = 0.5, np.array([300.0, 200.0, 0.0])
    pose = yaw_pitch_matrix(t, yaw=yaw)
    offset = np.array([1.5, -2.0])
    rot = pose[:2, :2]

    def to_map(xy_ego):
        return (rot @ np.asarray(xy_ego, float).T).T + t[:2] + offset

    cross = to_map([(6, -2), (10, -2), (10, 2), (6, 2)])
    lane_xy = np.stack([np.arange(-40.0, 41.0), np.zeros(81)], axis=1)
    edge_xy = np.stack([np.arange(-40.0, 41.0), np.full(81, 1.0)], axis=1)
    stop = map_pb2.MapFeature()
    stop.id = 9
    stop.stop_sign.lane.append(2)
    sx, sy = to_map([(5.0, -3.0)])[0]
    stop.stop_sign.position.x, stop.stop_sign.position.y = sx, sy
    feats = [map_polygon_feature(1, cross), map_line_feature(2, to_map(lane_xy), "lane"),
             map_line_feature(3, to_map(edge_xy), "road_edge"), stop]
    seg = write_segment(tmp_path / "seg.tfrecord", [
        make_frame(0, pose, map_features=feats, map_offset=(*offset, 0.0)),
        make_frame(100_000, pose, map_offset=(*offset, 0.0))])
    grid = GridSpec()
    layers = ("drivable_area", "ped_crossing", "stop_line")
    _, reader = only_reader(seg)
    raster = reader.map_rasterizer(grid, layers)(pose)
    assert raster.shape == (3, 128, 128) and raster.dtype == np.uint8
    x, y = grid.cell_centres()
    # the crosswalk ahead lands right of centre, on the centre rows
    inside = (x > 6.5) & (x < 9.5) & (y > -1.5) & (y < 1.5)
    outside = (x < 5.5) | (x > 10.5) | (y < -2.5) | (y > 2.5)
    assert raster[1][inside].all() and not raster[1][outside].any()
    rows, cols = np.nonzero(raster[1])
    assert cols.min() > grid.width // 2 and abs(rows.mean() - (grid.height / 2 - 0.5)) < 1.0
    # drivable: the lane buffered by 1.8 m, cut at the road edge y = 1
    assert raster[0][(y > -1.3) & (y < 0.5)].all()
    assert not raster[0][(y > 1.5) | (y < -2.3)].any()
    # the stop line crosses the lane at the point nearest the sign (x = 5)
    assert raster[2][(np.abs(x - 5) < 0.2) & (np.abs(y) < 1.3)].all()
    assert not raster[2][np.abs(x - 5) > 1.2].any()
    # without the cut, the buffer spills past the edge
    _, reader2 = only_reader(seg, clip_to_road_edges=False)
    drv = reader2.map_rasterizer(grid, ("drivable_area",))(pose)[0]
    assert drv[(y > 1.2) & (y < 1.4)].all()
    # the same map seen from a pose moved 10 m forward slides 10 m (30 cells) left in the image
    fwd = pose.copy()
    fwd[:3, 3] += pose[:3, 0] * 10.0
    moved = reader.map_rasterizer(grid, ("ped_crossing",))(fwd)[0]
    assert moved[(x > -3.5) & (x < -0.5) & (np.abs(y) < 1.5)].all()
    with pytest.raises(SourceError, match="walkway"):
        reader.map_rasterizer(grid, ("walkway",))


def test_no_map_features_gives_no_rasterizer(tmp_path):
    _, reader = only_reader(write_segment(tmp_path / "s.tfrecord", [make_frame(0)]))
    assert reader.map_rasterizer(GridSpec(), ("drivable_area",)) is None


# ----- listing ------------------------------------------------------------------------------

def test_scene_names_splits_pickling_and_bad_roots(tmp_path):
    frames = [make_frame(0)]
    # names chosen so that the directory's split differs from the hash rule's
    assert (hash_split("1001_2"), hash_split("1007_8"), hash_split("1003_4")) == ("train", "test",
                                                                                  "val")
    write_segment(tmp_path / "d" / "validation" / "segment-1001_2_with_camera_labels.tfrecord",
                  frames)
    write_segment(tmp_path / "d" / "training" / "segment-1007_8_with_camera_labels.tfrecord",
                  frames)
    write_segment(tmp_path / "d" / "testing" / "segment-1003_4_with_no_camera_labels.tfrecord",
                  frames)
    write_segment(tmp_path / "d" / "mine" / "my drive..1.tfrecord", frames)
    src = WaymoSource(str(tmp_path / "d"))
    got = {s.name: s.split for s in src.scenes()}
    assert got == {"1001_2": "val", "1007_8": "train", "1003_4": "test",
                   "my_drive_1": hash_split("my_drive_1")}
    assert scene_name_from_path("/x/-..-a.tfrecord") == "a"
    src2 = pickle.loads(pickle.dumps(src))
    assert src2 == src
    info = next(s for s in src.scenes() if s.name == "1007_8")
    sweep = src2.open_scene(info).sweeps()[0]
    assert pickle.loads(pickle.dumps(sweep.points))().shape[1] > 0
    both = WaymoSource([str(tmp_path / "d" / "training"), str(tmp_path / "d" / "validation")])
    assert [s.name for s in both.scenes()] == ["1007_8", "1001_2"]
    with pytest.raises(SourceError, match=r"^waymo: .*nowhere does not exist"):
        WaymoSource(str(tmp_path / "nowhere")).scenes()
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match=r"no \*\.tfrecord files under .*empty"):
        WaymoSource(str(tmp_path / "empty")).scenes()
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(SourceError, match="neither a directory nor a .tfrecord file"):
        WaymoSource(str(tmp_path / "x.txt")).scenes()
    with pytest.raises(SourceError, match="lasers"):
        WaymoSource(str(tmp_path), lasers=("TOPP",))


# ----- a simulated segment (ogmbench.data.sim writes Waymo TFRecords) ----------------------------

def test_simulated_segment_matches_the_simulator_ground_truth(tmp_path):
    """Read a tiny simulated segment; check points against the simulator's own labels and the
    derived drivable area against the simulated world's drivable polygons."""
    shapely = pytest.importorskip("shapely")
    sim_scene = pytest.importorskip("ogmbench.data.sim.scene")
    writer = pytest.importorskip("ogmbench.data.sim.waymo_writer")
    from ogmbench.data.formats.tfrecord import iter_records
    from ogmbench.grid import apply_transform

    sc = sim_scene.make_scene(0, 0, 0.2)
    writer.write_scene(sc, str(tmp_path), 0.2, cam_size=(64, 36))
    src = WaymoSource(str(tmp_path))
    (info,) = src.scenes()
    assert info.name == sc.name
    reader = src.open_scene(info)
    sweeps = reader.sweeps()
    assert len(sweeps) == 3
    assert np.diff([s.timestamp_us for s in sweeps]).tolist() == [100_000, 100_000]
    pts = sweeps[0].load_points()
    veh = apply_transform(sweeps[0].ego_from_sensor, pts[:3]).astype(np.float64)
    # the simulated ground is the plane z = 0 of the vehicle frame
    assert veh[2].min() > -0.15 and np.mean(np.abs(veh[2]) < 0.1) > 0.3
    # every labelled box holds (nearly) the number of returns the simulator counted in it
    frame = pb.Frame.FromString(next(iter(iter_records(info.key))))
    checked = 0
    for lab in frame.laser_labels:
        if lab.num_lidar_points_in_box < 20:
            continue
        b = lab.box
        c, s = math.cos(b.heading), math.sin(b.heading)
        dx, dy = veh[0] - b.center_x, veh[1] - b.center_y
        u, v = c * dx + s * dy, -s * dx + c * dy
        inside = ((np.abs(u) <= b.length / 2 + 0.05) & (np.abs(v) <= b.width / 2 + 0.05)
                  & (veh[2] > 0.05) & (veh[2] < b.height + 0.1))
        assert inside.sum() >= 0.7 * lab.num_lidar_points_in_box, lab.id
        checked += 1
    assert checked >= 3
    # derived drivable area against the world's drivable polygons (map frame = local + offset)
    grid = GridSpec()
    raster = reader.map_rasterizer(grid, ("drivable_area",))(sweeps[0].global_from_ego)[0]
    off = np.asarray(sc.map_offset[:2], dtype=np.float64)
    truth_poly = shapely.union_all([shapely.make_valid(shapely.Polygon(p + off))
                                    for p in sc.world.drivable])
    x, y = grid.cell_centres()
    g = sweeps[0].global_from_ego
    truth = shapely.contains_xy(truth_poly, g[0, 0] * x + g[0, 1] * y + g[0, 3],
                                g[1, 0] * x + g[1, 1] * y + g[1, 3])
    assert truth.mean() > 0.1
    assert np.mean(truth == (raster > 0)) > 0.9
    assert reader.camera_images("FRONT")[0].load().shape == (36, 64, 3)


def test_close_gaps_fills_a_junction_between_lane_ends():
    from shapely.geometry import Point

    from ogmbench.data.sources.waymo import drivable_area_polygons
    lanes = [np.array([[-20.0, 0.0], [-2.0, 0.0]]), np.array([[2.0, 0.0], [20.0, 0.0]])]
    plain = drivable_area_polygons(lanes, [], [], 1.8)
    closed = drivable_area_polygons(lanes, [], [], 1.8, close_gaps=3.0)
    assert not plain.contains(Point(0, 0)) and closed.contains(Point(0, 0))
    assert plain.contains(Point(-10, 1.7)) and not plain.contains(Point(-10, 1.9))
    assert not closed.contains(Point(0, 2.5)) and not closed.contains(Point(-10, 1.9))



def test_inclination_list_is_reversed_not_sorted():
    # the official reader reverses the stored list (row i <- entry H - 1 - i); for an unsorted
    # list that differs from sorting it
    stored = np.array([-0.3, -0.1, -0.2, 0.05])
    np.testing.assert_array_equal(row_inclinations(stored, 0, 0, 4), [0.05, -0.2, -0.1, -0.3])
    assert not np.array_equal(row_inclinations(stored, 0, 0, 4), np.sort(stored)[::-1])


def test_truncated_last_record_is_named_and_the_rest_read(tmp_path):
    """The Waymo index reads records with the one TFRecord reader
    (``ogmbench.data.formats.tfrecord.read_record_at``) and keeps its error reporting per record."""
    seg = write_segment(tmp_path / "seg-t.tfrecord", [make_frame(i * 100_000) for i in range(3)])
    offs = _record_offsets(seg)
    seg.write_bytes(seg.read_bytes()[:offs[2] + 30])      # record 2 cut inside its data
    _, reader = only_reader(seg)
    sweeps = reader.sweeps()
    assert [s.timestamp_us for s in sweeps] == [0, 100_000, 200_000]
    sweeps[1].load_points()
    with pytest.raises(FrameError, match=rf"seg-t\.tfrecord: record 2: truncated record at byte "
                                         rf"offset {offs[2]}"):
        sweeps[2].load_points()


def test_no_module_of_the_waymo_source_imports_one_that_imports_it_back():
    """Every import between the modules of ogmbench/data/sources/waymo (at any depth: inside
    functions and TYPE_CHECKING blocks too) forms no cycle."""
    import ast
    from pathlib import Path

    import ogmbench.data.sources.waymo as package

    folder = Path(package.__file__).parent
    prefix = "ogmbench.data.sources.waymo."
    graph = {}
    for path in folder.glob("*.py"):
        if path.name == "__init__.py":
            continue
        name = path.stem
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                if node.level:                       # relative: .x or .
                    deps |= {node.module} if node.module else {a.name for a in node.names}
                elif node.module.startswith(prefix):
                    deps.add(node.module[len(prefix):].split(".")[0])
                elif node.module == prefix[:-1]:
                    deps |= {a.name for a in node.names}
            elif isinstance(node, ast.Import):
                deps |= {a.name[len(prefix):].split(".")[0] for a in node.names
                         if a.name.startswith(prefix)}
        graph[name] = deps - {name}
    assert graph, "no module found"

    def reaches(start, goal, seen=()):
        return any(d == goal or (d not in seen and reaches(d, goal, (*seen, d)))
                   for d in graph.get(start, ()))

    cycles = sorted(m for m in graph if reaches(m, m))
    assert not cycles, f"import cycles through {cycles}: {graph}"
