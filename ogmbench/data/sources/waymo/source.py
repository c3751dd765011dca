"""The Waymo source: segment files found under a root, one scene each, and its options."""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from ogmbench.data.sources.base import SceneInfo, SourceError, hash_split
from ogmbench.data.sources.waymo.options import WaymoReadOptions
from ogmbench.data.sources.waymo.protos import LASER_NAMES
from ogmbench.data.store import safe_scene_name

__all__ = ["WaymoSource", "scene_name_from_path"]

#: Directory names that carry the official split.
_SPLIT_DIRS = {"training": "train", "validation": "val", "testing": "test",
               "train": "train", "val": "val", "test": "test"}


def scene_name_from_path(path: str | os.PathLike) -> str:
    """Path-safe scene name of a segment file.

    Official files are named ``segment-<context name>_with_camera_labels.tfrecord``; the name is
    the context name (prefix ``segment-`` and suffixes ``_with_camera_labels`` /
    ``_with_no_camera_labels`` dropped). Characters outside ``[A-Za-z0-9_.-]`` become ``_``,
    runs of dots become ``_``, the name starts with a letter or digit and has at most 128
    characters; the result passes :func:`ogmbench.data.store.validate_scene_name`.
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
        from ogmbench.data.sources.waymo.reader import WaymoSceneReader

        return WaymoSceneReader(self.read_options(), info)

    def read_options(self) -> WaymoReadOptions:
        """The options a segment is read with (what the reader and the map need)."""
        return WaymoReadOptions(lasers=self.lasers, returns=self.returns,
                                lane_half_width=self.lane_half_width,
                                clip_to_road_edges=self.clip_to_road_edges,
                                close_gaps=self.close_gaps, stop_line_depth=self.stop_line_depth,
                                check_crc=self.check_crc)
