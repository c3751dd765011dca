"""One Waymo segment file: its index of records, the lazy sweep and image loaders, the map."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ogmbench.data.formats.tfrecord import TFRecordError, read_record_at
from ogmbench.data.sources.base import (CameraImage, FrameError, LidarSweep, SceneInfo, SourceError,
                                        check_sweep, decode_rgb, jpeg_reduction)
from ogmbench.data.sources.map_raster import MapRaster
from ogmbench.data.sources.waymo.boxes import FrameBoxLoader
from ogmbench.data.sources.waymo.maps import rasterize_map_features
from ogmbench.data.sources.waymo.options import WaymoReadOptions
from ogmbench.data.sources.waymo.protos import (CAMERA_ALIASES, FRAME_PERIOD_US, CAMERA_NAMES,
                                                LASER_NAMES, MAP_LAYERS, dataset_pb2)
from ogmbench.data.sources.waymo.range_image import WAYMO_LIMITS, frame_points
from ogmbench.data.sources.waymo.records import read_frame_bytes
from ogmbench.grid import GridSpec, se2_from_se3

__all__ = ["WaymoSceneReader"]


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

    def __init__(self, options: WaymoReadOptions, info: SceneInfo):
        self.options = options
        self.info = info
        self.path = info.key
        self._entries: list[_FrameEntry] | None = None
        self._camera_sizes: dict[int, tuple[int, int]] = {}   # camera -> (height, width)

    # ----- index -----------------------------------------------------------------------------
    def _index(self) -> list[_FrameEntry]:
        if self._entries is not None:
            return self._entries
        pb = dataset_pb2()
        first_laser = LASER_NAMES[self.options.lasers[0]]
        entries: list[_FrameEntry] = []
        try:
            size = os.path.getsize(self.path)
            f = open(self.path, "rb")
        except OSError as e:
            raise SourceError(f"waymo: cannot read {self.path}: {e.strerror or e}") from None
        with f:
            offset, index = 0, 0
            while offset < size:
                try:
                    data = read_record_at(f, self.path, offset, self.options.check_crc)
                except TFRecordError as ex:
                    entries.append(_FrameEntry(index, offset, error=ex.reason))
                    if ex.next_offset is None:  # the framing is lost: no later record is found
                        break
                    offset, index = ex.next_offset, index + 1
                    continue
                if data is None:
                    break
                entries.append(self._entry_of(pb.Frame, data, index, offset, first_laser))
                offset += 16 + len(data)
                index += 1
        good = [e for e in entries if not e.error]
        if not good:
            why = entries[0].error if entries else "the file is empty"
            raise SourceError(f"waymo: {self.path}: no readable frame ({why})")
        _fill_unreadable(entries)
        entries.sort(key=lambda e: (e.timestamp_us, e.index))
        self._entries = entries
        return entries

    def _entry_of(self, frame_type, data: bytes, index: int, offset: int,
                  first_laser: int) -> _FrameEntry:
        """The index entry of one record's bytes (an entry with ``error`` if not a Frame)."""
        e = _FrameEntry(index, offset)
        try:
            frame = frame_type.FromString(data)
            e.timestamp_us = int(frame.timestamp_micros)
            pose = np.asarray(frame.pose.transform, dtype=np.float64)
            if pose.shape != (16,) or not np.all(np.isfinite(pose)):
                raise ValueError(f"frame pose has {pose.size} values, expected 16")
            e.pose = pose.reshape(4, 4)
            for c in frame.context.laser_calibrations:
                if c.name == first_laser and len(c.extrinsic.transform) == 16:
                    e.extrinsic = np.asarray(c.extrinsic.transform, dtype=np.float64).reshape(4, 4)
            e.has_map = len(frame.map_features) > 0
            if frame.HasField("map_pose_offset"):
                e.map_offset = (frame.map_pose_offset.x, frame.map_pose_offset.y)
            if not self._camera_sizes:
                self._camera_sizes = {int(c.name): (int(c.height), int(c.width))
                                      for c in frame.context.camera_calibrations}
            for im in frame.images:
                t = int(round(im.pose_timestamp * 1e6)) if im.pose_timestamp > 0 else e.timestamp_us
                e.cameras[int(im.name)] = t
        except Exception as ex:  # noqa: BLE001 - DecodeError and bad fields alike
            return _FrameEntry(index, offset, error=f"not a Waymo Frame ({ex})")
        return e

    # ----- sweeps ----------------------------------------------------------------------------
    def sweeps(self) -> list[LidarSweep]:
        """One sweep per frame, in time order. Unreadable records stay in the list (their time
        estimated from the neighbours) and raise :class:`FrameError` when loaded."""
        out = []
        for e in self._index():
            ext = e.extrinsic if e.extrinsic is not None else np.eye(4)
            out.append(LidarSweep(timestamp_us=int(e.timestamp_us),
                                  points=_PointLoader(self.options, self.path, e),
                                  ego_from_sensor=ext.copy(), global_from_ego=e.pose.copy(),
                                  path=f"{self.path}#record{e.index}",
                                  boxes=FrameBoxLoader(self.path, e.index, e.offset,
                                                       self.options.check_crc)))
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
        key = CAMERA_ALIASES.get(channel.upper(), channel.upper())
        if key not in CAMERA_NAMES:
            raise SourceError(f"waymo: unknown camera {channel!r}; Waymo cameras are "
                              f"{', '.join(CAMERA_NAMES)} (or CAM_FRONT, ...)")
        cam = CAMERA_NAMES[key]
        entries = self._index()
        height, width = self._camera_sizes.get(cam, (0, 0))
        reduce = jpeg_reduction(height, width, min_size)
        return [CameraImage(timestamp_us=e.cameras[cam], channel=key,
                            load=_ImageLoader(self.path, e.index, e.offset, cam,
                                              self.options.check_crc, reduce),
                            path=f"{self.path}#record{e.index}")
                for e in entries if cam in e.cameras]

    # ----- maps ------------------------------------------------------------------------------
    def map_rasterizer(self, grid: GridSpec, layers: tuple[str, ...]
                       ) -> Callable[[np.ndarray], np.ndarray] | None:
        """``global_from_ego -> <np.uint8: n_layers, H, W>`` (0/1), or None without map features.

        The map is rasterized once in the map frame over the scene's trajectory (by
        :class:`~ogmbench.data.sources.map_raster.MapRaster`'s margin rule) at ``grid.resolution``;
        each call resamples it ego-centric (:class:`_MapFrameSampler`).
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
        positions = np.array([e.pose[:2, 3] for e in entries])
        offsets = np.array([e.map_offset for e in entries])
        raster = rasterize_map_features(features, positions + offsets, grid, layers, self.options,
                                        where=self.path)
        return _MapFrameSampler(raster, positions, offsets)

    def _map_features(self, entries: list[_FrameEntry]):
        """Map features of the first record that has any (Waymo: the first frame), or None."""
        with_map = [e for e in entries if e.has_map]
        if not with_map:
            return None
        e = min(with_map, key=lambda x: x.index)
        frame = dataset_pb2().Frame.FromString(read_frame_bytes(self.path, e.index, e.offset,
                                                                  self.options.check_crc))
        return frame.map_features


@dataclass
class _MapFrameSampler:
    """``global_from_ego -> <np.uint8: n_layers, H, W>`` of a map-frame raster: the planar ego
    pose (x, y, yaw; roll and pitch dropped) plus the ``map_pose_offset`` of the frame nearest
    in position (``map = world + offset``)."""

    raster: MapRaster
    positions: np.ndarray    # <np.float64: n, 2> world x, y of the indexed frames
    offsets: np.ndarray      # <np.float64: n, 2> their map_pose_offset

    def __call__(self, global_from_ego: np.ndarray) -> np.ndarray:
        m = np.asarray(global_from_ego, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise ValueError(f"global_from_ego must be a finite 4x4 transform, got {m.shape}")
        k = int(np.argmin(np.hypot(self.positions[:, 0] - m[0, 3],
                                   self.positions[:, 1] - m[1, 3])))
        se2 = se2_from_se3(m)
        return self.raster.sample(se2[:2, :2], se2[:2, 2] + self.offsets[k])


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
            e.timestamp_us = before.timestamp_us + (e.index - before.index) * FRAME_PERIOD_US
        else:
            e.timestamp_us = after.timestamp_us - (after.index - e.index) * FRAME_PERIOD_US
        near = min(good, key=lambda g: abs(g.index - e.index))
        e.pose = near.pose
        e.extrinsic = near.extrinsic
        e.map_offset = near.map_offset


@dataclass
class _PointLoader:
    """Picklable lazy loader of one sweep's points (see :meth:`WaymoSource` module docs)."""

    options: WaymoReadOptions
    path: str
    entry: _FrameEntry

    def __call__(self) -> np.ndarray:
        e = self.entry
        where = f"{self.path}: record {e.index}"
        if e.error:
            raise FrameError(f"{where}: {e.error}")
        data = read_frame_bytes(self.path, e.index, e.offset, self.options.check_crc)
        try:
            frame = dataset_pb2().Frame.FromString(data)
        except Exception as ex:  # noqa: BLE001
            raise FrameError(f"{where} (byte offset {e.offset}): not a Waymo Frame ({ex})"
                             ) from None
        points = frame_points(frame, self.options.lasers, self.options.returns, where)
        check_sweep(points, where, WAYMO_LIMITS)
        return points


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
        where = f"{self.path}: record {self.index}"
        data = read_frame_bytes(self.path, self.index, self.offset, self.check_crc)
        try:
            frame = dataset_pb2().Frame.FromString(data)
        except Exception as ex:  # noqa: BLE001
            raise FrameError(f"{where}: not a Waymo Frame ({ex})") from None
        for im in frame.images:
            if int(im.name) == self.camera:
                return decode_rgb(im.image, self.reduce, f"{where}: camera {im.name}")
        raise FrameError(f"{where}: camera {self.camera} image is missing")
