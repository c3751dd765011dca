"""Waymo Open Dataset (perception v1) segments as an ogmbench source, without TensorFlow.

One ``*.tfrecord`` segment file is one scene; each record is a ``dataset_pb2.Frame`` (10 Hz) and
gives one :class:`~ogmbench.sources.base.LidarSweep`. Records are read with the project's own
TFRecord framing (:mod:`ogmbench.formats.tfrecord`: every length and data CRC is checked) and the
range images are turned into points by our own geometry (``notes/formats.md``, Waymo):

- row 0 of a range image is the highest beam: the row inclinations are ``beam_inclinations``
  sorted from highest to lowest, or, when that list is empty, the centres of ``H`` uniform bins
  between ``beam_inclination_min`` and ``beam_inclination_max`` (highest first);
- the azimuth of column ``j`` (of ``W``) is ``((W - j - 0.5) / W * 2 - 1) * pi`` minus the
  extrinsic's yaw ``atan2(E[1, 0], E[0, 0])`` (so the middle column looks along vehicle +x);
- the laser-frame point is ``r (cos(incl) cos(az), cos(incl) sin(az), sin(incl))``; the extrinsic
  ``E = vehicle_from_laser`` takes it to the vehicle frame; pixels with range <= 0 are no return;
- the TOP laser's per-pixel poses (``range_image_pose_compressed``: roll, pitch, yaw, x, y, z of
  ``world_from_vehicle`` at the time each pixel was fired, ``R = Rz(yaw) Ry(pitch) Rx(roll)``)
  correct the rolling shutter: ``vehicle = inv(frame pose) @ pixel pose @ E @ laser``.

The pipeline wants points in the SENSOR frame with ``ego_from_sensor``, so the corrected
vehicle-frame points are taken back with ``inv(E)`` of the TOP laser: ``LidarSweep.points`` are
TOP-laser-frame points, ``ego_from_sensor`` is the TOP extrinsic, ``global_from_ego`` the frame
pose and ``timestamp_us`` the frame's ``timestamp_micros``. With ``lasers=("TOP", "FRONT", ...)``
the returns of the other lasers are expressed in the same TOP-laser frame (their vehicle-frame
points taken back through ``inv(E_top)``), so the pipeline ray-casts all of them from the TOP
laser's position (an approximation for the short-range side lasers, see docs/sources.md).

Maps come from the ``map_features`` of the first frame (lanes, road edges, crosswalks, stop
signs, driveways) in the map frame, which is the world frame shifted by each frame's
``map_pose_offset`` (``map = world + offset``). They are rasterized once per scene in the map
frame at the grid resolution and resampled per frame with a nearest-neighbour SE(2) lookup.
Waymo has no drivable-area polygon: ``drivable_area`` is derived (lane centre lines buffered by
half a lane width, united, cut at the road edges, plus driveway polygons), see
:func:`drivable_area_polygons`.

API::

    src = WaymoSource("/data/waymo/validation")
    for info in src.scenes():
        reader = src.open_scene(info)
        for sweep in reader.sweeps():
            points = sweep.load_points()          # <np.float32: 6, n>, FrameError if unreadable
        front = reader.camera_images("CAM_FRONT")  # or "FRONT"
        raster = reader.map_rasterizer(GridSpec(), ("drivable_area", "ped_crossing", "stop_line"))
"""
from __future__ import annotations

import math
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, ClassVar, Sequence

import numba as nb
import numpy as np

from ogmbench.formats.tfrecord import masked_crc32c
from ogmbench.grid import GridSpec, invert_transform, se2_from_se3
from ogmbench.sources.base import SweepLimits, check_sweep
from ogmbench.sources.base import (CameraImage, FrameError, LidarSweep, SceneInfo, SourceError,
                                   hash_split, jpeg_reduction)
from ogmbench.sources.waymo_boxes import FrameBoxLoader
from ogmbench.store import safe_scene_name

__all__ = ["WaymoSource", "WaymoSceneReader", "LASER_NAMES", "CAMERA_NAMES", "MAP_LAYERS",
           "range_image_to_points", "row_inclinations", "column_azimuths",
           "drivable_area_polygons", "scene_name_from_path"]

#: Waymo ``LaserName`` values.
LASER_NAMES = {"TOP": 1, "FRONT": 2, "SIDE_LEFT": 3, "SIDE_RIGHT": 4, "REAR": 5}
#: Waymo ``CameraName`` values.
CAMERA_NAMES = {"FRONT": 1, "FRONT_LEFT": 2, "FRONT_RIGHT": 3, "SIDE_LEFT": 4, "SIDE_RIGHT": 5}
#: nuScenes-like channel names accepted by :meth:`WaymoSceneReader.camera_images`.
_CAMERA_ALIASES = {"CAM_FRONT": "FRONT", "CAM_FRONT_LEFT": "FRONT_LEFT",
                   "CAM_FRONT_RIGHT": "FRONT_RIGHT", "CAM_SIDE_LEFT": "SIDE_LEFT",
                   "CAM_SIDE_RIGHT": "SIDE_RIGHT"}
#: Map layers this source can rasterize (named like nuScenes' layers).
MAP_LAYERS = ("drivable_area", "ped_crossing", "stop_line")
#: Directory names that carry the official split.
_SPLIT_DIRS = {"training": "train", "validation": "val", "testing": "test",
               "train": "train", "val": "val", "test": "test"}
_FRAME_PERIOD_US = 100_000


def _dataset_pb2():
    try:
        from waymo_open_dataset import dataset_pb2
    except ImportError as e:  # pragma: no cover - installed with the project's instructions
        raise SourceError("waymo: the Waymo proto modules are missing: "
                          "pip install --no-deps waymo-open-dataset-tf-2-12-0==1.6.7") from e
    return dataset_pb2


# --------------------------------------------------------------------------------------------
# Scene names and files
# --------------------------------------------------------------------------------------------

def scene_name_from_path(path: str | os.PathLike) -> str:
    """Path-safe scene name of a segment file.

    Official files are named ``segment-<context name>_with_camera_labels.tfrecord``; the name is
    the context name (prefix ``segment-`` and suffixes ``_with_camera_labels`` /
    ``_with_no_camera_labels`` dropped). Characters outside ``[A-Za-z0-9_.-]`` become ``_``,
    runs of dots become ``_``, the name starts with a letter or digit and has at most 128
    characters; the result passes :func:`ogmbench.store.validate_scene_name`.
    """
    stem = Path(path).name
    if stem.endswith(".tfrecord"):
        stem = stem[: -len(".tfrecord")]
    if stem.startswith("segment-"):
        stem = stem[len("segment-"):]
    for suffix in ("_with_camera_labels", "_with_no_camera_labels"):
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
    try:
        return safe_scene_name(stem)
    except ValueError:
        raise SourceError(f"waymo: cannot derive a scene name from file {os.fspath(path)}") from None


def _split_of(path: Path, name: str) -> str:
    return _SPLIT_DIRS.get(path.parent.name.lower(), None) or hash_split(name)


# --------------------------------------------------------------------------------------------
# Records at byte offsets (framing of ogmbench.formats.tfrecord, random access)
# --------------------------------------------------------------------------------------------

@dataclass
class _Record:
    """Outcome of reading one record: data, or an error and whether the next record is reachable."""

    offset: int
    data: bytes | None
    length: int
    error: str = ""
    resumable: bool = True


def _read_record_at(f, path: str, offset: int, check_crc: bool = True) -> _Record:
    """Read the record starting at ``offset`` (framing as in :mod:`ogmbench.formats.tfrecord`)."""
    f.seek(offset)
    header = f.read(12)
    if len(header) < 12:
        return _Record(offset, None, 0, f"truncated record at byte offset {offset}: "
                       f"expected 12 header bytes, got {len(header)}", resumable=False)
    (length,) = struct.unpack("<Q", header[:8])
    (length_crc,) = struct.unpack("<I", header[8:])
    if check_crc and masked_crc32c(header[:8]) != length_crc:
        return _Record(offset, None, 0, f"length CRC mismatch in record at byte offset {offset}",
                       resumable=False)
    data = f.read(length)
    tail = f.read(4)
    if len(data) != length or len(tail) != 4:
        return _Record(offset, None, length, f"truncated record at byte offset {offset}: "
                       f"expected {length} data bytes", resumable=False)
    if check_crc and masked_crc32c(data) != struct.unpack("<I", tail)[0]:
        return _Record(offset, None, length, f"data CRC mismatch in record at byte offset {offset}")
    return _Record(offset, data, length)


def _read_frame_bytes(path: str, index: int, offset: int, check_crc: bool) -> bytes:
    """Data of record ``index`` at ``offset``; FrameError naming file, record and offset."""
    try:
        with open(path, "rb") as f:
            rec = _read_record_at(f, path, offset, check_crc)
    except OSError as e:
        raise FrameError(f"{path}: record {index} (byte offset {offset}): {e}") from e
    if rec.data is None:
        raise FrameError(f"{path}: record {index}: {rec.error}")
    return rec.data


# --------------------------------------------------------------------------------------------
# Range image geometry
# --------------------------------------------------------------------------------------------

def row_inclinations(beam_inclinations: Sequence[float], inclination_min: float,
                     inclination_max: float, height: int) -> np.ndarray:
    """Inclination of every range-image row, row 0 the highest beam.

    :param beam_inclinations: per-beam inclinations (radians) as stored, row H - 1 first (Waymo
        stores them lowest first), or empty.
    :return: <np.float64: H>: the given list reversed, as the official Waymo code reads it (row
        ``i`` gets entry ``H - 1 - i``; an unsorted list stays unsorted, as there). Empty
        ``beam_inclinations``: the centres of ``H`` uniform bins between min and max,
        ``max - (i + 0.5) (max - min) / H`` for row ``i``, decreasing.
    :raises ValueError: if a given list does not have H entries.
    """
    incl = np.asarray(beam_inclinations, dtype=np.float64).reshape(-1)
    if incl.size:
        if incl.size != height:
            raise ValueError(f"{incl.size} beam inclinations for a range image of {height} rows")
        return incl[::-1].copy()
    lo, hi = float(inclination_min), float(inclination_max)
    if hi < lo:
        lo, hi = hi, lo
    return hi - (np.arange(height) + 0.5) / height * (hi - lo)


def column_azimuths(width: int, vehicle_from_laser: np.ndarray) -> np.ndarray:
    """Laser-frame azimuth of every range-image column.

    :return: <np.float64: W> ``((W - j - 0.5) / W * 2 - 1) * pi - atan2(E[1, 0], E[0, 0])``.
    """
    e = np.asarray(vehicle_from_laser, dtype=np.float64)
    yaw = math.atan2(e[1, 0], e[0, 0])
    j = np.arange(width, dtype=np.float64)
    return ((width - j - 0.5) / width * 2.0 - 1.0) * math.pi - yaw


@nb.njit(cache=True)
def _range_image_kernel(image, inclination, azimuth, out_from_laser, vehicle_from_laser,
                        out_from_vehicle, pixel_pose, world_from_frame, laser_id):
    """Points of one range image (see :func:`range_image_to_points` for the NumPy meaning).

    :param image: <np.float32: H, W, 4> range, intensity, elongation, no-label-zone.
    :param inclination: <np.float64: H>. :param azimuth: <np.float64: W>.
    :param out_from_laser: <np.float64: 4, 4> used when there is no pixel pose.
    :param vehicle_from_laser, out_from_vehicle, world_from_frame: <np.float64: 4, 4>.
    :param pixel_pose: <np.float32: H, W, 6> or an array with H = 0 (no pixel poses).
    :return: <np.float32: 6, n> (x, y, z, intensity, elongation, laser_id), row-major pixels.
    """
    h, w = image.shape[0], image.shape[1]
    n = 0
    for i in range(h):
        for j in range(w):
            if image[i, j, 0] > 0:
                n += 1
    out = np.empty((6, n), np.float32)
    cos_i, sin_i = np.cos(inclination), np.sin(inclination)
    cos_a, sin_a = np.cos(azimuth), np.sin(azimuth)
    use_pose = pixel_pose.shape[0] == h and pixel_pose.shape[1] == w
    e, o, f, m = vehicle_from_laser, out_from_vehicle, world_from_frame, out_from_laser
    # per-column cache of the last pixel pose's rotation (rolling shutter: poses vary by column)
    cache_rpy = np.full((w, 3), np.nan)
    rot = np.zeros((w, 3, 3))
    k = 0
    for i in range(h):
        for j in range(w):
            r = image[i, j, 0]
            if not r > 0:
                continue
            sx = r * cos_i[i] * cos_a[j]
            sy = r * cos_i[i] * sin_a[j]
            sz = r * sin_i[i]
            if use_pose:
                roll, pitch, yaw = pixel_pose[i, j, 0], pixel_pose[i, j, 1], pixel_pose[i, j, 2]
                if not (roll == cache_rpy[j, 0] and pitch == cache_rpy[j, 1]
                        and yaw == cache_rpy[j, 2]):
                    cr, sr = math.cos(roll), math.sin(roll)
                    cp, sp = math.cos(pitch), math.sin(pitch)
                    cy, sy_ = math.cos(yaw), math.sin(yaw)
                    # Rz(yaw) @ Ry(pitch) @ Rx(roll)
                    rot[j, 0, 0] = cy * cp
                    rot[j, 0, 1] = cy * sp * sr - sy_ * cr
                    rot[j, 0, 2] = cy * sp * cr + sy_ * sr
                    rot[j, 1, 0] = sy_ * cp
                    rot[j, 1, 1] = sy_ * sp * sr + cy * cr
                    rot[j, 1, 2] = sy_ * sp * cr - cy * sr
                    rot[j, 2, 0] = -sp
                    rot[j, 2, 1] = cp * sr
                    rot[j, 2, 2] = cp * cr
                    cache_rpy[j, 0], cache_rpy[j, 1], cache_rpy[j, 2] = roll, pitch, yaw
                # vehicle point at the pixel's time: E @ s
                qx = e[0, 0] * sx + e[0, 1] * sy + e[0, 2] * sz + e[0, 3]
                qy = e[1, 0] * sx + e[1, 1] * sy + e[1, 2] * sz + e[1, 3]
                qz = e[2, 0] * sx + e[2, 1] * sy + e[2, 2] * sz + e[2, 3]
                # world point relative to the frame pose's origin (keeps float64 precision):
                # R_pixel @ q + (t_pixel - t_frame)
                p = rot[j]
                wx = p[0, 0] * qx + p[0, 1] * qy + p[0, 2] * qz + (pixel_pose[i, j, 3] - f[0, 3])
                wy = p[1, 0] * qx + p[1, 1] * qy + p[1, 2] * qz + (pixel_pose[i, j, 4] - f[1, 3])
                wz = p[2, 0] * qx + p[2, 1] * qy + p[2, 2] * qz + (pixel_pose[i, j, 5] - f[2, 3])
                # into the vehicle frame of the frame pose: R_F^T @ w
                vx = f[0, 0] * wx + f[1, 0] * wy + f[2, 0] * wz
                vy = f[0, 1] * wx + f[1, 1] * wy + f[2, 1] * wz
                vz = f[0, 2] * wx + f[1, 2] * wy + f[2, 2] * wz
                out[0, k] = o[0, 0] * vx + o[0, 1] * vy + o[0, 2] * vz + o[0, 3]
                out[1, k] = o[1, 0] * vx + o[1, 1] * vy + o[1, 2] * vz + o[1, 3]
                out[2, k] = o[2, 0] * vx + o[2, 1] * vy + o[2, 2] * vz + o[2, 3]
            else:
                out[0, k] = m[0, 0] * sx + m[0, 1] * sy + m[0, 2] * sz + m[0, 3]
                out[1, k] = m[1, 0] * sx + m[1, 1] * sy + m[1, 2] * sz + m[1, 3]
                out[2, k] = m[2, 0] * sx + m[2, 1] * sy + m[2, 2] * sz + m[2, 3]
            out[3, k] = image[i, j, 1]
            out[4, k] = image[i, j, 2]
            out[5, k] = laser_id
            k += 1
    return out


_NO_POSE = np.zeros((0, 0, 6), np.float32)


def range_image_to_points(image: np.ndarray, inclination: np.ndarray,
                          vehicle_from_laser: np.ndarray, *,
                          out_from_vehicle: np.ndarray | None = None,
                          pixel_pose: np.ndarray | None = None,
                          world_from_vehicle: np.ndarray | None = None,
                          laser_id: int = 1) -> np.ndarray:
    """Points of one range image, in the frame ``out``.

    NumPy meaning (``incl = inclination[:, None]``, ``az = column_azimuths(W, E)[None, :]``,
    ``r = image[..., 0]``, ``E = vehicle_from_laser``)::

        laser = r * [cos(incl) cos(az), cos(incl) sin(az), sin(incl)]        # <3, H, W>
        vehicle = E @ laser                                                  # at pixel time
        if pixel_pose is not None:                                           # TOP only
            vehicle = inv(world_from_vehicle) @ pose_matrix(pixel_pose) @ vehicle
        out = out_from_vehicle @ vehicle           (default out_from_vehicle = inv(E): laser frame)
        keep pixels with r > 0, in row-major order

    :param image: <np.float32: H, W, 4+> (range, intensity, elongation, ...).
    :param inclination: <np.float64: H> per row, row 0 the highest (:func:`row_inclinations`).
    :param vehicle_from_laser: <np.float64: 4, 4> the laser's extrinsic.
    :param out_from_vehicle: <np.float64: 4, 4>; default ``inv(vehicle_from_laser)``.
    :param pixel_pose: <np.float32: H, W, 6> roll, pitch, yaw, x, y, z of ``world_from_vehicle``
        per pixel, or None.
    :param world_from_vehicle: <np.float64: 4, 4> the frame pose (needed with ``pixel_pose``).
    :return: <np.float32: 6, n> rows x, y, z, intensity, elongation, laser_id.
    """
    image = np.ascontiguousarray(image, dtype=np.float32)
    if image.ndim != 3 or image.shape[2] < 3:
        raise ValueError(f"range image must have shape (H, W, 3+), got {image.shape}")
    h, w = image.shape[:2]
    inclination = np.ascontiguousarray(inclination, dtype=np.float64)
    if inclination.shape != (h,):
        raise ValueError(f"inclination must have shape ({h},), got {inclination.shape}")
    e = np.ascontiguousarray(vehicle_from_laser, dtype=np.float64)
    o = invert_transform(e) if out_from_vehicle is None else np.ascontiguousarray(
        out_from_vehicle, dtype=np.float64)
    if pixel_pose is None:
        pose = _NO_POSE
        f = np.eye(4)
    else:
        pose = np.ascontiguousarray(pixel_pose, dtype=np.float32)
        if pose.shape != (h, w, 6):
            raise ValueError(f"pixel pose must have shape ({h}, {w}, 6), got {pose.shape}")
        if world_from_vehicle is None:
            raise ValueError("world_from_vehicle (the frame pose) is needed with pixel poses")
        f = np.ascontiguousarray(world_from_vehicle, dtype=np.float64)
    out_from_laser = o @ e
    if out_from_vehicle is None:
        out_from_laser = np.eye(4)  # inv(E) @ E, exactly
    return _range_image_kernel(image, inclination, column_azimuths(w, e), out_from_laser, e, o,
                               pose, f, float(laser_id))


def _matrix_float(data: bytes, what: str, channels: int) -> np.ndarray:
    """Decode a zlib-compressed ``MatrixFloat`` to <np.float32: H, W, channels>."""
    pb = _dataset_pb2()
    try:
        raw = zlib.decompress(data)
    except zlib.error as e:
        raise ValueError(f"{what}: not zlib data ({e})") from None
    try:
        m = pb.MatrixFloat.FromString(raw)
    except Exception as e:  # noqa: BLE001 - protobuf raises its own DecodeError
        raise ValueError(f"{what}: not a MatrixFloat ({e})") from None
    dims = tuple(int(d) for d in m.shape.dims)
    arr = np.array(m.data, dtype=np.float32)
    if len(dims) != 3 or dims[2] != channels or int(np.prod(dims)) != arr.size:
        raise ValueError(f"{what}: shape {list(dims)} with {arr.size} values, "
                         f"expected [H, W, {channels}]")
    return arr.reshape(dims)


# --------------------------------------------------------------------------------------------
# Maps
# --------------------------------------------------------------------------------------------

def _polyline(points) -> np.ndarray:
    """<np.float64: n, 2> x, y of repeated MapPoint."""
    return np.array([(p.x, p.y) for p in points], dtype=np.float64).reshape(-1, 2)


def drivable_area_polygons(lanes: list[np.ndarray], road_edges: list[np.ndarray],
                           driveways: list[np.ndarray], lane_half_width: float,
                           clip_to_road_edges: bool = True, close_gaps: float = 0.0):
    """The derived drivable area (Waymo maps have no drivable polygon).

    1. every lane centre polyline is buffered by ``lane_half_width`` (flat caps at its ends, so
       consecutive lanes join without bulging into the crossing road);
    2. the buffers are united; with ``close_gaps > 0`` (metres) the union is closed
       morphologically (``buffer(+close_gaps).buffer(-close_gaps)``), which fills junctions whose
       lanes stop at the junction and slivers between lanes narrower than the gap;
    3. with ``clip_to_road_edges``, the union is cut along the road-edge polylines and only the
       pieces that contain a stretch of lane centre line are kept: a buffer that spills over a
       curb loses the part beyond it;
    4. driveway polygons, when present, are added.

    :param lanes, road_edges: lists of <np.float64: n, 2> polylines (map frame).
    :param driveways: list of <np.float64: n, 2> polygon rings.
    :return: a shapely (Multi)Polygon, possibly empty.
    """
    import shapely
    from shapely.geometry import LineString, Point, Polygon
    from shapely.ops import polygonize, unary_union

    lines = [LineString(p) if len(p) > 1 else Point(p[0]) for p in lanes if len(p)]
    if not lines:
        area = Polygon()
    else:
        area = unary_union([g.buffer(lane_half_width, cap_style="flat") if g.geom_type != "Point"
                            else g.buffer(lane_half_width) for g in lines])
        if close_gaps > 0:
            area = area.buffer(close_gaps).buffer(-close_gaps)
        edges = [LineString(p) for p in road_edges if len(p) > 1]
        if clip_to_road_edges and edges and not area.is_empty:
            edge_union = unary_union(edges).intersection(area.buffer(1e-6))
            if not edge_union.is_empty:
                faces = list(polygonize(unary_union([area.boundary, edge_union])))
                centre = unary_union(lines)
                keep = [f for f in faces if f.intersection(centre).length > 1e-6
                        or f.buffer(-1e-6).intersects(centre)]
                if keep:
                    area = unary_union(keep)
    rings = [Polygon(p) for p in driveways if len(p) >= 3]
    rings = [shapely.make_valid(r) for r in rings]
    if rings:
        area = unary_union([area, *rings])
    return area


def _stop_line_polygons(stop_signs, lanes_by_id: dict[int, np.ndarray], half_width: float,
                        depth: float):
    """Stop lines derived from stop signs: across each controlled lane, nearest the sign.

    A rectangle ``2 * half_width`` wide across the lane and ``depth`` long along it, centred on
    the lane polyline point nearest the sign. Signs without known lanes give nothing.
    """
    from shapely.geometry import Polygon

    polys = []
    for pos, lane_ids in stop_signs:
        for lid in lane_ids:
            lane = lanes_by_id.get(int(lid))
            if lane is None or len(lane) < 2:
                continue
            k = int(np.argmin(np.hypot(lane[:, 0] - pos[0], lane[:, 1] - pos[1])))
            a, b = lane[max(k - 1, 0)], lane[min(k + 1, len(lane) - 1)]
            d = b - a
            n = float(np.hypot(*d))
            if n < 1e-9:
                continue
            t = d / n
            nrm = np.array([-t[1], t[0]])
            c = lane[k]
            polys.append(Polygon([c + s1 * depth / 2 * t + s2 * half_width * nrm
                                  for s1, s2 in ((-1, -1), (1, -1), (1, 1), (-1, 1))]))
    return polys


def _fill(canvas: np.ndarray, geom, x0: float, y0: float, res: float) -> None:
    """Fill a shapely (Multi)Polygon into ``canvas`` (row i at y0 + (i + 0.5) res), in place."""
    import cv2

    if geom is None or geom.is_empty:
        return
    shift = 8
    scale = float(1 << shift)
    geoms = getattr(geom, "geoms", [geom])
    for g in geoms:
        if g.geom_type == "GeometryCollection" or hasattr(g, "geoms"):
            _fill(canvas, g, x0, y0, res)
            continue
        if g.geom_type != "Polygon" or g.is_empty:
            continue
        contours = []
        for ring in (g.exterior, *g.interiors):
            xy = np.asarray(ring.coords, dtype=np.float64)[:, :2]
            px = np.round(((xy[:, 0] - x0) / res - 0.5) * scale).astype(np.int64)
            py = np.round(((xy[:, 1] - y0) / res - 0.5) * scale).astype(np.int64)
            contours.append(np.stack([px, py], axis=1).astype(np.int32).reshape(-1, 1, 2))
        cv2.fillPoly(canvas, contours, 1, lineType=cv2.LINE_8, shift=shift)


@dataclass
class _WorldRaster:
    """Map layers rasterized in the map frame.

    Cell (i, j) has its centre at (x0 + (j + 0.5) res, y0 + (i + 0.5) res).
    """

    layers: np.ndarray        # <np.uint8: n_layers, rows, cols>
    x0: float
    y0: float
    resolution: float


def _lookup_nearest(world: np.ndarray, x: np.ndarray, y: np.ndarray, x0: float, y0: float,
                        res: float) -> np.ndarray:
    """Nearest-neighbour lookup of map-frame points ``(x, y)`` <H, W> in ``world`` <L, R, C>."""
    j = np.floor((x - x0) / res).astype(np.int64)
    i = np.floor((y - y0) / res).astype(np.int64)
    inside = (i >= 0) & (i < world.shape[1]) & (j >= 0) & (j < world.shape[2])
    out = np.zeros((world.shape[0],) + x.shape, np.uint8)
    out[:, inside] = world[:, i[inside], j[inside]]
    return out


# --------------------------------------------------------------------------------------------
# The source
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class WaymoSource:
    """Waymo Open Dataset perception segments (``*.tfrecord``), one scene per file.

    :param root: a directory searched recursively for ``*.tfrecord``, a single segment file, or a
        sequence of such paths.
    :param lasers: lasers whose returns form a sweep (names of :data:`LASER_NAMES`); the first
        one's frame is the sensor frame of the sweep (default TOP only).
    :param returns: range-image returns to use, ``(1,)`` or ``(1, 2)``.
    :param lane_half_width: metres each side of a lane centre line counted as drivable.
    :param clip_to_road_edges: cut the buffered lanes at road edges (see
        :func:`drivable_area_polygons`).
    :param close_gaps: radius (metres) of a morphological closing of the lane buffers, 0 = off
        (see :func:`drivable_area_polygons`).
    :param stop_line_depth: length along the lane of a derived stop line, metres.
    :param check_crc: verify TFRecord CRCs (default; off only to salvage data).
    """

    root: str | tuple[str, ...]
    lasers: tuple[str, ...] = ("TOP",)
    returns: tuple[int, ...] = (1,)
    lane_half_width: float = 1.8
    clip_to_road_edges: bool = True
    close_gaps: float = 0.0
    stop_line_depth: float = 1.0
    check_crc: bool = True
    name: ClassVar[str] = "waymo"

    def __post_init__(self) -> None:
        roots = (self.root,) if isinstance(self.root, (str, os.PathLike)) else tuple(self.root)
        object.__setattr__(self, "root", tuple(os.fspath(r) for r in roots))
        lasers = (self.lasers,) if isinstance(self.lasers, str) else tuple(self.lasers)
        lasers = tuple(s.upper() for s in lasers)
        if lasers == ("ALL",):
            lasers = tuple(LASER_NAMES)
        bad = [s for s in lasers if s not in LASER_NAMES]
        if bad or not lasers or len(set(lasers)) != len(lasers):
            raise SourceError(f"waymo: lasers must be distinct names of {', '.join(LASER_NAMES)} "
                              f"(or 'all'), got {list(self.lasers)}")
        object.__setattr__(self, "lasers", lasers)
        returns = tuple(int(r) for r in ((self.returns,) if isinstance(self.returns, int)
                                         else self.returns))
        if (not returns or any(r not in (1, 2) for r in returns)
                or len(set(returns)) != len(returns)):
            raise SourceError(f"waymo: returns must be (1,), (2,) or (1, 2), got {self.returns!r}")
        object.__setattr__(self, "returns", returns)
        if not (isinstance(self.close_gaps, (int, float)) and math.isfinite(self.close_gaps)
                and self.close_gaps >= 0):
            raise SourceError(f"waymo: close_gaps must be a number >= 0, got {self.close_gaps!r}")
        for name in ("lane_half_width", "stop_line_depth"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SourceError(f"waymo: {name} must be a positive number, got {v!r}")

    def segment_files(self) -> list[Path]:
        """The segment files under :attr:`root`, sorted; SourceError if there are none."""
        files: list[Path] = []
        for r in self.root:
            p = Path(r)
            if p.is_dir():
                found = sorted(q for q in p.rglob("*.tfrecord") if q.is_file())
                if not found:
                    raise SourceError(f"waymo: no *.tfrecord files under {r}")
                files.extend(found)
            elif p.is_file() and p.name.endswith(".tfrecord"):
                files.append(p)
            elif p.exists():
                raise SourceError(f"waymo: {r} is neither a directory nor a .tfrecord file")
            else:
                raise SourceError(f"waymo: {r} does not exist (expected a directory of "
                                  "*.tfrecord segment files)")
        return files

    def scenes(self) -> list[SceneInfo]:
        """One scene per segment file; split from the parent directory name
        (training/validation/testing, or train/val/test) else :func:`hash_split`."""
        out, seen = [], {}
        for path in self.segment_files():
            name = scene_name_from_path(path)
            if name in seen and seen[name] != path.resolve():
                raise SourceError(f"waymo: two segment files give scene name {name!r}: "
                                  f"{seen[name]} and {path}")
            if name in seen:
                continue
            seen[name] = path.resolve()
            out.append(SceneInfo(name=name, split=_split_of(path, name), key=str(path.resolve())))
        return out

    def open_scene(self, info: SceneInfo) -> "WaymoSceneReader":
        if not os.path.isfile(info.key):
            raise SourceError(f"waymo: segment file {info.key} of scene {info.name} does not exist")
        return WaymoSceneReader(self, info)


@dataclass
class _FrameEntry:
    """What the index pass keeps of one record (everything else is re-read lazily)."""

    index: int
    offset: int
    timestamp_us: int | None = None
    pose: np.ndarray | None = None               # world_from_vehicle
    extrinsic: np.ndarray | None = None          # vehicle_from_laser of the first laser
    map_offset: tuple[float, float] = (0.0, 0.0)
    cameras: dict = field(default_factory=dict)  # camera name -> image timestamp_us
    has_map: bool = False
    error: str = ""


class WaymoSceneReader:
    """One segment file. The file is indexed on first use (one pass: offsets, times, poses)."""

    def __init__(self, source: WaymoSource, info: SceneInfo):
        self.source = source
        self.info = info
        self.path = info.key
        self._entries: list[_FrameEntry] | None = None
        self._camera_sizes: dict[int, tuple[int, int]] = {}   # camera -> (height, width)

    # ----- index -----------------------------------------------------------------------------
    def _index(self) -> list[_FrameEntry]:
        if self._entries is not None:
            return self._entries
        pb = _dataset_pb2()
        first_laser = LASER_NAMES[self.source.lasers[0]]
        entries: list[_FrameEntry] = []
        try:
            size = os.path.getsize(self.path)
            f = open(self.path, "rb")
        except OSError as e:
            raise SourceError(f"waymo: cannot read {self.path}: {e.strerror or e}") from None
        with f:
            offset, index = 0, 0
            while offset < size:
                rec = _read_record_at(f, self.path, offset, self.source.check_crc)
                e = _FrameEntry(index, offset)
                if rec.data is None:
                    e.error = rec.error
                else:
                    try:
                        frame = pb.Frame.FromString(rec.data)
                        e.timestamp_us = int(frame.timestamp_micros)
                        pose = np.asarray(frame.pose.transform, dtype=np.float64)
                        if pose.shape != (16,) or not np.all(np.isfinite(pose)):
                            raise ValueError(f"frame pose has {pose.size} values, expected 16")
                        e.pose = pose.reshape(4, 4)
                        for c in frame.context.laser_calibrations:
                            if c.name == first_laser and len(c.extrinsic.transform) == 16:
                                e.extrinsic = np.asarray(c.extrinsic.transform,
                                                         dtype=np.float64).reshape(4, 4)
                        e.has_map = len(frame.map_features) > 0
                        if frame.HasField("map_pose_offset"):
                            e.map_offset = (frame.map_pose_offset.x, frame.map_pose_offset.y)
                        if not self._camera_sizes:
                            self._camera_sizes = {int(c.name): (int(c.height), int(c.width))
                                                  for c in frame.context.camera_calibrations}
                        for im in frame.images:
                            t = (int(round(im.pose_timestamp * 1e6)) if im.pose_timestamp > 0
                                 else e.timestamp_us)
                            e.cameras[int(im.name)] = t
                    except Exception as ex:  # noqa: BLE001 - DecodeError and bad fields alike
                        e = _FrameEntry(index, offset, error=f"not a Waymo Frame ({ex})")
                entries.append(e)
                if not rec.resumable:
                    break
                offset += 16 + rec.length
                index += 1
        good = [e for e in entries if not e.error]
        if not good:
            why = entries[0].error if entries else "the file is empty"
            raise SourceError(f"waymo: {self.path}: no readable frame ({why})")
        _fill_unreadable(entries)
        entries.sort(key=lambda e: (e.timestamp_us, e.index))
        self._entries = entries
        return entries

    # ----- sweeps ----------------------------------------------------------------------------
    def sweeps(self) -> list[LidarSweep]:
        """One sweep per frame, in time order. Unreadable records stay in the list (their time
        estimated from the neighbours) and raise :class:`FrameError` when loaded."""
        out = []
        for e in self._index():
            ext = e.extrinsic if e.extrinsic is not None else np.eye(4)
            out.append(LidarSweep(timestamp_us=int(e.timestamp_us),
                                  points=_PointLoader(self.source, self.path, e),
                                  ego_from_sensor=ext.copy(), global_from_ego=e.pose.copy(),
                                  path=f"{self.path}#record{e.index}",
                                  boxes=FrameBoxLoader(self.path, e.index, e.offset,
                                                       self.source.check_crc)))
        return out

    # ----- cameras ---------------------------------------------------------------------------
    def camera_images(self, channel: str, min_size: tuple[int, int] | None = None
                      ) -> list[CameraImage]:
        """Images of one camera (``FRONT``, ``FRONT_LEFT``, ... or ``CAM_FRONT``, ...), JPEG
        decoded to RGB on load; empty if the segment has no such camera.

        :param min_size: (rows, cols) the decoded image must keep: with the camera's size from
            ``context.camera_calibrations``, JPEGs are decoded at 1/2, 1/4 or 1/8 scale (DCT
            scaling) when that stays at least this large.
        """
        key = _CAMERA_ALIASES.get(channel.upper(), channel.upper())
        if key not in CAMERA_NAMES:
            raise SourceError(f"waymo: unknown camera {channel!r}; Waymo cameras are "
                              f"{', '.join(CAMERA_NAMES)} (or CAM_FRONT, ...)")
        cam = CAMERA_NAMES[key]
        entries = self._index()
        height, width = self._camera_sizes.get(cam, (0, 0))
        reduce = jpeg_reduction(height, width, min_size)
        return [CameraImage(timestamp_us=e.cameras[cam], channel=key,
                            load=_ImageLoader(self.path, e.index, e.offset, cam,
                                              self.source.check_crc, reduce),
                            path=f"{self.path}#record{e.index}")
                for e in entries if cam in e.cameras]

    # ----- maps ------------------------------------------------------------------------------
    def map_rasterizer(self, grid: GridSpec, layers: tuple[str, ...]
                       ) -> Callable[[np.ndarray], np.ndarray] | None:
        """``global_from_ego -> <np.uint8: n_layers, H, W>`` (0/1), or None without map features.

        The map is rasterized once in the map frame over the scene's trajectory (plus the grid's
        half diagonal) at ``grid.resolution``; each call resamples it ego-centric (grid rule,
        nearest neighbour, planar pose: yaw and x, y of ``global_from_ego`` plus the
        ``map_pose_offset`` of the frame nearest in position).
        """
        layers = tuple(layers)
        bad = [name for name in layers if name not in MAP_LAYERS]
        if bad:
            raise SourceError(f"waymo: map layers {bad} are not available; "
                              f"Waymo maps give {', '.join(MAP_LAYERS)}")
        entries = [e for e in self._index() if not e.error]
        features = self._map_features(entries)
        if features is None:
            return None
        world = self._rasterize_world(features, entries, grid, layers)
        positions = np.array([e.pose[:2, 3] for e in entries])
        offsets = np.array([e.map_offset for e in entries])
        cx, cy = grid.cell_centres()
        ego_xy = np.stack([cx.ravel(), cy.ravel()])

        def rasterize(global_from_ego: np.ndarray) -> np.ndarray:
            m = np.asarray(global_from_ego, dtype=np.float64)
            if m.shape != (4, 4) or not np.all(np.isfinite(m)):
                raise ValueError(f"global_from_ego must be a finite 4x4 transform, got {m.shape}")
            k = int(np.argmin(np.hypot(positions[:, 0] - m[0, 3], positions[:, 1] - m[1, 3])))
            se2 = se2_from_se3(m)
            xy = se2[:2, :2] @ ego_xy + (se2[:2, 2] + offsets[k])[:, None]
            out = _lookup_nearest(world.layers, xy[0].reshape(grid.shape),
                                      xy[1].reshape(grid.shape), world.x0, world.y0,
                                      world.resolution)
            return out

        return rasterize

    def _map_features(self, entries: list[_FrameEntry]):
        """Map features of the first record that has any (Waymo: the first frame), or None."""
        with_map = [e for e in entries if e.has_map]
        if not with_map:
            return None
        e = min(with_map, key=lambda x: x.index)
        frame = _dataset_pb2().Frame.FromString(_read_frame_bytes(self.path, e.index, e.offset,
                                                                  self.source.check_crc))
        return frame.map_features

    def _rasterize_world(self, features, entries, grid: GridSpec, layers) -> _WorldRaster:
        lanes, lanes_by_id, edges, crosswalks, driveways, stops = [], {}, [], [], [], []
        for mf in features:
            kind = mf.WhichOneof("feature_data")
            if kind == "lane":
                p = _polyline(mf.lane.polyline)
                lanes.append(p)
                lanes_by_id[int(mf.id)] = p
            elif kind == "road_edge":
                edges.append(_polyline(mf.road_edge.polyline))
            elif kind == "crosswalk":
                crosswalks.append(_polyline(mf.crosswalk.polygon))
            elif kind == "driveway":
                driveways.append(_polyline(mf.driveway.polygon))
            elif kind == "stop_sign":
                stops.append(((mf.stop_sign.position.x, mf.stop_sign.position.y),
                              list(mf.stop_sign.lane)))
        res = float(grid.resolution)
        centres = (np.array([e.pose[:2, 3] for e in entries])
                   + np.array([e.map_offset for e in entries]))
        margin = math.hypot(*grid.extent[1::2]) + 2 * res
        x0 = math.floor((centres[:, 0].min() - margin) / res) * res
        y0 = math.floor((centres[:, 1].min() - margin) / res) * res
        cols = int(math.ceil((centres[:, 0].max() + margin - x0) / res))
        rows = int(math.ceil((centres[:, 1].max() + margin - y0) / res))
        if rows * cols * len(layers) > 64_000_000:
            raise SourceError(f"waymo: {self.path}: trajectory spans {rows * res:.0f} x "
                              f"{cols * res:.0f} m, too large to rasterize the map")
        world = np.zeros((len(layers), rows, cols), np.uint8)
        # only features near the raster matter (a segment's map reaches far beyond its drive)
        pad = self.source.lane_half_width + self.source.close_gaps + 2.0
        box = (x0 - pad, y0 - pad, x0 + cols * res + pad, y0 + rows * res + pad)

        def near(p: np.ndarray) -> bool:
            return bool(len(p)) and not (p[:, 0].max() < box[0] or p[:, 0].min() > box[2]
                                         or p[:, 1].max() < box[1] or p[:, 1].min() > box[3])

        lanes, edges = [p for p in lanes if near(p)], [p for p in edges if near(p)]
        crosswalks, driveways = [p for p in crosswalks if near(p)], [p for p in driveways if near(p)]
        from shapely.geometry import Polygon
        import shapely
        for li, layer in enumerate(layers):
            if layer == "drivable_area":
                geom = drivable_area_polygons(lanes, edges, driveways, self.source.lane_half_width,
                                              self.source.clip_to_road_edges,
                                              self.source.close_gaps)
                _fill(world[li], geom, x0, y0, res)
            elif layer == "ped_crossing":
                for ring in crosswalks:
                    if len(ring) >= 3:
                        _fill(world[li], shapely.make_valid(Polygon(ring)), x0, y0, res)
            elif layer == "stop_line":
                for poly in _stop_line_polygons(stops, lanes_by_id, self.source.lane_half_width,
                                                self.source.stop_line_depth):
                    _fill(world[li], poly, x0, y0, res)
        return _WorldRaster(world, x0, y0, res)


def _fill_unreadable(entries: list[_FrameEntry]) -> None:
    """Give unreadable records a time and pose from their readable neighbours, in place.

    Time: linear between the nearest readable records before and after (by record index), or
    100 ms steps from the one neighbour; pose and extrinsic: the nearest readable record's.
    """
    good = [e for e in entries if not e.error]
    idx = np.array([e.index for e in good])
    ts = np.array([e.timestamp_us for e in good], dtype=np.float64)
    for e in entries:
        if not e.error:
            continue
        k = int(np.searchsorted(idx, e.index))
        before = good[k - 1] if k > 0 else None
        after = good[k] if k < len(good) else None
        if before is not None and after is not None:
            w = (e.index - before.index) / (after.index - before.index)
            e.timestamp_us = int(round(ts[k - 1] + w * (ts[k] - ts[k - 1])))
        elif before is not None:
            e.timestamp_us = before.timestamp_us + (e.index - before.index) * _FRAME_PERIOD_US
        else:
            e.timestamp_us = after.timestamp_us - (after.index - e.index) * _FRAME_PERIOD_US
        near = min(good, key=lambda g: abs(g.index - e.index))
        e.pose = near.pose
        e.extrinsic = near.extrinsic
        e.map_offset = near.map_offset


@dataclass
class _PointLoader:
    """Picklable lazy loader of one sweep's points (see :meth:`WaymoSource` module docs)."""

    source: WaymoSource
    path: str
    entry: _FrameEntry

    def __call__(self) -> np.ndarray:
        e = self.entry
        where = f"{self.path}: record {e.index}"
        if e.error:
            raise FrameError(f"{where}: {e.error}")
        data = _read_frame_bytes(self.path, e.index, e.offset, self.source.check_crc)
        try:
            frame = _dataset_pb2().Frame.FromString(data)
        except Exception as ex:  # noqa: BLE001
            raise FrameError(f"{where} (byte offset {e.offset}): not a Waymo Frame ({ex})"
                             ) from None
        points = frame_points(frame, self.source.lasers, self.source.returns, where)
        check_sweep(points, where, WAYMO_LIMITS)
        return points


# Waymo stores intensity as an unbounded non-negative float and no ring per point (the range
# image row is the beam); its lasers are rated to 75 m, so a return beyond 300 m is damage.
WAYMO_LIMITS = SweepLimits(max_range_m=300.0, intensity=(0.0, float("inf")))


def frame_points(frame, lasers: tuple[str, ...] = ("TOP",), returns: tuple[int, ...] = (1,),
                 where: str = "frame") -> np.ndarray:
    """Points of a parsed ``dataset_pb2.Frame`` in the frame of ``lasers[0]``.

    :return: <np.float32: 6, n> rows x, y, z, intensity, elongation, laser name (LaserName).
    :raises FrameError: a laser, its calibration or range image is missing or malformed.
    """
    calibs = {int(c.name): c for c in frame.context.laser_calibrations}
    by_name = {int(las.name): las for las in frame.lasers}
    pose = np.asarray(frame.pose.transform, dtype=np.float64)
    if pose.shape != (16,):
        raise FrameError(f"{where}: frame pose has {pose.size} values, expected 16")
    world_from_vehicle = pose.reshape(4, 4)
    ref = LASER_NAMES[lasers[0]]
    if ref not in calibs or len(calibs[ref].extrinsic.transform) != 16:
        raise FrameError(f"{where}: no calibration for laser {lasers[0]}")
    ref_from_vehicle = invert_transform(
        np.asarray(calibs[ref].extrinsic.transform, dtype=np.float64).reshape(4, 4))
    parts = []
    for lname in lasers:
        lid = LASER_NAMES[lname]
        if lid not in calibs or len(calibs[lid].extrinsic.transform) != 16:
            raise FrameError(f"{where}: no calibration for laser {lname}")
        if lid not in by_name:
            raise FrameError(f"{where}: laser {lname} is missing from the frame")
        calib, laser = calibs[lid], by_name[lid]
        e = np.asarray(calib.extrinsic.transform, dtype=np.float64).reshape(4, 4)
        pixel_pose = None
        if lid == LASER_NAMES["TOP"] and laser.ri_return1.range_image_pose_compressed:
            try:
                pixel_pose = _matrix_float(laser.ri_return1.range_image_pose_compressed,
                                           f"laser {lname} pixel pose", 6)
            except ValueError as ex:
                raise FrameError(f"{where}: {ex}") from None
        for ret in returns:
            ri = laser.ri_return1 if ret == 1 else laser.ri_return2
            what = f"laser {lname} return {ret} range image"
            try:
                if ri.range_image_compressed:
                    image = _matrix_float(ri.range_image_compressed, what, 4)
                elif len(ri.range_image.data):
                    dims = tuple(ri.range_image.shape.dims)
                    image = np.array(ri.range_image.data, np.float32)
                    if len(dims) != 3 or dims[2] != 4 or int(np.prod(dims)) != image.size:
                        raise ValueError(f"{what}: shape {list(dims)}, expected [H, W, 4]")
                    image = image.reshape(dims)
                else:
                    raise ValueError(f"{what} is empty")
                h, w = image.shape[:2]
                incl = row_inclinations(calib.beam_inclinations, calib.beam_inclination_min,
                                        calib.beam_inclination_max, h)
                if pixel_pose is not None and pixel_pose.shape[:2] != (h, w):
                    raise ValueError(f"laser {lname} pixel pose is {pixel_pose.shape[:2]}, "
                                     f"range image {(h, w)}")
            except ValueError as ex:
                raise FrameError(f"{where}: {ex}") from None
            # the reference laser's own points stay in its frame (default inv(E)); the other
            # lasers' vehicle-frame points are taken into that frame
            parts.append(range_image_to_points(
                image, incl, e, out_from_vehicle=None if lid == ref else ref_from_vehicle,
                pixel_pose=pixel_pose, world_from_vehicle=world_from_vehicle, laser_id=lid))
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)




@dataclass
class _ImageLoader:
    """Picklable lazy JPEG loader: <np.uint8: h, w, 3> RGB, decoded at 1/``reduce`` scale."""

    path: str
    index: int
    offset: int
    camera: int
    check_crc: bool = True
    reduce: int = 1

    def __call__(self) -> np.ndarray:
        import cv2

        where = f"{self.path}: record {self.index}"
        data = _read_frame_bytes(self.path, self.index, self.offset, self.check_crc)
        try:
            frame = _dataset_pb2().Frame.FromString(data)
        except Exception as ex:  # noqa: BLE001
            raise FrameError(f"{where}: not a Waymo Frame ({ex})") from None
        for im in frame.images:
            if int(im.name) == self.camera:
                flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2,
                        4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}[self.reduce]
                bgr = cv2.imdecode(np.frombuffer(im.image, np.uint8), flag)
                if bgr is None:
                    raise FrameError(f"{where}: camera {im.name} image is not a decodable JPEG")
                return np.ascontiguousarray(bgr[:, :, ::-1])
        raise FrameError(f"{where}: camera {self.camera} image is missing")
