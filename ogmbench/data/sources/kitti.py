"""KITTI odometry / SemanticKITTI sequences as an ogmbench source (``--dataset kitti``).

Layout (``dataroot`` is the folder holding ``sequences/``; KITTI's own ``dataset/`` folder)::

    dataroot/sequences/00/velodyne/000000.bin   float32 x, y, z, reflectance per point
                          calib.txt             "Tr: 12 numbers" (velodyne -> left camera, 3x4)
                          poses.txt             one 3x4 row-major pose per scan (12 numbers)
                          times.txt             seconds per scan
                          labels/000000.label   optional: uint32 per point (SemanticKITTI)
    dataroot/poses/00.txt                       used when sequences/00/poses.txt is absent
                                                (KITTI odometry's ground-truth layout)

Each sequence is one scene, named ``kitti-<sequence>`` (``kitti-00``). Scan ``i`` is
``velodyne/<i:06d>.bin`` and takes line ``i`` of ``poses.txt`` and ``times.txt``.

Frames. A pose line is ``cam0_from_cam_i``: the left camera of scan ``i`` in the frame of the
left camera at scan 0 (camera frame: x right, y down, z forward). ``Tr`` is
``cam_from_velodyne``. As SemanticKITTI's own tools do, the lidar pose is
``global_from_lidar_i = inv(Tr) @ cam0_from_cam_i @ Tr``, so the global frame is the velodyne
frame of scan 0 (x forward, y left, z up: the ego convention). The ego origin is on the ground
below the velodyne: ``ego_from_sensor`` is a translation of ``sensor_height`` (default 1.73 m,
the HDL-64E's mounting height in KITTI's set-up) up, and
``global_from_ego = global_from_lidar @ inv(ego_from_sensor)``. Points are handed on unchanged
(sensor frame).

Labels (SemanticKITTI): lower 16 bits the semantic class, upper 16 bits the instance id. They
are not used by the build; ``ogmbench bench ground --dataset kitti`` scores ground segmentation
against them (:mod:`ogmbench.bench.ground_bench`).

Splits: ``split`` for every sequence, ``"semantickitti"`` for SemanticKITTI's (train 00-07,
09, 10; val 08; test 11-21), or (default) :func:`~ogmbench.data.sources.base.hash_split` of the
scene name. No cameras, no maps, no boxes.

Bad input: a scan whose size is not a whole number of 16-byte points, an empty or implausible
scan (:data:`HDL64_LIMITS`) is a :class:`FrameError` when loaded (skipped and counted by the
build); a missing ``sequences/`` folder, sequence, ``calib.txt`` ``Tr`` line, ``poses.txt`` or
``times.txt``, a line that is not 12 (or 1) numbers, or a ``poses.txt`` / ``times.txt`` whose
line count differs from the scan count is a :class:`SourceError` naming the file.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from ogmbench import libm
from ogmbench.data.sources.base import (FrameError, LidarSweep, SceneInfo, SourceError, SweepLimits,
                                        SweepsOnlyReader, check_sweep, hash_split, read_frame_bytes)
from ogmbench.data.store import safe_scene_name
from ogmbench.grid import invert_transform, transform_matrix

__all__ = ["KittiSource", "KittiSceneReader", "HDL64_LIMITS", "DEFAULT_SENSOR_HEIGHT",
           "SEMANTICKITTI_SPLIT", "read_calib_tr", "read_poses", "read_times", "read_scan",
           "read_labels", "lidar_poses"]

#: The velodyne's height above the ground in KITTI's set-up (Geiger et al., IJRR 2013), metres.
DEFAULT_SENSOR_HEIGHT = 1.73
#: Velodyne HDL-64E: 64 beams, rated to 120 m; KITTI stores reflectance in [0, 1]. KITTI's scans
#: carry no ring row, so ``rings`` only documents the sensor.
HDL64_LIMITS = SweepLimits(max_range_m=120.0, intensity=(0.0, 1.0), rings=64, ring_row=4)
#: SemanticKITTI's official split of the 22 odometry sequences.
SEMANTICKITTI_SPLIT = {**{f"{s:02d}": "train" for s in (0, 1, 2, 3, 4, 5, 6, 7, 9, 10)},
                       "08": "val", **{f"{s:02d}": "test" for s in range(11, 22)}}
_SPLITS = ("train", "val", "test", "semantickitti")
_POINT_BYTES = 16  # 4 float32: x, y, z, reflectance


def _normalise_sequence(value) -> str:
    text = str(value).strip()
    if not text:
        raise SourceError("kitti: empty sequence name in sequences")
    return f"{int(text):02d}" if text.isdigit() else text


def _parse_sequences(value) -> tuple[str, ...] | None:
    if value is None:
        return None
    items = [v for v in re.split(r"[,\s]+", value.strip()) if v] if isinstance(value, str) \
        else list(value)
    if not items:
        return None
    return tuple(sorted(set(_normalise_sequence(v) for v in items)))


def _read_lines(path: str, what: str) -> list[str]:
    """The lines of a text file; SourceError naming ``what`` and the file if it cannot be read."""
    try:
        with open(path) as f:
            return f.read().splitlines()
    except OSError as e:
        raise SourceError(f"kitti: cannot read {what} {path}: {e.strerror or e}") from None


def read_calib_tr(path: str | os.PathLike) -> np.ndarray:
    """``cam_from_velodyne`` (4x4) of a KITTI ``calib.txt`` (its ``Tr:`` line; ``P0``..``P3``
    are ignored).

    :raises SourceError: the file is missing, has no ``Tr`` line, or ``Tr`` is not 12 numbers of
        a rigid transform; the message names the file.
    """
    path = os.fspath(path)
    lines = _read_lines(path, "calibration")
    for k, line in enumerate(lines, 1):
        key, sep, rest = line.partition(":")
        if not sep or key.strip() not in ("Tr", "Tr_velo_to_cam"):
            continue
        try:
            vals = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            vals = np.zeros(0)
        if vals.size != 12 or not np.all(np.isfinite(vals)):
            raise SourceError(f"kitti: {path}: line {k}: Tr must be 12 numbers (a 3x4 matrix), "
                              f"got {rest.strip()!r}")
        m = np.eye(4)
        m[:3] = vals.reshape(3, 4)
        if np.abs(m[:3, :3] @ m[:3, :3].T - np.eye(3)).max() > 1e-3:
            raise SourceError(f"kitti: {path}: line {k}: Tr is not a rigid transform (its 3x3 "
                              "part is not a rotation)")
        return m
    raise SourceError(f"kitti: {path} has no 'Tr:' line (velodyne -> camera calibration)")


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """<np.float64: n, 4, 4> poses of a KITTI poses file (one 3x4 row-major matrix a line).

    :raises SourceError: missing file, or a line that is not 12 finite numbers (names the line).
    """
    path = os.fspath(path)
    lines = _read_lines(path, "poses")
    out = []
    for k, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            vals = []
        if len(vals) != 12 or not all(math.isfinite(v) for v in vals):
            raise SourceError(f"kitti: {path}: line {k}: expected 12 numbers (a 3x4 pose), "
                              f"got {line.strip()[:80]!r}")
        m = np.eye(4)
        m[:3] = np.reshape(vals, (3, 4))
        out.append(m)
    return np.stack(out) if out else np.zeros((0, 4, 4))


def read_times(path: str | os.PathLike) -> np.ndarray:
    """<np.int64: n> scan times (µs) of a KITTI ``times.txt`` (seconds, one a line).

    :raises SourceError: missing file, a line that is not a number, times that do not increase.
    """
    path = os.fspath(path)
    lines = _read_lines(path, "times")
    out, where = [], []
    for k, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            t = float(line)
            if not math.isfinite(t):
                raise ValueError
        except ValueError:
            raise SourceError(f"kitti: {path}: line {k}: expected a time in seconds, "
                              f"got {line.strip()[:80]!r}") from None
        out.append(round(t * 1_000_000))
        where.append(k)
    us = np.array(out, dtype=np.int64)
    bad = np.flatnonzero(np.diff(us) <= 0)
    if bad.size:
        raise SourceError(f"kitti: {path}: line {where[bad[0] + 1]}: times must increase")
    return us


def read_scan(path: str | os.PathLike) -> np.ndarray:
    """<np.float32: 4, n> x, y, z, reflectance of a KITTI velodyne scan, in the velodyne frame.

    :raises FrameError: unreadable, empty, not a whole number of 16-byte points, or implausible
        for an HDL-64E (:data:`HDL64_LIMITS`); the message names the file.
    """
    path = os.fspath(path)
    data = read_frame_bytes(path)
    if not data:
        raise FrameError(f"{path}: empty scan (0 bytes)")
    if len(data) % _POINT_BYTES:
        raise FrameError(f"{path}: {len(data)} bytes is not a whole number of points of 4 "
                         f"float32 values ({_POINT_BYTES} bytes each): truncated scan")
    points = np.ascontiguousarray(np.frombuffer(data, dtype="<f4").reshape(-1, 4).T,
                                  dtype=np.float32)
    check_sweep(points, path, HDL64_LIMITS)
    return points


def read_labels(path: str | os.PathLike, n_points: int | None = None) -> np.ndarray:
    """<np.uint16: n> semantic classes (lower 16 bits) of a SemanticKITTI ``.label`` file.

    :raises FrameError: unreadable, not whole uint32 values, or not ``n_points`` labels.
    """
    path = os.fspath(path)
    data = read_frame_bytes(path)
    if len(data) % 4:
        raise FrameError(f"{path}: {len(data)} bytes is not a whole number of uint32 labels")
    raw = np.frombuffer(data, dtype="<u4")
    if n_points is not None and raw.size != n_points:
        raise FrameError(f"{path}: {raw.size} labels for {n_points} points")
    return (raw & 0xFFFF).astype(np.uint16)


def lidar_poses(cam0_from_cam: np.ndarray, cam_from_velo: np.ndarray) -> np.ndarray:
    """``global_from_lidar_i = inv(Tr) @ cam0_from_cam_i @ Tr`` for every pose (n, 4, 4)."""
    velo_from_cam = invert_transform(cam_from_velo)
    return np.einsum("ij,njk,kl->nil", velo_from_cam, np.asarray(cam0_from_cam, np.float64),
                     cam_from_velo)


@dataclass
class _ScanLoader:
    """Picklable lazy loader of one scan (the pipeline counts its FrameErrors per sweep)."""

    path: str

    def __call__(self) -> np.ndarray:
        return read_scan(self.path)


@dataclass(frozen=True)
class _Sequence:
    """One sequence folder, its files checked against each other."""

    name: str
    directory: Path
    scans: tuple[Path, ...]
    calib: Path
    poses: Path
    times: Path


@dataclass(frozen=True)
class KittiSource:
    """KITTI odometry / SemanticKITTI sequences (see the module docstring for layout and frames).

    :param dataroot: the folder holding ``sequences/``.
    :param sequences: sequence names to read (``("00", "08")``, ``"00,08"`` or numbers; numbers
        are written with two digits); None for every sequence folder with a ``velodyne/`` folder.
    :param sensor_height: the velodyne's height above the ego origin on the ground (m).
    :param split: ``train`` / ``val`` / ``test`` for every sequence, ``semantickitti`` for
        SemanticKITTI's split, None for :func:`hash_split` of the scene name.
    """

    dataroot: str
    sequences: tuple[str, ...] | str | None = None
    sensor_height: float = DEFAULT_SENSOR_HEIGHT
    split: str | None = None
    name: ClassVar[str] = "kitti"

    def __post_init__(self) -> None:
        object.__setattr__(self, "dataroot", os.fspath(self.dataroot))
        object.__setattr__(self, "sequences", _parse_sequences(self.sequences))
        h = self.sensor_height
        if isinstance(h, bool) or not isinstance(h, (int, float, np.floating, np.integer)) \
                or not math.isfinite(h) or h <= 0:
            raise SourceError(f"kitti: sensor_height must be a number > 0 (m), got {h!r}")
        object.__setattr__(self, "sensor_height", float(h))
        if self.split is not None and self.split not in _SPLITS:
            raise SourceError(f"kitti: split must be one of {', '.join(_SPLITS)}, "
                              f"got {self.split!r}")

    # ----- listing ---------------------------------------------------------------------------
    def _sequence_dirs(self) -> list[Path]:
        root = Path(self.dataroot) / "sequences"
        if not root.is_dir():
            raise SourceError(f"kitti: {self.dataroot} has no sequences/ folder (expected "
                              "DATAROOT/sequences/NN/velodyne/NNNNNN.bin)")
        found = sorted(p for p in root.iterdir() if (p / "velodyne").is_dir())
        if not found:
            raise SourceError(f"kitti: no sequence folder with a velodyne/ folder in {root}")
        if self.sequences is None:
            return found
        by_name = {p.name: p for p in found}
        missing = [s for s in self.sequences if s not in by_name]
        if missing:
            raise SourceError(f"kitti: sequence(s) {', '.join(missing)} not in {root} "
                              f"(found {', '.join(by_name)})")
        return [by_name[s] for s in self.sequences]

    def _poses_file(self, d: Path) -> Path:
        own = d / "poses.txt"
        if own.is_file():
            return own
        odometry = Path(self.dataroot) / "poses" / f"{d.name}.txt"
        if odometry.is_file():
            return odometry
        raise SourceError(f"kitti: {own} is missing (nor is there {odometry}); KITTI's ground "
                          "truth covers sequences 00-10 (SemanticKITTI's poses.txt all of them), "
                          "choose sequences with poses")

    def _sequence(self, d: Path) -> _Sequence:
        velodyne = d / "velodyne"
        scans = sorted((p for p in velodyne.iterdir() if p.suffix == ".bin"),
                       key=lambda p: (0, int(p.stem), "") if p.stem.isdigit() else (1, 0, p.name))
        if not scans:
            raise SourceError(f"kitti: no .bin scans in {velodyne}")
        numbers = [int(p.stem) if p.stem.isdigit() else -1 for p in scans]
        if numbers != list(range(len(scans))):
            first = next(p for p, k, want in zip(scans, numbers, range(len(scans))) if k != want)
            raise SourceError(f"kitti: {velodyne}: scans must be named 000000.bin, 000001.bin, "
                              f"... without gaps ({len(scans)} scans, unexpected {first.name})")
        calib = d / "calib.txt"
        if not calib.is_file():
            raise SourceError(f"kitti: {calib} is missing (velodyne -> camera calibration 'Tr')")
        times = d / "times.txt"
        if not times.is_file():
            raise SourceError(f"kitti: {times} is missing (one time in seconds per scan)")
        return _Sequence(d.name, d, tuple(scans), calib, self._poses_file(d), times)

    def _read(self, seq: _Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cam_from_velo, cam0_from_cam poses, times µs), counts checked against the scans."""
        tr = read_calib_tr(seq.calib)
        n = len(seq.scans)
        poses = read_poses(seq.poses)
        if len(poses) != n:
            raise SourceError(f"kitti: {seq.poses} has {len(poses)} poses but "
                              f"{seq.directory / 'velodyne'} has {n} scans (one pose line per "
                              "scan expected)")
        times = read_times(seq.times)
        if len(times) != n:
            raise SourceError(f"kitti: {seq.times} has {len(times)} times but "
                              f"{seq.directory / 'velodyne'} has {n} scans (one time line per "
                              "scan expected)")
        return tr, poses, times

    def _split_of(self, sequence: str, name: str) -> str:
        if self.split == "semantickitti":
            return SEMANTICKITTI_SPLIT.get(sequence) or hash_split(name)
        return self.split or hash_split(name)

    def scenes(self) -> list[SceneInfo]:
        """Every selected sequence, its files checked (so a bad sequence fails before a store
        is made)."""
        out = []
        for d in self._sequence_dirs():
            seq = self._sequence(d)
            self._read(seq)
            try:
                name = safe_scene_name(f"kitti-{d.name}")
            except ValueError:
                raise SourceError(f"kitti: cannot derive a scene name from {d}") from None
            out.append(SceneInfo(name=name, split=self._split_of(d.name, name),
                                 location="karlsruhe", key=str(d.resolve())))
        return out

    def open_scene(self, info: SceneInfo) -> "KittiSceneReader":
        d = Path(info.key)
        if not (d / "velodyne").is_dir():
            raise SourceError(f"kitti: sequence folder {info.key} does not exist")
        seq = self._sequence(d)
        tr, cam_poses, times = self._read(seq)
        ego_from_sensor = transform_matrix((0.0, 0.0, self.sensor_height))
        sensor_from_ego = invert_transform(ego_from_sensor)
        global_from_lidar = lidar_poses(cam_poses, tr)
        sweeps, labels = [], []
        for scan, t, pose in zip(seq.scans, times, global_from_lidar):
            sweeps.append(LidarSweep(timestamp_us=int(t), points=_ScanLoader(str(scan)),
                                     ego_from_sensor=ego_from_sensor.copy(),
                                     global_from_ego=libm.matmul(pose, sensor_from_ego), path=str(scan)))
            label = d / "labels" / f"{scan.stem}.label"
            labels.append(str(label) if label.is_file() else None)
        return KittiSceneReader(info, sweeps, labels)


class KittiSceneReader(SweepsOnlyReader):
    """The sweeps of one sequence (no cameras, no map, no boxes); ``label_paths[i]`` is the
    SemanticKITTI label file of sweep ``i`` or None."""

    def __init__(self, info: SceneInfo, sweeps: list[LidarSweep], label_paths: list[str | None]):
        super().__init__(info, sweeps)
        self.label_paths = label_paths
