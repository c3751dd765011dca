"""The simulated pinhole cameras: nuScenes' camera rig and shaded colour images rendered by the
ray caster (the same world the lidar sees).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from ogmbench import libm
from ogmbench.data.sim import labels as L
from ogmbench.data.sim.rays import BoxScene, face_normals, rotate_row
from ogmbench.grid import transform_matrix

@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera. nuScenes camera frame: x right, y down, z forward.

    :param yaw_deg: heading of the optical axis in the ego frame (0 = forward, + = left).
    """

    channel: str
    width: int
    height: int
    focal: float
    yaw_deg: float
    translation: tuple[float, float, float]

    @property
    def intrinsic(self) -> np.ndarray:
        """<np.float64: 3, 3>."""
        return np.array([[self.focal, 0, self.width / 2], [0, self.focal, self.height / 2], [0, 0, 1.0]])

    @property
    def rotation(self) -> list[float]:
        """[w, x, y, z] of ``ego_from_camera``: camera z along the heading, x to its right, y down."""
        yaw = math.radians(self.yaw_deg)
        fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        m = np.stack([right, down, fwd], axis=1)
        return _quat_from_matrix(m)

    @property
    def ego_from_sensor(self) -> np.ndarray:
        return transform_matrix(self.translation, self.rotation)

    def pixel_rays(self) -> np.ndarray:
        """<np.float64: H*W, 3> unit rays in the camera frame through pixel centres, row-major
        (computed once per camera; read-only)."""
        return _pixel_rays(self.width, self.height, self.focal)


@functools.lru_cache(maxsize=16)
def _pixel_rays(width: int, height: int, focal: float) -> np.ndarray:
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = np.stack([(u - width / 2) / focal, (v - height / 2) / focal, np.ones_like(u)], axis=-1).reshape(-1, 3)
    rays = d / np.linalg.norm(d, axis=1, keepdims=True)
    rays.setflags(write=False)  # shared by every image of this camera
    return rays


def _quat_from_matrix(m: np.ndarray) -> list[float]:
    w = math.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    return [w, x, y, z]


def nuscenes_cameras(width: int, height: int, all_cameras: bool) -> list[CameraSpec]:
    """CAM_FRONT (and with ``all_cameras`` the other five) at nuScenes-like poses.

    Focal lengths are nuScenes' 1266 px (CAM_BACK 800 px) at 1600 px width, scaled to ``width``.
    """
    f = 1266.4 * width / 1600
    cams = [CameraSpec("CAM_FRONT", width, height, f, 0.0, (1.70, 0.016, 1.51))]
    if all_cameras:
        cams += [CameraSpec("CAM_FRONT_LEFT", width, height, f, 55.0, (1.52, 0.49, 1.51)),
                 CameraSpec("CAM_FRONT_RIGHT", width, height, f, -55.0, (1.55, -0.49, 1.50)),
                 CameraSpec("CAM_BACK_LEFT", width, height, f, 110.0, (1.04, 0.48, 1.56)),
                 CameraSpec("CAM_BACK_RIGHT", width, height, f, -110.0, (1.05, -0.48, 1.56)),
                 CameraSpec("CAM_BACK", width, height, 800.0 * width / 1600, 180.0, (0.05, -0.0, 1.57))]
    return cams


SUN = np.array([0.45, 0.3, 0.84]) / libm.norm([0.45, 0.3, 0.84])
SKY_HORIZON = np.array([185.0, 205.0, 230.0])
SKY_ZENITH = np.array([80.0, 130.0, 205.0])


def shade(base_rgb: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Lambert shading with ambient light: base * (0.45 + 0.55 * max(0, n . sun)).

    :param base_rgb: <float: n, 3>. :param normal: <float: n, 3>. :return: <np.float64: n, 3>.
    """
    lam = np.maximum(libm.matmul(normal, SUN), 0.0) if len(normal) else np.zeros(0)
    return base_rgb * (0.45 + 0.55 * lam)[:, None]


@nb.njit(cache=True)
def _compose(hit, face, code, rays, rotation, table, ground_row, sky_horizon, sky_zenith):
    """Pixel colours: the face's or ground code's row of ``table``; sky pixels the gradient
    sky_horizon * (1 - e) + sky_zenith * e with e = sqrt(clip(dir_z, 0, 1)), rounded half to
    even and clipped to 0..255 (the same operations, in the same order, as numpy's
    ``np.clip(np.round(...))``), where dir_z is the world z of the camera-frame ray ``rays[r]``
    rotated by ``rotation`` (:func:`~ogmbench.data.sim.rays.rotate_row`, the bits of
    ``(rays @ rotation.T)[r, 2]``). :return: <np.uint8: n, 3>."""
    n = hit.shape[0]
    rgb = np.empty((n, 3), np.uint8)
    for r in range(n):
        if hit[r] >= 0:
            row = face[r]
        elif hit[r] == -1:
            row = ground_row + code[r]
        else:
            e = math.sqrt(min(max(rotate_row(rays, r, rotation, 2), 0.0), 1.0))
            for ch in range(3):
                v = np.rint(sky_horizon[ch] * (1 - e) + sky_zenith[ch] * e)
                rgb[r, ch] = np.uint8(min(max(v, 0.0), 255.0))
            continue
        for ch in range(3):
            rgb[r, ch] = table[row, ch]
    return rgb


def render(cam: CameraSpec, global_from_ego: np.ndarray, boxes: BoxScene, world, exclude: int = -1,
           max_range: float = 150.0, world_dirs: bool = False):
    """Render one image by casting a ray per pixel (each rotated into the world frame as it is
    cast: no <H*W, 3> array of world directions unless ``world_dirs``).

    :return: (rgb <np.uint8: H, W, 3>, hit <np.int64: H, W> box index / -1 ground / -2 sky,
        depth <np.float64: H, W> ray length, world_dirs <np.float64: H*W, 3> with
        ``world_dirs=True``, else None).
    """
    g_from_c = libm.matmul(global_from_ego, cam.ego_from_sensor)
    rotation = np.ascontiguousarray(g_from_c[:3, :3])
    rays = cam.pixel_rays()
    t, hit, _, code, face = boxes.cast_faces(g_from_c[:3, 3], rays, world, max_range, exclude, normals=False,
                                             rotation=rotation)
    # A pixel's colour depends only on the face it hits (boxes) or its ground code, so shade
    # every face and ground code once, exactly as per pixel, and look the colours up.
    m = len(boxes.yaw)
    face_rgb = np.repeat(boxes.rgb.astype(np.float64), 6, axis=0)                   # <6 m, 3>
    face_col = shade(face_rgb, face_normals(boxes.cos, boxes.sin)) if m else np.zeros((0, 3))
    table = np.concatenate([np.clip(np.round(face_col), 0, 255).astype(np.uint8), _GROUND_COLOURS])
    rgb = _compose(hit, face, code, rays, rotation, table, 6 * m, SKY_HORIZON, SKY_ZENITH).reshape(cam.height, cam.width, 3)
    dirs = libm.matmul(rays, g_from_c[:3, :3].T) if world_dirs else None
    return rgb, hit.reshape(cam.height, cam.width), t.reshape(cam.height, cam.width), dirs


def _ground_colours() -> np.ndarray:
    """<np.uint8: k, 3> the shaded colour of every ground code (lit from straight above)."""
    ground_rgb = np.asarray(L.GROUND_RGB, np.float64)
    ground_col = shade(ground_rgb, np.tile([0.0, 0.0, 1.0], (len(ground_rgb), 1)))
    return np.clip(np.round(ground_col), 0, 255).astype(np.uint8)


_GROUND_COLOURS = _ground_colours()
