"""The simulated lidars on top of the ray caster: a spinning HDL-32E for nuScenes LIDAR_TOP,
Waymo's 64-beam TOP laser and four short-range lasers as range images.

Frames: ``ego_from_sensor`` and ``global_from_ego`` are 4x4 matrices (ogmbench.grid naming);
"world" here is the scene's local frame. Lidar sweeps are instantaneous (no motion during the
50 ms spin) and every ray gets one return.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba as nb
import numpy as np

from ogmbench import libm
from ogmbench.data.sim import labels as L
from ogmbench.data.sim.rays import BoxScene
from ogmbench.grid import transform_matrix

if TYPE_CHECKING:
    from ogmbench.data.sim.camera import CameraSpec

def yaw_quaternion(yaw: float) -> list[float]:
    """[w, x, y, z] of a rotation by ``yaw`` about z."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


@dataclass(frozen=True)
class LidarSpec:
    """A spinning lidar.

    :param elevations_deg: beam elevations, index = ring (nuScenes: ring 0 is the lowest beam).
    :param azimuth_steps: firings per revolution.
    :param translation, rotation: ``ego_from_sensor`` as a calibrated_sensor record ([w,x,y,z]).
    """

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_steps: int
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    max_range: float = 80.0
    min_range: float = 1.0
    range_noise: float = 0.02     # m, Gaussian
    dropout: float = 0.02         # random missing returns

    @property
    def ego_from_sensor(self) -> np.ndarray:
        return transform_matrix(self.translation, self.rotation)


# Velodyne HDL-32E as nuScenes mounts it: 32 beams -30.67..+10.67 deg, ~1.84 m up, yawed -90 deg
# (sensor y points forward). 1084 firings per turn at 20 Hz.
HDL32E = LidarSpec("LIDAR_TOP", tuple(float(e) for e in np.linspace(-30.67, 10.67, 32)), 1084,
                   (0.943713, 0.0, 1.84023), tuple(yaw_quaternion(-math.pi / 2)))

# Waymo TOP laser: 64 rows, row 0 the highest beam; inclinations about +2.4..-17.6 deg.
WAYMO_TOP_INCLINATIONS_DEG = tuple(float(e) for e in np.linspace(2.4, -17.6, 64))
WAYMO_TOP = LidarSpec("TOP", WAYMO_TOP_INCLINATIONS_DEG, 2650, (1.43, 0.0, 2.184),
                      tuple(yaw_quaternion(0.0)), max_range=75.0, min_range=1.0)


# Waymo's four short-range lasers: 200 x 600 range images, inclinations -90..+30 deg (uniform,
# calibrations give only min/max), 20 m range; mounted at the bumpers and on the front corners,
# each looking outwards. Positions follow the Waymo vehicle's layout moved onto this
# simulator's smaller ego body (front bumper 3.33 m, rear -0.75 m ahead of the rear axle,
# half width 0.87 m), so they sit at its surface rather than in the air.
WAYMO_SHORT_INCLINATIONS_DEG = tuple(float(e) for e in np.linspace(30.0, -90.0, 200, endpoint=False)
                                     - 0.5 * 120.0 / 200)
WAYMO_FRONT = LidarSpec("FRONT", WAYMO_SHORT_INCLINATIONS_DEG, 600, (3.40, 0.0, 0.69),
                        tuple(yaw_quaternion(0.0)), max_range=20.0, min_range=0.3)
WAYMO_REAR = LidarSpec("REAR", WAYMO_SHORT_INCLINATIONS_DEG, 600, (-0.82, 0.0, 0.46),
                       tuple(yaw_quaternion(math.pi)), max_range=20.0, min_range=0.3)
WAYMO_SIDE_LEFT = LidarSpec("SIDE_LEFT", WAYMO_SHORT_INCLINATIONS_DEG, 600, (2.60, 0.94, 0.98),
                            tuple(yaw_quaternion(math.pi / 2)), max_range=20.0, min_range=0.3)
WAYMO_SIDE_RIGHT = LidarSpec("SIDE_RIGHT", WAYMO_SHORT_INCLINATIONS_DEG, 600, (2.60, -0.94, 0.98),
                             tuple(yaw_quaternion(-math.pi / 2)), max_range=20.0, min_range=0.3)
#: every Waymo laser, in LaserName order (TOP = 1 ... REAR = 5)
WAYMO_LASERS = {"TOP": WAYMO_TOP, "FRONT": WAYMO_FRONT, "SIDE_LEFT": WAYMO_SIDE_LEFT,
                "SIDE_RIGHT": WAYMO_SIDE_RIGHT, "REAR": WAYMO_REAR}


@dataclass
class LidarReturn:
    """One sweep. :param points: <np.float32: n, 5> (x, y, z, intensity, ring) in the sensor
    frame. :param label: <np.uint8: n> lidarseg class. :param instance: <np.int64: n> agent
    index, -1 for statics and ground. :param row, col: <np.int64: n> beam and firing indices."""

    points: np.ndarray
    label: np.ndarray
    instance: np.ndarray
    row: np.ndarray
    col: np.ndarray


@nb.njit(cache=True, inline="always")
def _clip(x, lo, hi):
    """``np.clip`` of one float64 as numpy computes it (NaN passes, ties keep the bound)."""
    if x != x:
        return x
    x = x if x > lo else lo
    return x if x < hi else hi


@nb.njit(cache=True)
def lidar_returns(dirs, t, hit, normal, code, u_dropout, u_grazing, range_noise, box_label, box_instance,
                  ground_reflectivity, ground_class, min_range, max_range, dropout):
    """The lidar noise model on cast rays, per ray (the numpy expressions it replaces, in the
    same order: same bits).

    cos_inc = |dir . normal| (summed x, y, z in that order); a return is valid when something
    was hit beyond ``min_range``, ``u_dropout >= dropout``, not (cos_inc < 0.08 and
    ``u_grazing`` < 0.7), and t + ``range_noise`` < ``max_range``; its range is
    t + range_noise (0 where not valid). Intensity = clip(reflectivity * (0.3 + 0.7 cos_inc) *
    (1 - 0.5 t / max_range), 0, 1) with reflectivity 0.3 for no hit, ``ground_reflectivity[code]``
    for the ground, 0.35 / 0.3 / 0.45 for vegetation / man-made / other boxes.

    :param dirs: <np.float64: n, 3> world unit directions; ``t``, ``hit``, ``normal``, ``code``
        as :func:`ogmbench.data.sim.rays.cast_rays` returns them. :param u_dropout, u_grazing:
        <np.float64: n> uniform draws; ``range_noise`` <np.float64: n> Gaussian draws (m).
    :param box_label, box_instance: <np.int64: m> per box. :param ground_reflectivity:
        <np.float64: k>, ``ground_class`` <np.uint8: k> per ground code.
    :return: (range <np.float64: n>, intensity <np.float64: n>, label <np.uint8: n> lidarseg
        class of the hit, instance <np.int64: n> agent of a box hit else -1, valid <bool: n>).
    """
    n = t.shape[0]
    rng_m = np.empty(n)
    intensity = np.empty(n)
    label = np.zeros(n, np.uint8)
    instance = np.full(n, -1, np.int64)
    valid = np.empty(n, np.bool_)
    for r in range(n):
        cos_inc = abs(dirs[r, 0] * normal[r, 0] + dirs[r, 1] * normal[r, 1] + dirs[r, 2] * normal[r, 2])
        h = hit[r]
        ok = h != -2 and t[r] > min_range
        ok = ok and u_dropout[r] >= dropout
        ok = ok and not (cos_inc < 0.08 and u_grazing[r] < 0.7)
        noisy = t[r] + range_noise[r] if ok else 0.0
        ok = ok and noisy < max_range
        valid[r] = ok
        rng_m[r] = noisy if ok else 0.0
        refl = 0.3
        if h == -1:
            refl = ground_reflectivity[code[r]]
            label[r] = ground_class[code[r]]
        elif h >= 0:
            lab = box_label[h]
            refl = 0.35 if lab == L.VEGETATION else (0.3 if lab == L.MANMADE else 0.45)
            label[r] = np.uint8(lab)
            instance[r] = box_instance[h]
        intensity[r] = _clip(refl * (0.3 + 0.7 * cos_inc) * (1.0 - 0.5 * t[r] / max_range), 0.0, 1.0)
    return rng_m, intensity, label, instance, valid


_GROUND_REFLECTIVITY = np.asarray(L.GROUND_REFLECTIVITY, np.float64)
_GROUND_CLASS = np.asarray(L.GROUND_LIDARSEG, np.uint8)


def scan(spec: LidarSpec, dirs_sensor: np.ndarray, global_from_sensor: np.ndarray, boxes: BoxScene,
         world, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cast a lidar pattern and apply the sensor's noise model (:func:`lidar_returns`).

    :param dirs_sensor: <np.float64: n, 3> unit beam directions in the sensor frame.
    :return: (range <np.float64: n> with 0 where no return, intensity <np.float64: n> in [0, 1],
        label <np.uint8: n>, instance <np.int64: n>, valid <bool: n>).
    """
    r = global_from_sensor[:3, :3]
    dirs = libm.matmul(dirs_sensor, r.T)
    t, hit, normal, code = boxes.cast(global_from_sensor[:3, 3], dirs, world, spec.max_range)
    n = len(t)
    # dropout (random, plus grazing returns that come back too weak) and range noise: drawn in
    # this order, for every ray
    u_dropout = rng.random(n)
    u_grazing = rng.random(n)
    noise = rng.normal(0.0, spec.range_noise, n)
    return lidar_returns(dirs, t, hit, normal, code, u_dropout, u_grazing, noise, boxes.label, boxes.instance,
                         _GROUND_REFLECTIVITY, _GROUND_CLASS, spec.min_range, spec.max_range, spec.dropout)


def hdl32e_directions(spec: LidarSpec, phase: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Beam directions of one sweep in the sensor frame.

    (cos E cos A, cos E sin A, sin E) for every firing azimuth A and beam elevation E; the
    cosines and sines are taken once per azimuth and per elevation (the same values as per ray).

    :return: (dirs <np.float64: n, 3>, ring <np.int64: n>, col <np.int64: n>), firing-major.
    """
    el = np.radians(np.asarray(spec.elevations_deg))
    az = phase + np.arange(spec.azimuth_steps) * (2 * math.pi / spec.azimuth_steps)
    cos_e, sin_e, cos_a, sin_a = libm.cos(el), libm.sin(el), libm.cos(az), libm.sin(az)
    dirs = np.empty((spec.azimuth_steps, len(el), 3))
    np.multiply(cos_e[None, :], cos_a[:, None], out=dirs[:, :, 0])
    np.multiply(cos_e[None, :], sin_a[:, None], out=dirs[:, :, 1])
    dirs[:, :, 2] = sin_e[None, :]
    ring, col = _ring_col(len(el), spec.azimuth_steps)
    return dirs.reshape(-1, 3), ring, col


@functools.lru_cache(maxsize=8)
def _ring_col(beams: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Ring and firing index of every ray, firing-major (read-only, shared by every sweep)."""
    ring = np.tile(np.arange(beams), steps)
    col = np.repeat(np.arange(steps), beams)
    ring.setflags(write=False)
    col.setflags(write=False)
    return ring, col


@nb.njit(cache=True)
def nuscenes_points(dirs, rng_m, intensity, ring, valid):
    """The valid returns as nuScenes ``.pcd.bin`` rows: (x, y, z) = dirs * range, intensity
    round(intensity * 255) (half to even), ring, each cast to float32 (as numpy's
    ``dirs[valid] * rng_m[valid, None]`` and ``np.round`` assigned into a float32 array).

    :param dirs: <np.float64: n, 3> sensor-frame unit directions. :param rng_m, intensity:
        <np.float64: n>. :param ring: <np.int64: n>. :param valid: <bool: n>.
    :return: (points <np.float32: k, 5>, index <np.int64: k> of the valid rays, in order).
    """
    n = valid.shape[0]
    index = np.empty(n, np.int64)
    k = 0
    for r in range(n):
        if valid[r]:
            index[k] = r
            k += 1
    pts = np.empty((k, 5), np.float32)
    for q in range(k):
        r = index[q]
        pts[q, 0] = np.float32(dirs[r, 0] * rng_m[r])
        pts[q, 1] = np.float32(dirs[r, 1] * rng_m[r])
        pts[q, 2] = np.float32(dirs[r, 2] * rng_m[r])
        pts[q, 3] = np.float32(np.rint(intensity[r] * 255.0))
        pts[q, 4] = np.float32(ring[r])
    return pts, index[:k]


def nuscenes_sweep(spec: LidarSpec, global_from_ego: np.ndarray, boxes: BoxScene, world,
                   rng: np.random.Generator) -> LidarReturn:
    """One LIDAR_TOP sweep as nuScenes stores it (points in the sensor frame; nuScenes
    intensities are 0..255)."""
    dirs, ring, col = hdl32e_directions(spec, float(rng.uniform(0, 2 * math.pi / spec.azimuth_steps)))
    rng_m, inten, label, inst, valid = scan(spec, dirs, libm.matmul(global_from_ego, spec.ego_from_sensor), boxes,
                                            world, rng)
    pts, index = nuscenes_points(dirs, rng_m, inten, ring, valid)
    return LidarReturn(pts, label[index], inst[index], ring[index], col[index])


@functools.lru_cache(maxsize=8)
def waymo_top_directions(spec: LidarSpec) -> np.ndarray:
    """<np.float64: H*W, 3> sensor-frame directions of every range-image pixel, row-major
    (computed once per laser; read-only).

    Column j's azimuth is ((W - j - 0.5) / W * 2 - 1) * pi minus the extrinsic's yaw, as Waymo's
    range-image convention (docs/sources.md, "Range image → points").
    """
    dirs = _waymo_directions(spec)
    dirs.setflags(write=False)
    return dirs


def _waymo_directions(spec: LidarSpec) -> np.ndarray:
    H, W = len(spec.elevations_deg), spec.azimuth_steps
    yaw = math.atan2(spec.ego_from_sensor[1, 0], spec.ego_from_sensor[0, 0])
    az = ((W - np.arange(W) - 0.5) / W * 2 - 1) * math.pi - yaw
    incl = np.radians(np.asarray(spec.elevations_deg))
    E, A = np.meshgrid(incl, az, indexing="ij")
    return np.stack([libm.cos(E) * libm.cos(A), libm.cos(E) * libm.sin(A), libm.sin(E)], axis=-1).reshape(-1, 3)


def waymo_range_image(spec: LidarSpec, global_from_ego: np.ndarray, boxes: BoxScene, world,
                      rng: np.random.Generator):
    """TOP range image.

    :return: (image <np.float32: H, W, 4> (range, intensity, elongation, no-label-zone) with range
        -1 where there is no return, label <np.uint8: H, W>, instance <np.int64: H, W>).
    """
    H, W = len(spec.elevations_deg), spec.azimuth_steps
    dirs = waymo_top_directions(spec)
    rng_m, inten, label, inst, valid = scan(spec, dirs, libm.matmul(global_from_ego, spec.ego_from_sensor), boxes,
                                            world, rng)
    img = np.zeros((H * W, 4), np.float32)
    img[:, 0] = np.where(valid, rng_m, -1.0)
    img[:, 1] = np.where(valid, inten, 0.0)
    img[:, 3] = -1.0
    label = np.where(valid, label, 0)
    inst = np.where(valid, inst, -1)
    return img.reshape(H, W, 4), label.reshape(H, W).astype(np.uint8), inst.reshape(H, W)


def waymo_second_return(spec: LidarSpec, global_from_ego: np.ndarray, boxes: BoxScene, world,
                        first_label: np.ndarray, rng: np.random.Generator):
    """Second returns: where the first return came from foliage (tree crowns, lidarseg
    vegetation), part of the beam passes through and the next surface behind answers.

    :param first_label: <np.uint8: H, W> labels of the first return (0 where none).
    :return: (image <np.float32: H, W, 4> as :func:`waymo_range_image`, range -1 where there is
        no second return, label <np.uint8: H, W>, instance <np.int64: H, W>).
    """
    H, W = len(spec.elevations_deg), spec.azimuth_steps
    img = np.zeros((H * W, 4), np.float32)
    img[:, 0] = -1.0
    img[:, 3] = -1.0
    label = np.zeros(H * W, np.uint8)
    inst = np.full(H * W, -1, np.int64)
    through = np.where(first_label.ravel() == L.VEGETATION)[0]
    if len(through):
        keep = boxes.label != L.VEGETATION
        behind = BoxScene(boxes.centre[keep], boxes.size[keep], boxes.yaw[keep], boxes.label[keep],
                          boxes.rgb[keep], boxes.instance[keep])
        dirs = waymo_top_directions(spec)[through]
        rng_m, inten, lab, ins, valid = scan(spec, dirs, libm.matmul(global_from_ego, spec.ego_from_sensor), behind,
                                             world, rng)
        img[through, 0] = np.where(valid, rng_m, -1.0)
        img[through, 1] = np.where(valid, 0.5 * inten, 0.0)  # the part that passed is weaker
        label[through] = np.where(valid, lab, 0)
        inst[through] = np.where(valid, ins, -1)
    return img.reshape(H, W, 4), label.reshape(H, W), inst.reshape(H, W)


def camera_projection(image: np.ndarray, spec: LidarSpec, cam: "CameraSpec", camera_name: int) -> np.ndarray:
    """Waymo ``camera_projection`` of a range image: per pixel (camera name, column, row) of the
    camera its point projects into (geometrically, occlusion ignored, as Waymo), then zeros for
    a second camera. The camera frame is Waymo's: x forward, y left, z up, at ``cam.translation``
    with the vehicle's axes; pixel = (c_u - f y / x, c_v - f z / x).

    :param image: <np.float32: H, W, 4> range image (range <= 0: no return).
    :return: <np.int32: H, W, 6>.
    """
    H, W = image.shape[:2]
    r = image[..., 0].astype(np.float64).ravel()
    idx = np.where(r > 0)[0]
    p = waymo_top_directions(spec)[idx] * r[idx, None]
    e = spec.ego_from_sensor
    pc = libm.matmul(p, e[:3, :3].T) + e[:3, 3] - np.asarray(cam.translation)
    ahead = pc[:, 0] > 0.1
    idx, pc = idx[ahead], pc[ahead]
    u = cam.width / 2 - cam.focal * pc[:, 1] / pc[:, 0]
    v = cam.height / 2 - cam.focal * pc[:, 2] / pc[:, 0]
    ok = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    out = np.zeros((H * W, 6), np.int32)
    out[idx[ok], 0] = camera_name
    out[idx[ok], 1] = u[ok].astype(np.int32)
    out[idx[ok], 2] = v[ok].astype(np.int32)
    return out.reshape(H, W, 6)


