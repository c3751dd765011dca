"""Directories of LiDAR scans plus a poses CSV, for any robot, as an ogmbench source.

Layout: one scene per directory. ``root`` either holds the scans itself (one scene, named after
the directory) or holds sub-directories that each hold scans (one scene each)::

    root/                      root/
      poses.csv                  drive_a/  poses.csv  000000.bin  000001.bin ...
      1632412345100000.bin       drive_b/  poses.csv  scan_0.pcd  scan_1.pcd ...
      1632412345200000.bin

Scans: ``.bin`` (float32, ``bin_fields`` = 4 values per point x, y, z, intensity as KITTI, or 5
as nuScenes' x, y, z, intensity, ring; NumPy only) and ``.pcd`` / ``.ply`` (read with open3d, an
optional extra: ``pip install -e ".[open3d]"``; intensity kept when the file has it).

No boxes: point clouds come without annotations, so every sweep's ``boxes`` is None and the
built scenes have no box arrays (the evaluator then reports no agent metrics).

Poses CSV: a header row with (at least) the columns ``timestamp, x, y, z, qw, qx, qy, qz``, one
row per scan giving ``global_from_ego`` (translation in metres, unit quaternion w-first) at the
scan time. ``timestamp`` is in ``timestamp_unit`` (``us`` default, or ``ns``, ``ms``, ``s``).

Matching scans to rows (``match``):

- ``"timestamp"``: every scan's file name (without ``.bin`` / ``.pcd`` / ``.ply`` /
  ``.pcd.bin``) is its timestamp in the CSV's unit, e.g. ``1632412345100000.bin``; each scan takes
  the row whose timestamp is within ``match_tolerance_us`` of it (rows without a scan are
  ignored, a scan without a row is an error);
- ``"order"``: scans sorted by name (numbers in names compared as numbers, so ``scan_2`` comes
  before ``scan_10``) take the rows in file order; the counts must be equal and the row
  timestamps strictly increasing;
- ``"auto"`` (default): ``"timestamp"`` when every scan name is a number and every scan finds
  its row that way, else ``"order"`` (so KITTI-style frame numbers ``000000.bin``, ``000001.bin``
  with one row per scan are matched by order).

Frames: with ``sensor_extrinsic`` (``x, y, z, qw, qx, qy, qz`` of ``ego_from_sensor``) the scans
are taken to be in the sensor frame and are handed on unchanged. Without it (default) the scans
are taken to be in the ego frame already (x forward, y left, z up, origin on the ground) with the
sensor ``sensor_height`` metres above the origin: ``ego_from_sensor`` is that translation and the
points are shifted by ``-sensor_height`` in z to put them in that sensor frame.

Splits: ``split`` for every scene, or :func:`~ogmbench.data.sources.base.hash_split` of the scene name.
No cameras, no maps.
"""
from __future__ import annotations

import csv
import math
import os
import re
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import ClassVar

import numpy as np

from ogmbench.data.sources.base import (FrameError, LidarSweep, SceneInfo, SourceError, SweepLimits,
                                        SweepsOnlyReader, check_sweep, hash_split, read_frame_bytes)
from ogmbench.data.store import safe_scene_name
from ogmbench.grid import transform_matrix

DEFAULT_SENSOR_HEIGHT = 1.8  # m, a roof-mounted sensor, when neither height nor extrinsic is given

__all__ = ["PointCloudSource", "PointCloudSceneReader", "parse_extrinsic", "read_poses_csv",
           "read_scan", "SCAN_SUFFIXES"]

SCAN_SUFFIXES = (".bin", ".pcd", ".ply")
POSE_COLUMNS = ("timestamp", "x", "y", "z", "qw", "qx", "qy", "qz")
_UNITS_TO_US = {"us": Decimal(1), "ns": Decimal("0.001"), "ms": Decimal(1000),
                "s": Decimal(1_000_000)}
# Any robot's sensor: no return beyond 1 km; intensity in whatever scale the driver wrote (some
# write calibrated, signed values), so only finite; the ring of a 5-field .bin a whole number
# below 128 (the most beams a spinning LiDAR has).
SCAN_LIMITS = SweepLimits(max_range_m=1000.0, intensity=(-np.inf, np.inf), rings=128, ring_row=4)
_NUMBER = re.compile(r"^[0-9]+(\.[0-9]+)?$")
_OPEN3D_HINT = 'reading .pcd/.ply scans needs open3d: pip install -e ".[open3d]"'
_LIBUSB_HINT = ("open3d is installed but cannot load libusb-1.0: apt-get install -y libusb-1.0-0 "
                "(or pip install libusb-package and LD_PRELOAD its libusb-1.0.so), "
                "see docs/sources.md")


def _open3d():
    """Import open3d lazily; ImportError with a one-line hint when it cannot be used."""
    try:
        import open3d
    except ImportError as e:
        raise ImportError(_LIBUSB_HINT if "libusb" in str(e) else _OPEN3D_HINT) from None
    except OSError as e:  # a shared library missing at load time
        raise ImportError(_LIBUSB_HINT if "libusb" in str(e) else f"{_OPEN3D_HINT} ({e})") from None
    open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)
    return open3d


def parse_extrinsic(value) -> tuple[float, ...]:
    """``x, y, z, qw, qx, qy, qz`` of ``ego_from_sensor`` from a string "x,y,z,qw,qx,qy,qz" or
    a sequence of 7 numbers; SourceError (one line) otherwise."""
    if isinstance(value, str):
        parts = [p for p in re.split(r"[,\s]+", value.strip()) if p]
    else:
        parts = list(value)
    try:
        nums = tuple(float(p) for p in parts)
    except (TypeError, ValueError):
        nums = ()
    if len(nums) != 7 or not all(math.isfinite(v) for v in nums) or \
            math.sqrt(sum(v * v for v in nums[3:])) < 1e-9:
        raise SourceError(f"pointclouds: sensor extrinsic must be 7 numbers x,y,z,qw,qx,qy,qz "
                          f"(a non-zero quaternion), got {value!r}")
    return nums


def _scan_key(path: Path) -> str:
    """File name without the scan suffix (``.pcd.bin`` counts as one suffix)."""
    name = path.name
    low = name.lower()
    for suffix in (".pcd.bin",) + SCAN_SUFFIXES:
        if low.endswith(suffix):
            return name[: -len(suffix)]
    return name


def _natural_key(path: Path):
    return [(0, int(t), "") if t.isdigit() else (1, 0, t)
            for t in re.split(r"(\d+)", path.name) if t]


def _scan_files(directory: Path) -> list[Path]:
    return [p for p in directory.iterdir()
            if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES]


def _safe_name(name: str) -> str:
    """Path-safe scene name of a directory name (see ogmbench.data.store.validate_scene_name)."""
    try:
        return safe_scene_name(name)
    except ValueError:
        raise SourceError(f"pointclouds: cannot derive a scene name from directory {name!r}") from None


def _to_us(text: str, unit: str) -> int:
    d = Decimal(text.strip())
    if not d.is_finite():
        raise InvalidOperation
    return int((d * _UNITS_TO_US[unit]).to_integral_value())


@dataclass
class PoseRow:
    """One row of a poses CSV: time and ``global_from_ego``."""

    line: int
    timestamp_us: int
    global_from_ego: np.ndarray     # <np.float64: 4, 4>


def read_poses_csv(path: str | os.PathLike, timestamp_unit: str = "us") -> list[PoseRow]:
    """Rows of a poses CSV in file order.

    :raises SourceError: a missing file or column, a value that is not a finite number, a
        zero quaternion, duplicate timestamps; the message names the file and line.
    """
    path = os.fspath(path)
    if timestamp_unit not in _UNITS_TO_US:
        raise SourceError(f"pointclouds: timestamp unit must be one of {', '.join(_UNITS_TO_US)}, "
                          f"got {timestamp_unit!r}")
    try:
        f = open(path, newline="")
    except OSError as e:
        raise SourceError(f"pointclouds: cannot read poses CSV {path}: {e.strerror}") from None
    rows: list[PoseRow] = []
    with f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise SourceError(f"pointclouds: {path} is empty (expected a header row "
                              f"{','.join(POSE_COLUMNS)})")
        names = [h.strip().lower() for h in header]
        missing = [c for c in POSE_COLUMNS if c not in names]
        if missing:
            raise SourceError(f"pointclouds: {path}: header lacks column(s) {', '.join(missing)} "
                              f"(expected {','.join(POSE_COLUMNS)})")
        col = {c: names.index(c) for c in POSE_COLUMNS}
        for row in reader:
            line = reader.line_num
            if not row or all(not c.strip() for c in row):
                continue
            try:
                t = _to_us(row[col["timestamp"]], timestamp_unit)
                vals = [float(row[col[c]]) for c in POSE_COLUMNS[1:]]
                if not all(math.isfinite(v) for v in vals):
                    raise ValueError
            except (IndexError, ValueError, InvalidOperation):
                raise SourceError(f"pointclouds: {path}: line {line}: expected numbers for "
                                  f"{','.join(POSE_COLUMNS)}, got {','.join(row)}") from None
            try:
                m = transform_matrix(vals[:3], vals[3:])
            except ValueError as e:
                raise SourceError(f"pointclouds: {path}: line {line}: {e}") from None
            rows.append(PoseRow(line, t, m))
    if not rows:
        raise SourceError(f"pointclouds: {path} has a header but no pose rows")
    ts = sorted(r.timestamp_us for r in rows)
    dup = [a for a, b in zip(ts, ts[1:]) if a == b]
    if dup:
        line = next(r.line for r in rows if r.timestamp_us == dup[0])
        raise SourceError(f"pointclouds: {path}: line {line}: timestamp {dup[0]} us appears twice")
    return rows


def read_scan(path: str | os.PathLike, bin_fields: int = 4) -> np.ndarray:
    """Points of one scan file.

    :return: <np.float32: k, n>: rows x, y, z, intensity (and ring for 5-field ``.bin``); a
        ``.pcd``/``.ply`` without intensity gets intensity 0.
    :raises FrameError: unreadable, wrong size, empty or implausible (see :data:`SCAN_LIMITS`
        and :func:`~ogmbench.data.sources.base.check_sweep`; the message names the file).
    """
    path = os.fspath(path)
    low = path.lower()
    if low.endswith(".bin"):
        data = read_frame_bytes(path)
        if not data:
            raise FrameError(f"{path}: empty scan (0 bytes)")
        if len(data) % (4 * bin_fields):
            raise FrameError(f"{path}: {len(data)} bytes is not a whole number of points of "
                             f"{bin_fields} float32 values ({bin_fields * 4} bytes each)")
        raw = np.frombuffer(data, dtype="<f4").reshape(-1, bin_fields)
        points = np.ascontiguousarray(raw.T, dtype=np.float32)
        check_sweep(points, path, SCAN_LIMITS)
        return points
    if low.endswith((".pcd", ".ply")):
        try:
            o3d = _open3d()
        except ImportError as e:
            raise FrameError(f"{path}: {e}") from None
        if not os.path.isfile(path):
            raise FrameError(f"{path}: no such file")
        pc = o3d.t.io.read_point_cloud(path)
        if "positions" not in pc.point or pc.point.positions.shape[0] == 0:
            raise FrameError(f"{path}: no points read (corrupt or empty file)")
        xyz = pc.point.positions.numpy().astype(np.float32)
        out = np.zeros((4, xyz.shape[0]), np.float32)
        out[:3] = xyz.T
        if "intensity" in pc.point:
            inten = pc.point.intensity.numpy().reshape(-1)
            if inten.size == xyz.shape[0]:
                out[3] = inten
        check_sweep(out, path, SCAN_LIMITS)
        return out
    raise FrameError(f"{path}: not a scan file (expected {', '.join(SCAN_SUFFIXES)})")


@dataclass
class _ScanLoader:
    """Picklable lazy loader: scan file -> <np.float32: k, n> in the sensor frame."""

    path: str
    bin_fields: int
    z_shift: float = 0.0

    def __call__(self) -> np.ndarray:
        pts = read_scan(self.path, self.bin_fields)
        if self.z_shift:
            pts[2] -= np.float32(self.z_shift)
        return pts


@dataclass(frozen=True)
class PointCloudSource:
    """Scans plus poses CSV per directory (see the module docstring for layout and rules).

    :param root: the scene directory, or a directory of scene directories.
    :param poses_csv: a bare file name looked up in every scene directory (default
        ``poses.csv``), or a path (with a directory part) to one CSV for a single-scene root (a
        bare name absent from a single scene directory is also tried as a path).
    :param match: ``"auto"``, ``"timestamp"`` or ``"order"``.
    :param timestamp_unit: unit of the CSV timestamps and timestamp file names.
    :param match_tolerance_us: largest |scan time - row time| in timestamp matching.
    :param sensor_extrinsic: ``(x, y, z, qw, qx, qy, qz)`` of ``ego_from_sensor`` (or the same as
        a string): scans are in the sensor frame. None: scans are in the ego frame.
    :param sensor_height: the sensor's height above the ego origin: with ``sensor_extrinsic``
        its z (None takes it from there; another value is refused), else default 1.8 m. The
        store records the value that ran.
    :param bin_fields: float32 values per point in ``.bin`` scans (4 or 5).
    :param split: split of every scene; None for :func:`hash_split` of the scene name.
    """

    root: str
    poses_csv: str = "poses.csv"
    match: str = "auto"
    timestamp_unit: str = "us"
    match_tolerance_us: int = 500
    sensor_extrinsic: tuple[float, ...] | str | None = None
    sensor_height: float | None = None
    bin_fields: int = 4
    split: str | None = None
    name: ClassVar[str] = "pointclouds"

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", os.fspath(self.root))
        object.__setattr__(self, "poses_csv", os.fspath(self.poses_csv))
        if self.match not in ("auto", "timestamp", "order"):
            raise SourceError(f"pointclouds: match must be auto, timestamp or order, "
                              f"got {self.match!r}")
        if self.timestamp_unit not in _UNITS_TO_US:
            raise SourceError(f"pointclouds: timestamp unit must be one of "
                              f"{', '.join(_UNITS_TO_US)}, got {self.timestamp_unit!r}")
        if self.bin_fields not in (4, 5):
            raise SourceError(f"pointclouds: bin_fields must be 4 or 5, got {self.bin_fields!r}")
        if not (isinstance(self.match_tolerance_us, (int, np.integer))
                and self.match_tolerance_us >= 0):
            raise SourceError(f"pointclouds: match_tolerance_us must be an integer >= 0, "
                              f"got {self.match_tolerance_us!r}")
        if self.sensor_height is not None and not (isinstance(self.sensor_height, (int, float))
                                                   and math.isfinite(self.sensor_height)):
            raise SourceError(f"pointclouds: sensor_height must be a number, "
                              f"got {self.sensor_height!r}")
        if self.sensor_extrinsic is not None:
            object.__setattr__(self, "sensor_extrinsic", parse_extrinsic(self.sensor_extrinsic))
            z = float(self.sensor_extrinsic[2])
            if self.sensor_height is not None and float(self.sensor_height) != z:
                raise SourceError(f"pointclouds: sensor_height {self.sensor_height} contradicts the "
                                  f"sensor_extrinsic's z {z}; give one of them")
            object.__setattr__(self, "sensor_height", z)  # what the build uses, recorded as such
        elif self.sensor_height is None:
            object.__setattr__(self, "sensor_height", DEFAULT_SENSOR_HEIGHT)
        if self.split is not None and self.split not in ("train", "val", "test"):
            raise SourceError(f"pointclouds: split must be train, val or test, got {self.split!r}")

    # ----- listing ---------------------------------------------------------------------------
    def _scene_dirs(self) -> list[Path]:
        root = Path(self.root)
        if not root.is_dir():
            raise SourceError(f"pointclouds: {self.root} is not a directory (expected a directory "
                              f"of scans, or of scene directories of scans)")
        if _scan_files(root):
            return [root]
        subs = sorted((p for p in root.iterdir() if p.is_dir() and _scan_files(p)),
                      key=lambda p: p.name)
        if not subs:
            raise SourceError(f"pointclouds: no scans ({', '.join(SCAN_SUFFIXES)}) in {self.root} "
                              f"or its sub-directories")
        return subs

    def _csv_for(self, directory: Path, n_scenes: int) -> Path:
        p = Path(self.poses_csv)
        if p.is_absolute() or len(p.parts) > 1:
            if n_scenes > 1:
                raise SourceError(f"pointclouds: {self.root} holds {n_scenes} scene directories; "
                                  f"give poses_csv as a file name found in each of them, "
                                  f"not the path {self.poses_csv}")
            return p
        if not (directory / p).exists() and p.is_file() and n_scenes == 1:
            return p  # a bare name that is not in the scene directory but in the working directory
        return directory / p

    def scenes(self) -> list[SceneInfo]:
        dirs = self._scene_dirs()
        out = []
        for d in dirs:
            name = _safe_name(d.resolve().name)
            out.append(SceneInfo(name=name, split=self.split or hash_split(name),
                                 key=str(d.resolve())))
        if len({s.name for s in out}) != len(out):
            raise SourceError(f"pointclouds: two scene directories under {self.root} give the "
                              "same scene name")
        return out

    def open_scene(self, info: SceneInfo) -> "PointCloudSceneReader":
        """Read the poses CSV and match it to the scans; SourceError (one line) on a mismatch."""
        d = Path(info.key)
        if not d.is_dir():
            raise SourceError(f"pointclouds: scene directory {info.key} does not exist")
        n_scenes = len(self._scene_dirs())
        csv_path = self._csv_for(d, n_scenes)
        scans = _scan_files(d)
        if any(p.suffix.lower() in (".pcd", ".ply") for p in scans):
            try:
                _open3d()
            except ImportError as e:
                first = next(p for p in scans if p.suffix.lower() in (".pcd", ".ply"))
                raise SourceError(f"pointclouds: {e} (found {first})") from None
        rows = read_poses_csv(csv_path, self.timestamp_unit)
        matched = self._match(scans, rows, csv_path)
        if self.sensor_extrinsic is not None:
            e = self.sensor_extrinsic
            ego_from_sensor = transform_matrix(e[:3], e[3:])
            z_shift = 0.0
        else:
            ego_from_sensor = transform_matrix((0.0, 0.0, float(self.sensor_height)))
            z_shift = float(self.sensor_height)
        sweeps = [LidarSweep(timestamp_us=row.timestamp_us,
                             points=_ScanLoader(str(scan), self.bin_fields, z_shift),
                             ego_from_sensor=ego_from_sensor.copy(),
                             global_from_ego=row.global_from_ego, path=str(scan))
                  for scan, row in matched]
        sweeps.sort(key=lambda s: s.timestamp_us)
        return PointCloudSceneReader(info, sweeps)

    def _match(self, scans: list[Path], rows: list[PoseRow], csv_path: Path
               ) -> list[tuple[Path, PoseRow]]:
        if self.match == "auto":
            if all(_NUMBER.match(_scan_key(p)) for p in scans):
                try:
                    return self._match_by(scans, rows, csv_path, "timestamp")
                except SourceError as e:
                    if len(scans) != len(rows):
                        raise SourceError(f"{e}; matching by sorted order is no way out either: "
                                          f"{len(scans)} scans, {len(rows)} pose rows") from None
            return self._match_by(scans, rows, csv_path, "order")
        return self._match_by(scans, rows, csv_path, self.match)

    def _match_by(self, scans: list[Path], rows: list[PoseRow], csv_path: Path, mode: str
                  ) -> list[tuple[Path, PoseRow]]:
        if mode == "order":
            scans = sorted(scans, key=_natural_key)
            if len(scans) != len(rows):
                raise SourceError(f"pointclouds: {scans[0].parent} has {len(scans)} scans but "
                                  f"{csv_path} has {len(rows)} pose rows (matched by sorted "
                                  f"order, the counts must be equal)")
            for a, b in zip(rows, rows[1:]):
                if b.timestamp_us <= a.timestamp_us:
                    raise SourceError(f"pointclouds: {csv_path}: line {b.line}: timestamps must "
                                      f"increase when scans are matched by sorted order")
            return list(zip(scans, rows))
        by_time = sorted(rows, key=lambda r: r.timestamp_us)
        times = np.array([r.timestamp_us for r in by_time], dtype=np.int64)
        out, used = [], {}
        for scan in sorted(scans, key=_natural_key):
            key = _scan_key(scan)
            if not _NUMBER.match(key):
                raise SourceError(f"pointclouds: {scan}: file name {key!r} is not a timestamp "
                                  f"(matching by timestamp; use match='order' otherwise)")
            t = _to_us(key, self.timestamp_unit)
            k = int(np.searchsorted(times, t))
            best = min((j for j in (k - 1, k) if 0 <= j < len(times)),
                       key=lambda j: abs(int(times[j]) - t))
            if abs(int(times[best]) - t) > self.match_tolerance_us:
                raise SourceError(f"pointclouds: {scan}: no pose row in {csv_path} within "
                                  f"{self.match_tolerance_us} us of its time {t} us (nearest "
                                  f"{int(times[best])} us, line {by_time[best].line})")
            if best in used:
                raise SourceError(f"pointclouds: {scan} and {used[best]} both match line "
                                  f"{by_time[best].line} of {csv_path}")
            used[best] = scan
            out.append((scan, by_time[best]))
        return out


class PointCloudSceneReader(SweepsOnlyReader):
    """The sweeps of one scene directory (no cameras, no map, no ground-truth boxes)."""
