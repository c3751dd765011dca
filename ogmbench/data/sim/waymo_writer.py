"""Write simulated scenes as Waymo Open Dataset (perception v1) segments: TFRecord files of
``dataset_pb2.Frame`` protos, one file per scene, 10 Hz.

Per frame: vehicle pose (map frame), the TOP laser as a 64 x 2650 range image in ``ri_return1``
(zlib-compressed MatrixFloat [H, W, 4]: range, intensity, elongation 0, no-label-zone -1; range -1
where there is no return) with a per-pixel pose image [H, W, 6] equal to the frame pose (the
simulator has no rolling shutter), the FRONT camera as JPEG, and laser_labels boxes in the
vehicle frame. ``context.laser_calibrations`` holds the TOP extrinsic and ``beam_inclinations``
in ascending order (so row 0 of the range image is the last, highest, inclination, as Waymo's
own code reads them). The first frame carries map_features: lane centres, road edges, crosswalks
and stop signs.
"""
from __future__ import annotations

import math
import os
import zlib

import cv2
import numpy as np
from waymo_open_dataset import dataset_pb2, label_pb2
from waymo_open_dataset.protos import map_pb2

from ogmbench import libm
from ogmbench.data.formats.tfrecord import TFRecordWriter
from ogmbench.data.sim import labels as L
from ogmbench.data.sim import camera, lidar
from ogmbench.data.sim.nuscenes_writer import scene_start_us, split_of
from ogmbench.data.sim.scene import SceneSim
from ogmbench.grid import invert_transform

FRAME_HZ = 10
LABEL_RANGE = 75.0


def segment_filename(sc: SceneSim) -> str:
    return f"segment-{sc.name}_with_camera_labels.tfrecord"


def _varint(v: int) -> bytes:
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


def _varints(a: np.ndarray) -> bytes:
    """Protobuf varints of non-negative integers below 2**28, concatenated (vectorised)."""
    a = np.asarray(a, np.int64).ravel()
    if a.size and (a.min() < 0 or a.max() >= 1 << 28):
        raise ValueError("varints here cover 0 <= v < 2**28")
    n = 1 + (a >= 1 << 7) + (a >= 1 << 14) + (a >= 1 << 21)
    out = np.zeros((a.size, 4), np.uint8)
    for k in range(4):
        byte = (a >> (7 * k)) & 0x7F
        out[:, k] = byte | np.where(n > k + 1, 0x80, 0)
    return out[np.arange(4)[None, :] < n[:, None]].tobytes()


def _matrix(data_field: bytes, shape) -> bytes:
    # a Matrix* message on the wire: field 1 packed data, field 2 MatrixShape; the bytes the
    # protobuf library writes for the same message (tests/test_sim_waymo.py compares them),
    # built directly because filling 10^6 repeated values through the API is slow
    dims = dataset_pb2.MatrixShape(dims=[int(d) for d in shape]).SerializeToString()
    head = b"\x0a" + _varint(len(data_field)) + data_field if data_field else b""  # empty: omitted
    return head + b"\x12" + _varint(len(dims)) + dims


def _matrix_float(a: np.ndarray) -> bytes:
    """zlib-compressed ``MatrixFloat`` of ``a``."""
    return zlib.compress(_matrix(np.ascontiguousarray(a, "<f4").tobytes(), np.shape(a)))


def _matrix_int32(a: np.ndarray) -> bytes:
    """zlib-compressed ``MatrixInt32`` of ``a`` (non-negative values)."""
    return zlib.compress(_matrix(_varints(a), np.shape(a)))


def front_camera(width: int, height: int) -> camera.CameraSpec:
    """The FRONT camera: Waymo's 2.06 focal/width ratio (about 1,950 px at 1920 px width)."""
    return camera.CameraSpec("FRONT", width, height, 1.0 * width, 0.0, (1.54, -0.02, 2.12))


def _map_features(sc: SceneSim) -> list:
    w = sc.world
    off = np.array([sc.map_offset[0], sc.map_offset[1]])
    feats = []
    fid = 1

    def pts(poly):
        return [map_pb2.MapPoint(x=float(x + off[0]), y=float(y + off[1]), z=0.0) for x, y in poly]

    lane_ids = []
    for lane in w.lane_paths:
        f = map_pb2.MapFeature(id=fid)
        f.lane.speed_limit_mph = w.speed_limit * 2.23694
        f.lane.type = map_pb2.LaneCenter.TYPE_SURFACE_STREET
        f.lane.polyline.extend(pts(lane[::2]))
        feats.append(f)
        lane_ids.append(fid)
        fid += 1
    for edge in w.road_edges:
        f = map_pb2.MapFeature(id=fid)
        f.road_edge.type = map_pb2.RoadEdge.TYPE_ROAD_EDGE_BOUNDARY
        f.road_edge.polyline.extend(pts(edge[::2]))
        feats.append(f)
        fid += 1
    for poly in w.ped_crossings:
        f = map_pb2.MapFeature(id=fid)
        f.crosswalk.polygon.extend(pts(poly))
        feats.append(f)
        fid += 1
    for poly, cws in zip(w.stop_lines, w.stop_line_crosswalks):
        kinds = [c.kind for c in w.crossings if set(cws) & set(c.crosswalks)]
        if kinds and kinds[0] == "stop":
            c = np.asarray(poly).mean(axis=0)
            f = map_pb2.MapFeature(id=fid)
            f.stop_sign.position.CopyFrom(map_pb2.MapPoint(x=float(c[0] + off[0]), y=float(c[1] + off[1]), z=0.0))
            d = [np.min(np.linalg.norm(lp - c, axis=1)) for lp in w.lane_paths]
            f.stop_sign.lane.append(lane_ids[int(np.argmin(d))])
            feats.append(f)
            fid += 1
    return feats


LASER_SETS = {"top": ("TOP",), "all": tuple(lidar.WAYMO_LASERS)}


def write_scene(sc: SceneSim, out_dir: str, seconds: float, cam_size=(800, 450), progress=None,
                lasers: str = "top") -> dict:
    """Render and write one segment; returns a summary record.

    :param lasers: "top" (the TOP laser) or "all" (TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR).
        Every laser gets both returns and camera projections onto FRONT.
    """
    seed, idx = sc.seed, sc.index
    rng = np.random.default_rng(np.random.SeedSequence([seed, idx, 0x3A7]))
    # the short-range lasers and second returns draw from their own stream, so TOP's first
    # return and the camera are the same bytes whatever is added
    rng_more = np.random.default_rng(np.random.SeedSequence([seed, idx, 0x3A7, 2]))
    t0 = scene_start_us(seed, idx)
    n = int(round(seconds * FRAME_HZ)) + 1
    specs = [lidar.WAYMO_LASERS[name] for name in LASER_SETS[lasers]]
    cam = front_camera(*cam_size)
    ctx = dataset_pb2.Context(name=sc.name)
    for spec in specs:
        lc = ctx.laser_calibrations.add()
        lc.name = getattr(dataset_pb2.LaserName, spec.name)
        incl = np.radians(np.asarray(spec.elevations_deg))
        if spec.name == "TOP":  # Waymo lists per-beam inclinations for TOP only, lowest first
            lc.beam_inclinations.extend(sorted(float(v) for v in incl))
            lc.beam_inclination_min = float(incl.min())
            lc.beam_inclination_max = float(incl.max())
        else:  # uniform rows: the bin edges
            half_bin = 0.5 * (incl[0] - incl[-1]) / (len(incl) - 1)
            lc.beam_inclination_min = float(incl.min() - half_bin)
            lc.beam_inclination_max = float(incl.max() + half_bin)
        lc.extrinsic.transform.extend(spec.ego_from_sensor.ravel().tolist())
    cc = ctx.camera_calibrations.add()
    cc.name = dataset_pb2.CameraName.FRONT
    cc.intrinsic.extend([cam.focal, cam.focal, cam.width / 2, cam.height / 2, 0, 0, 0, 0, 0])
    ext = np.eye(4)
    ext[:3, 3] = cam.translation  # Waymo camera frame: x forward, y left, z up (= vehicle axes)
    cc.extrinsic.transform.extend(ext.ravel().tolist())
    cc.width, cc.height = cam.width, cam.height
    cc.rolling_shutter_direction = dataset_pb2.CameraCalibration.GLOBAL_SHUTTER
    ctx.stats.location = "location_other"
    ctx.stats.time_of_day = "Day"
    ctx.stats.weather = "sunny"
    path = os.path.join(out_dir, segment_filename(sc))
    with TFRecordWriter(path) as wr:
        for k in range(n):
            t = k / FRAME_HZ
            ts = t0 + k * 1_000_000 // FRAME_HZ
            fr = dataset_pb2.Frame()
            fr.context.CopyFrom(ctx)
            fr.timestamp_micros = ts
            g_map = sc.global_from_ego(t, local=False)
            fr.pose.transform.extend(g_map.ravel().tolist())
            boxes, ego_box = sc.boxes_at(t)
            g_local = sc.global_from_ego(t)
            for spec in specs:
                img, label, img_inst = lidar.waymo_range_image(spec, g_local, boxes, sc.world,
                                                           rng if spec.name == "TOP" else rng_more)
                if spec.name == "TOP":
                    inst = img_inst
                img2, _, _ = lidar.waymo_second_return(spec, g_local, boxes, sc.world, label, rng_more)
                laser = fr.lasers.add()
                laser.name = getattr(dataset_pb2.LaserName, spec.name)
                for ri, im in ((laser.ri_return1, img), (laser.ri_return2, img2)):
                    ri.range_image_compressed = _matrix_float(im)
                    ri.camera_projection_compressed = _matrix_int32(
                        lidar.camera_projection(im, spec, cam, dataset_pb2.CameraName.FRONT))
                if spec.name == "TOP":
                    roll_pitch_yaw_xyz = np.array([0.0, 0.0, math.atan2(g_map[1, 0], g_map[0, 0]), g_map[0, 3], g_map[1, 3], g_map[2, 3]])
                    laser.ri_return1.range_image_pose_compressed = _matrix_float(
                        np.broadcast_to(roll_pitch_yaw_xyz, img.shape[:2] + (6,)))
            rgb, _, _, _ = camera.render(cam, g_local, boxes, sc.world, exclude=ego_box)
            ci = fr.images.add()
            ci.name = dataset_pb2.CameraName.FRONT
            ci.image = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
            ci.pose.transform.extend(g_map.ravel().tolist())
            ci.pose_timestamp = ts / 1e6
            _labels(sc, fr, t, g_local, inst)
            if k == 0:
                fr.map_features.extend(_map_features(sc))
                fr.map_pose_offset.x = fr.map_pose_offset.y = fr.map_pose_offset.z = 0.0
            wr.write(fr.SerializeToString())
            if progress is not None:
                progress()
    return {"scene": sc.name, "file": os.path.basename(path), "frames": n, "layout": sc.world.layout,
            "split": split_of(idx), "guard_events": sc.traj.guard_events}


def _labels(sc: SceneSim, fr, t: float, g_local: np.ndarray, inst: np.ndarray) -> None:
    pose, speed, present = sc.traj.interpolate(t)
    counts = np.bincount(inst[inst >= 0].ravel(), minlength=len(sc.traj.specs))
    ego_from_global = invert_transform(g_local)
    ego_yaw = math.atan2(g_local[1, 0], g_local[0, 0])
    base = sc.agent_base(t)  # zeros on flat ground
    for i in range(1, len(sc.traj.specs)):
        if not present[i] or counts[i] == 0:
            continue
        p = libm.matmul(ego_from_global, np.array([pose[i, 0], pose[i, 1], base[i], 1.0]))
        if math.hypot(p[0], p[1]) > LABEL_RANGE:
            continue
        spec = sc.traj.specs[i]
        lab = fr.laser_labels.add()
        heading = (pose[i, 2] - ego_yaw + math.pi) % (2 * math.pi) - math.pi
        lab.box.center_x, lab.box.center_y, lab.box.center_z = float(p[0]), float(p[1]), (float(p[2]) + spec.height / 2
                                                                  if sc.terrain is not None else spec.height / 2)
        lab.box.length, lab.box.width, lab.box.height = spec.length, spec.width, spec.height
        lab.box.heading = float(heading)
        lab.metadata.speed_x = float(speed[i] * math.cos(heading))
        lab.metadata.speed_y = float(speed[i] * math.sin(heading))
        lab.type = L.KINDS[spec.kind][1]
        lab.id = f"{sc.name}-agent{i:05d}"
        lab.num_lidar_points_in_box = int(counts[i])
        lab.num_top_lidar_points_in_box = int(counts[i])
