"""Waymo range images to points: row inclinations, column azimuths, rolling-shutter correction.

Geometry (as the official Waymo code reads a range image):

- row 0 of a range image is the highest beam: the row inclinations are ``beam_inclinations``
  reversed as stored, or, when that list is empty, the centres of ``H`` uniform bins between
  ``beam_inclination_min`` and ``beam_inclination_max`` (highest first);
- the azimuth of column ``j`` (of ``W``) is ``((W - j - 0.5) / W * 2 - 1) * pi`` minus the
  extrinsic's yaw ``atan2(E[1, 0], E[0, 0])`` (so the middle column looks along vehicle +x);
- the laser-frame point is ``r (cos(incl) cos(az), cos(incl) sin(az), sin(incl))``; the extrinsic
  ``E = vehicle_from_laser`` takes it to the vehicle frame; pixels with range <= 0 are no return;
- the TOP laser's per-pixel poses (``range_image_pose_compressed``: roll, pitch, yaw, x, y, z of
  ``world_from_vehicle`` at the time each pixel was fired, ``R = Rz(yaw) Ry(pitch) Rx(roll)``)
  correct the rolling shutter: ``vehicle = inv(frame pose) @ pixel pose @ E @ laser``.

The points of a sweep are expressed in the frame of its first laser (TOP by default): the other
lasers' vehicle-frame points are taken back through ``inv(E_first)``.
"""
from __future__ import annotations

import math
import zlib
from typing import Sequence

import numba as nb
import numpy as np

from ogmbench import libm
from ogmbench.data.sources.base import FrameError, SweepLimits
from ogmbench.data.sources.waymo.protos import LASER_NAMES, dataset_pb2
from ogmbench.grid import invert_transform

__all__ = ["row_inclinations", "column_azimuths", "range_image_to_points", "frame_points",
           "WAYMO_LIMITS"]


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
    out_from_laser = libm.matmul(o, e)  # not @: BLAS rounds by CPU
    if out_from_vehicle is None:
        out_from_laser = np.eye(4)  # inv(E) @ E, exactly
    return _range_image_kernel(image, inclination, column_azimuths(w, e), out_from_laser, e, o,
                               pose, f, float(laser_id))


def _matrix_float(data: bytes, what: str, channels: int) -> np.ndarray:
    """Decode a zlib-compressed ``MatrixFloat`` to <np.float32: H, W, channels>."""
    pb = dataset_pb2()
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
