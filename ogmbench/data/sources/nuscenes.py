"""nuScenes through nuscenes-devkit: scenes, LIDAR_TOP sweeps, cameras, map-expansion rasters.

- Scenes come from ``NuScenes(version, dataroot).scene``; each scene's split from
  ``nuscenes.utils.splits.create_splits_scenes()`` (train/val/test, and mini_train/mini_val as
  train/val). Scenes no official split lists (simulated ones, a user's own) get
  :func:`ogmbench.data.sources.base.hash_split`.
- Sweeps: the scene's LIDAR_TOP ``sample_data`` chain (key frames and sweeps, ~20 Hz), walked by
  ``next`` from the first sample's record. ``ego_from_sensor`` from its ``calibrated_sensor``,
  ``global_from_ego`` from its ``ego_pose``; points read with ``LidarPointCloud.from_file``.
- Boxes: per sweep, what the devkit's ``NuScenes.get_boxes(sample_data_token)`` gives (key-frame
  annotations; between key frames, centre interpolated linearly and rotation by slerp from the
  previous key frame's annotation of the same instance), moved into that sweep's ego frame. The
  interpolation is :func:`annotation_poses`, the devkit's formulas in ``ogmbench.libm``
  arithmetic: pyquaternion's ``np.dot``/``np.arccos`` round differently on AVX-512 and AVX2 CPUs,
  and the store must not (tests check it against ``get_boxes``). Velocity: on an
  interpolated box the velocity of that interpolation (the two annotations' displacement over
  their time apart), else ``NuScenes.box_velocity``; NaN where the devkit has none. A build
  gathers each key frame's annotations once (:class:`KeyFrameBoxes`) and interpolates all boxes
  of a sweep in one compiled pass (:func:`interpolate_annotations`, :func:`quaternion_x_axes`)
  with :func:`annotation_poses`' arithmetic, the same bits (tests/test_build_fast_paths.py).
- The devkit is imported without scikit-learn (:func:`import_devkit`), which it imports for one
  plotting function: two thirds of its import time, once per worker process.
- Cameras: each channel's chain walked the same way; JPEGs decoded with OpenCV.
- Maps: ``NuScenesMap(dataroot, location)`` rasterized once per scene over the area the ego
  covers (``get_map_mask`` at the grid resolution, north-aligned), then sampled per frame at the
  grid's cell centres moved by ``global_from_ego`` (nearest cell). One devkit call per scene
  instead of one per frame; the resampling shifts edges by at most half a cell.
"""
from __future__ import annotations

import functools
import importlib
import math
import os
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path

import numba as nb
import numpy as np

from ogmbench import libm
from ogmbench.data.sources.base import (AgentBoxes, CameraImage, FrameError, LidarSweep, SceneInfo,
                                        SourceError, SweepLimits, check_sweep, decode_rgb,
                                        hash_split, jpeg_reduction)
from ogmbench.data.sources.map_raster import MapRaster
from ogmbench.grid import GridSpec, invert_transform, rotation_from_quaternion, transform_matrix

NUSCENES_MAPS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown",
                 "boston-seaport")
_LIDAR = "LIDAR_TOP"
# LIDAR_TOP is a Velodyne HDL-32E: 32 beams (ring 0..31), intensity 0..255, rated to 100 m; a
# return beyond 300 m cannot come from it.
LIDAR_TOP_LIMITS = SweepLimits(max_range_m=300.0, intensity=(0.0, 255.0), rings=32, ring_row=4)


def slerp_wxyz(q0, q1, amount: float) -> np.ndarray:
    """pyquaternion's ``Quaternion.slerp(q0, q1, amount)`` (what ``NuScenes.get_boxes`` calls), in
    scalar libm arithmetic: unit quaternions, the shorter arc, a normalised lerp above a dot
    product of 0.9995.

    :param q0, q1: <float: 4> [w, x, y, z]. :return: <np.float64: 4> unit quaternion.
    """
    a = [float(v) for v in q0]
    b = [float(v) for v in q1]
    a = [v / math.sqrt(sum(x * x for x in a)) for v in a]
    b = [v / math.sqrt(sum(x * x for x in b)) for v in b]
    amount = min(max(float(amount), 0.0), 1.0)
    dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    if dot < 0.0:
        a, dot = [-v for v in a], -dot
    if dot > 0.9995:
        q = [x + amount * (y - x) for x, y in zip(a, b)]
    else:
        theta_0 = math.acos(dot)
        theta = theta_0 * amount
        s1 = math.sin(theta) / math.sin(theta_0)
        s0 = math.cos(theta) - dot * s1
        q = [s0 * x + s1 * y for x, y in zip(a, b)]
    n = math.sqrt(sum(v * v for v in q))
    return np.array([v / n for v in q])


def annotation_poses(nusc, sample_data_token: str) -> list[tuple[dict, np.ndarray, np.ndarray]]:
    """The boxes ``NuScenes.get_boxes(sample_data_token)`` gives, as (annotation record, centre
    <np.float64: 3> in the global frame, rotation <np.float64: 4> [w, x, y, z]): a key frame's (or
    a scene's first sample's) annotations as they are; between key frames, each annotation of the
    next key frame whose instance the previous key frame has, interpolated at the sweep's time
    (clamped into the two key frames' interval) as the devkit does."""
    sd = nusc.get("sample_data", sample_data_token)
    sample = nusc.get("sample", sd["sample_token"])
    anns = [nusc.get("sample_annotation", token) for token in sample["anns"]]
    if not sample["prev"] or sd["is_key_frame"]:
        return [(a, np.asarray(a["translation"], np.float64), np.asarray(a["rotation"], np.float64))
                for a in anns]
    prev = nusc.get("sample", sample["prev"])
    prev_by_instance = {}
    for token in prev["anns"]:
        rec = nusc.get("sample_annotation", token)
        prev_by_instance[rec["instance_token"]] = rec
    t0, t1 = prev["timestamp"], sample["timestamp"]
    t = max(t0, min(t1, sd["timestamp"]))
    out = []
    for a in anns:
        p = prev_by_instance.get(a["instance_token"])
        if p is None:
            out.append((a, np.asarray(a["translation"], np.float64), np.asarray(a["rotation"], np.float64)))
            continue
        centre = np.array([np.interp(t, [t0, t1], [c0, c1]) for c0, c1 in zip(p["translation"], a["translation"])])
        out.append((a, centre, slerp_wxyz(p["rotation"], a["rotation"], (t - t0) / (t1 - t0))))
    return out


@dataclass(frozen=True)
class KeyFrameBoxes:
    """The annotations of one key frame (``sample``) as arrays, with what the sweeps between it
    and the previous key frame need to interpolate them (:func:`annotation_poses`'s rule).

    :param token, instance, category: per annotation, in ``sample["anns"]`` order.
    :param translation: <np.float64: n, 3> centres, global frame. :param rotation: <np.float64:
        n, 4> [w, x, y, z]. :param x_axis: <np.float64: n, 3> each box's heading (the first column
        of ``rotation_from_quaternion(rotation)``). :param size: <np.float64: n, 3> length,
        width, height.
    :param t, t_prev: the sample's and the previous sample's timestamps (t_prev None at the
        first sample of a scene).
    :param has_prev: <np.bool_: n> whether the previous sample annotates the same instance;
        ``prev_translation`` <np.float64: n, 3> and ``prev_rotation`` <np.float64: n, 4> hold
        that annotation's pose (zeros where it has none).
    """

    token: tuple[str, ...]
    instance: tuple[str, ...]
    category: tuple[str, ...]
    translation: np.ndarray
    rotation: np.ndarray
    x_axis: np.ndarray
    size: np.ndarray
    t: int
    t_prev: int | None
    has_prev: np.ndarray
    prev_translation: np.ndarray
    prev_rotation: np.ndarray

    @classmethod
    def of_sample(cls, nusc, sample_token: str) -> "KeyFrameBoxes":
        sample = nusc.get("sample", sample_token)
        anns = [nusc.get("sample_annotation", token) for token in sample["anns"]]
        n = len(anns)
        translation = np.array([a["translation"] for a in anns], np.float64).reshape(n, 3)
        rotation = np.array([a["rotation"] for a in anns], np.float64).reshape(n, 4)
        size = np.array([(a["size"][1], a["size"][0], a["size"][2]) for a in anns],
                        np.float64).reshape(n, 3)   # nuScenes' (w, l, h) as (l, w, h)
        # one rotation at a time, as the per-box code did: also its checks (a zero or non-finite
        # quaternion is a ValueError naming it)
        x_axis = np.array([rotation_from_quaternion(q)[:, 0] for q in rotation]).reshape(n, 3)
        has_prev = np.zeros(n, dtype=bool)
        prev_translation, prev_rotation = np.zeros((n, 3)), np.zeros((n, 4))
        t_prev = None
        if sample["prev"]:
            prev = nusc.get("sample", sample["prev"])
            t_prev = prev["timestamp"]
            by_instance = {}
            for token in prev["anns"]:
                rec = nusc.get("sample_annotation", token)
                by_instance[rec["instance_token"]] = rec   # the last one wins, as in a dict
            for i, a in enumerate(anns):
                before = by_instance.get(a["instance_token"])
                if before is not None:
                    has_prev[i] = True
                    prev_translation[i] = np.asarray(before["translation"], np.float64)
                    prev_rotation[i] = np.asarray(before["rotation"], np.float64)
        return cls(tuple(a["token"] for a in anns), tuple(a["instance_token"] for a in anns),
                   tuple(a["category_name"] for a in anns), translation, rotation, x_axis, size,
                   sample["timestamp"], t_prev, has_prev, prev_translation, prev_rotation)

    def interpolated_velocity(self, i: int, dt: float) -> np.ndarray:
        """<np.float64: 3> annotation ``i``'s displacement since the previous key frame over
        ``dt`` seconds (global frame)."""
        return (self.translation[i] - self.prev_translation[i]) / dt


@nb.njit(cache=True, nogil=True)
def interpolate_annotations(c0, c1, q0, q1, t, t0, t1, amount):  # pragma: no cover - numba
    """:func:`annotation_poses`'s interpolation of many boxes at one sweep time, with its
    arithmetic operation for operation: each centre coordinate as ``np.interp(t, [t0, t1],
    [c0, c1])`` computes it and each rotation as :func:`slerp_wxyz` (same libm calls, same
    order of additions, no fused multiply-adds).

    :param c0, c1: <np.float64: n, 3> centres at the previous and the next key frame.
    :param q0, q1: <np.float64: n, 4> rotations [w, x, y, z] there.
    :param t, t0, t1: the sweep time (clamped into [t0, t1]) and the key frames' times (float64).
    :param amount: ``(t - t0) / (t1 - t0)``, computed by the caller from the integers.
    :return: (centres <np.float64: n, 3>, unit quaternions <np.float64: n, 4>).
    """
    n = c0.shape[0]
    centre = np.empty((n, 3))
    q = np.empty((n, 4))
    a = np.empty(4)
    b = np.empty(4)
    for i in range(n):
        for k in range(3):
            lo, hi = c0[i, k], c1[i, k]
            # numpy's interp on two points: the right end exactly, the left end exactly, else
            # slope * (x - x0) + y0, retried from the right end where that is NaN
            if t == t1:
                c = hi
            elif t == t0:
                c = lo
            else:
                slope = (hi - lo) / (t1 - t0)
                c = slope * (t - t0) + lo
                if np.isnan(c):
                    c = slope * (t - t1) + hi
                    if np.isnan(c) and lo == hi:
                        c = lo
            centre[i, k] = c
        # slerp_wxyz: unit quaternions (sums left to right, as Python's sum), the shorter arc,
        # a normalised lerp above a dot product of 0.9995
        na = 0.0
        nb_ = 0.0
        for k in range(4):
            na += q0[i, k] * q0[i, k]
            nb_ += q1[i, k] * q1[i, k]
        na = math.sqrt(na)
        nb_ = math.sqrt(nb_)
        for k in range(4):
            a[k] = q0[i, k] / na
            b[k] = q1[i, k] / nb_
        s = min(max(amount, 0.0), 1.0)
        dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
        if dot < 0.0:
            for k in range(4):
                a[k] = -a[k]
            dot = -dot
        if dot > 0.9995:
            for k in range(4):
                q[i, k] = a[k] + s * (b[k] - a[k])
        else:
            theta_0 = math.acos(dot)
            theta = theta_0 * s
            s1 = math.sin(theta) / math.sin(theta_0)
            s0 = math.cos(theta) - dot * s1
            for k in range(4):
                q[i, k] = s0 * a[k] + s1 * b[k]
        norm = 0.0
        for k in range(4):
            norm += q[i, k] * q[i, k]
        norm = math.sqrt(norm)
        for k in range(4):
            q[i, k] = q[i, k] / norm
    return centre, q


def quaternion_x_axes(q: np.ndarray) -> np.ndarray:
    """<np.float64: n, 3> the first column of ``rotation_from_quaternion(q[i])`` for each row of
    <np.float64: n, 4> [w, x, y, z] (each box's heading), with its arithmetic: the norm as
    ``libm.norm`` sums (left to right), then the matrix entries' own expressions. Rows that are
    not finite or have no norm go through ``rotation_from_quaternion`` itself, for its error."""
    q = np.ascontiguousarray(q, dtype=np.float64)
    out, ok = _x_axes(q)
    if not ok:
        return np.array([rotation_from_quaternion(row)[:, 0] for row in q]).reshape(-1, 3)
    return out


@nb.njit(cache=True, nogil=True)
def _x_axes(q):  # pragma: no cover - numba
    n = q.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        ss = 0.0
        for k in range(4):
            if not np.isfinite(q[i, k]):
                return out, False
            ss += q[i, k] * q[i, k]
        norm = math.sqrt(ss)
        if norm < 1e-12:
            return out, False
        w, x, y, z = q[i, 0] / norm, q[i, 1] / norm, q[i, 2] / norm, q[i, 3] / norm
        out[i, 0] = 1 - 2 * (y * y + z * z)
        out[i, 1] = 2 * (x * y + z * w)
        out[i, 2] = 2 * (x * z - y * w)
    return out, True


class _MapMaskNotLoaded:
    """Stands in for the devkit's ``MapMask`` (the ``maps/*.png`` semantic prior), which
    ogmbench never uses: map layers come from the map expansion. So a dataroot without those
    PNGs still loads, and building with ``--map-layers none`` needs no ``maps/`` at all."""

    def __init__(self, img_file: str, resolution: float = 0.1):
        self.img_file = img_file

    def __getattr__(self, name):
        raise SourceError(f"{self.img_file}: nuScenes map masks are not loaded by ogmbench")


def _first_bad_table(folder: Path) -> str | None:
    """'<file>: <problem>' for the first table JSON of a version folder that does not parse."""
    import json

    for path in sorted(folder.glob("*.json")):
        try:
            with open(path) as f:
                json.load(f)
        except (OSError, ValueError) as exc:
            return f"{path}: not a readable JSON table ({str(exc).splitlines()[0]})"
    return None


class _ImportedOnUse(types.ModuleType):
    """Stands in for a package the devkit imports at its top but uses only in a plotting
    function (``NuScenesExplorer.render_egoposes_on_map`` calls
    ``sklearn.metrics.pairwise.euclidean_distances``): the real package is imported on the first
    attribute access, so the devkit still works in full."""

    def __getattr__(self, name: str):
        if name.startswith("__"):  # introspection (``__path__``, ``__file__``) imports nothing
            raise AttributeError(name)
        module = importlib.import_module(self.__name__)  # the real one: no stub is left in sys.modules
        try:
            return getattr(module, name)
        except AttributeError:
            return importlib.import_module(f"{self.__name__}.{name}")


# What ``import nuscenes.nuscenes`` pulls in and a build never uses: scikit-learn (with SciPy's
# stats and pandas behind it) is about two thirds of the devkit's import time, paid once per
# worker process.
_DEVKIT_UNUSED = ("sklearn", "sklearn.metrics")


def import_devkit() -> None:
    """Import ``nuscenes.nuscenes`` (which every other devkit module imports) with the
    packages of :data:`_DEVKIT_UNUSED` imported on first use instead (:class:`_ImportedOnUse`).

    The stand-ins are in ``sys.modules`` only while the devkit's modules run their imports;
    afterwards the devkit holds them and any other ``import sklearn`` gets the real package.
    Where scikit-learn is already imported nothing changes."""
    if "nuscenes.nuscenes" in sys.modules:
        return
    stubs = [name for name in _DEVKIT_UNUSED if name not in sys.modules]
    if len(stubs) < len(_DEVKIT_UNUSED):
        stubs = []   # (part of) the real package is imported: use it
    for name in stubs:
        sys.modules[name] = _ImportedOnUse(name)
    try:
        importlib.import_module("nuscenes.nuscenes")
    finally:
        for name in stubs:
            if isinstance(sys.modules.get(name), _ImportedOnUse):
                del sys.modules[name]


@functools.lru_cache(maxsize=2)
def load_nuscenes(dataroot: str, version: str):
    """The devkit's ``NuScenes`` object, once per process (loading trainval takes a while)."""
    root = Path(dataroot)
    if not root.is_dir():
        raise SourceError(f"{dataroot}: dataroot is not a directory")
    if not (root / version).is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "scene.json").is_file())
        hint = f" (versions here: {', '.join(found)})" if found else " (no version folder with scene.json here)"
        raise SourceError(f"{dataroot}: no nuScenes version {version!r}{hint}")
    from unittest import mock

    import_devkit()
    from nuscenes.nuscenes import NuScenes

    try:
        with mock.patch("nuscenes.nuscenes.MapMask", _MapMaskNotLoaded):
            return NuScenes(version=version, dataroot=str(root), verbose=False)
    except Exception as exc:  # the devkit raises bare AssertionError/KeyError/JSON errors
        bad = _first_bad_table(root / version)
        if bad:
            raise SourceError(bad) from None
        raise SourceError(f"{root / version}: not a readable nuScenes dataroot "
                          f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None


@functools.lru_cache(maxsize=1)
def official_splits() -> dict[str, str]:
    """scene name -> 'train' | 'val' | 'test' from the devkit's official split lists."""
    import_devkit()
    from nuscenes.utils.splits import create_splits_scenes

    table = {}
    lists = create_splits_scenes()
    for split, names in (("mini_train", "train"), ("mini_val", "val"), ("train", "train"),
                         ("val", "val"), ("test", "test")):
        for scene in lists.get(split, []):
            table[scene] = names
    return table


def read_lidar_points(path: str) -> np.ndarray:
    """Points of a ``.pcd.bin`` (float32 x, y, z, intensity, ring per point), read as the
    devkit's ``LidarPointCloud.from_file`` reads them, with the checks it does not make: the
    size, and :func:`~ogmbench.data.sources.base.check_sweep` against :data:`LIDAR_TOP_LIMITS` (the
    ring column, which the devkit drops, is checked before it is dropped).

    :return: <np.float32: 4, n> x, y, z, intensity in the sensor frame.
    """
    try:
        size = os.path.getsize(path)
    except OSError:
        raise FrameError(f"{path}: lidar file is missing") from None
    if size % (5 * 4):
        raise FrameError(f"{path}: size {size} bytes is not a whole number of 5-float points "
                         "(truncated or not a nuScenes .pcd.bin)")
    try:
        scan = np.fromfile(path, dtype=np.float32).reshape((-1, 5))
    except OSError as exc:
        raise FrameError(f"{path}: cannot read lidar points ({exc.strerror or exc})") from None
    check_sweep(scan.T, path, LIDAR_TOP_LIMITS)
    return scan[:, :4].T  # what LidarPointCloud.from_file(path).points returns




def read_rgb(path: str, reduce: int = 1) -> np.ndarray:
    """<np.uint8: h, w, 3> RGB of an image file at 1/``reduce`` scale (see
    :func:`~ogmbench.data.sources.base.decode_rgb`); ``FrameError`` if missing or undecodable."""
    return decode_rgb(path, reduce, path)


@dataclass(frozen=True)
class NuScenesSource:
    """A nuScenes dataroot (real or simulated) of one version."""

    dataroot: str
    version: str = "v1.0-trainval"
    name: str = field(default="nuscenes", init=False)

    @property
    def nusc(self):
        return load_nuscenes(str(self.dataroot), self.version)

    def scenes(self) -> list[SceneInfo]:
        from ogmbench.data.store import validate_scene_name

        nusc = self.nusc
        splits = official_splits()
        infos = []
        for scene in nusc.scene:
            try:
                name = validate_scene_name(scene["name"])
            except ValueError as exc:
                raise SourceError(f"{self.dataroot}: scene {scene['token']}: {exc}") from None
            location = nusc.get("log", scene["log_token"])["location"]
            infos.append(SceneInfo(name=name, split=splits.get(name) or hash_split(name),
                                   location=location, key=scene["token"]))
        return infos

    def open_scene(self, info: SceneInfo) -> "NuScenesSceneReader":
        return NuScenesSceneReader(self, info)


class NuScenesSceneReader:
    """Sweeps, images and map of one nuScenes scene."""

    def __init__(self, source: NuScenesSource, info: SceneInfo):
        self.source = source
        self.info = info
        self.nusc = source.nusc
        self.scene = self.nusc.get("scene", info.key)

    def _chain(self, channel: str) -> list[dict]:
        """The channel's sample_data records of this scene in time order ([] if absent)."""
        sample = self.nusc.get("sample", self.scene["first_sample_token"])
        token = sample["data"].get(channel)
        if token is None:
            return []
        record = self.nusc.get("sample_data", token)
        while record["prev"]:  # sweeps recorded before the first key frame of the scene
            record = self.nusc.get("sample_data", record["prev"])
        chain = [record]
        while record["next"]:
            record = self.nusc.get("sample_data", record["next"])
            chain.append(record)
        return chain

    def sweeps(self) -> list[LidarSweep]:
        # listed once per reader: the map rasterizer asks again for the ego positions
        if "_sweeps" not in self.__dict__:
            self._sweeps = self._list_sweeps()
        return list(self._sweeps)

    def _list_sweeps(self) -> list[LidarSweep]:
        nusc = self.nusc
        out = []
        for sd in self._chain(_LIDAR):
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            path = os.path.join(nusc.dataroot, sd["filename"])
            global_from_ego = transform_matrix(pose["translation"], pose["rotation"])
            out.append(LidarSweep(
                timestamp_us=int(sd["timestamp"]),
                points=functools.partial(read_lidar_points, path),
                ego_from_sensor=transform_matrix(cs["translation"], cs["rotation"]),
                global_from_ego=global_from_ego,
                path=path, boxes=functools.partial(self.boxes_at, sd["token"], global_from_ego)))
        out.sort(key=lambda s: s.timestamp_us)
        return out

    def boxes_at(self, sample_data_token: str, global_from_ego: np.ndarray) -> AgentBoxes:
        """The annotated boxes at one LIDAR_TOP sweep (:func:`annotation_poses`) in its ego frame.

        Velocity: on an interpolated box the interpolation's own (the two annotations'
        displacement over their time apart), else ``NuScenes.box_velocity``. The annotations of
        a key frame are gathered once (:meth:`_key_frame_boxes`) for all the sweeps that share
        it; per sweep the interpolation runs over all boxes at once
        (:func:`interpolate_annotations`, the bits of :func:`annotation_poses`)."""
        nusc = self.nusc
        sd = nusc.get("sample_data", sample_data_token)
        key = self._key_frame_boxes(sd["sample_token"])
        n = len(key.instance)
        # get_boxes interpolates exactly when this holds (and the instance was in the previous
        # key frame); then the interpolation's own velocity is the box's.
        interpolate = key.t_prev is not None and not sd["is_key_frame"]
        matched = key.has_prev if interpolate else np.zeros(n, dtype=bool)
        centre_global, x_axis = key.translation, key.x_axis
        v_global = np.empty((n, 3))
        if matched.any():
            t0, t1 = key.t_prev, key.t
            t = max(t0, min(t1, sd["timestamp"]))
            amount = (t - t0) / (t1 - t0)   # Python's division of the integers, as the devkit's
            rows = np.flatnonzero(matched)
            centre, q = interpolate_annotations(
                key.prev_translation[rows], key.translation[rows], key.prev_rotation[rows],
                key.rotation[rows], float(t), float(t0), float(t1), float(amount))
            centre_global, x_axis = centre_global.copy(), x_axis.copy()
            centre_global[rows] = centre
            x_axis[rows] = quaternion_x_axes(q)
        dt = (key.t - key.t_prev) * 1e-6 if interpolate else 0.0
        for i in range(n):
            if matched[i] and dt > 0:
                v_global[i] = key.interpolated_velocity(i, dt)
            else:
                v_global[i] = self._box_velocity(key.token[i])
        ego_from_global = invert_transform(global_from_ego)
        rot = ego_from_global[:3, :3]
        # into the ego frame, all boxes at once (rows times rot.T: the bits of rot @ each row)
        center = libm.matmul(centre_global, rot.T) + ego_from_global[:3, 3]
        heading = libm.matmul(x_axis, rot.T)
        yaw = libm.arctan2(heading[:, 1], heading[:, 0])
        velocity = libm.matmul(v_global, rot.T)[:, :2]
        return AgentBoxes(center, key.size.copy(), yaw, velocity, key.category, key.instance)

    def _key_frame_boxes(self, sample_token: str) -> "KeyFrameBoxes":
        """:class:`KeyFrameBoxes` of one sample, made once per scene reader."""
        cache = self.__dict__.setdefault("_key_frames", {})
        if sample_token not in cache:
            cache[sample_token] = KeyFrameBoxes.of_sample(self.nusc, sample_token)
        return cache[sample_token]

    def _box_velocity(self, annotation_token: str) -> np.ndarray:
        """``NuScenes.box_velocity`` <np.float64: 3> of one annotation, once per scene reader."""
        cache = self.__dict__.setdefault("_velocities", {})
        if annotation_token not in cache:
            cache[annotation_token] = np.asarray(self.nusc.box_velocity(annotation_token), np.float64)
        return cache[annotation_token]

    def camera_images(self, channel: str, min_size: tuple[int, int] | None = None
                      ) -> list[CameraImage]:
        out = []
        for sd in self._chain(channel):
            path = os.path.join(self.nusc.dataroot, sd["filename"])
            reduce = jpeg_reduction(sd.get("height", 0), sd.get("width", 0), min_size)
            out.append(CameraImage(int(sd["timestamp"]), channel,
                                   functools.partial(read_rgb, path, reduce), path))
        out.sort(key=lambda c: c.timestamp_us)
        return out

    def map_rasterizer(self, grid: GridSpec, layers: tuple[str, ...]):
        location = self.info.location
        if not layers:
            return None
        if location not in NUSCENES_MAPS:
            raise SourceError(f"scene {self.info.name}: location {location!r} has no nuScenes map")
        expansion = Path(self.nusc.dataroot) / "maps" / "expansion" / f"{location}.json"
        if not expansion.is_file():
            raise SourceError(f"{expansion}: map expansion file is missing (build without maps "
                              "with --map-layers none)")
        nusc_map = load_map(str(self.nusc.dataroot), location)
        positions = np.array([s.global_from_ego[:2, 3] for s in self.sweeps()])
        return nuscenes_map_raster(nusc_map, positions, grid, layers)


@functools.lru_cache(maxsize=4)
def load_map(dataroot: str, location: str):
    import_devkit()
    from nuscenes.map_expansion.map_api import NuScenesMap

    return NuScenesMap(dataroot=dataroot, map_name=location)


def nuscenes_map_raster(nusc_map, positions_xy: np.ndarray, grid: GridSpec,
                        layers: tuple[str, ...]) -> MapRaster:
    """``layers`` of a devkit ``NuScenesMap`` rasterized (``get_map_mask``, north-aligned) over
    the ego positions <n, 2> by :class:`MapRaster`'s margin rule, in the global frame."""
    x0, y0, rows, cols = MapRaster.bounds(positions_xy, grid)
    res = grid.resolution
    width, height = cols * res, rows * res
    centre = (x0 + width / 2, y0 + height / 2)
    mask = nusc_map.get_map_mask((centre[0], centre[1], height, width), 0.0,
                                 list(layers), canvas_size=(rows, cols))
    return MapRaster(np.ascontiguousarray(mask.astype(np.uint8)), x0, y0, grid)
