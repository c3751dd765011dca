"""Waymo ``laser_labels`` as :class:`~ogmbench.data.sources.base.AgentBoxes`.

A Waymo ``Frame`` carries its 3-D labels in the vehicle (ego) frame of that frame: ``box``
(centre, length along ``heading``, width, height), ``metadata.speed_x / speed_y`` (the object's
velocity in the vehicle axes, m/s), ``type`` and ``id`` (stable across the segment). The
Waymo source hands the build one :class:`FrameBoxLoader` per sweep (its ``boxes``); the loader
re-reads its record when the build asks, so boxes cost nothing for frames that are not emitted.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ogmbench.data.sources.base import AgentBoxes, FrameError
from ogmbench.data.sources.waymo.records import read_frame_bytes

#: Waymo ``Label.Type`` names.
LABEL_TYPES = {0: "TYPE_UNKNOWN", 1: "TYPE_VEHICLE", 2: "TYPE_PEDESTRIAN", 3: "TYPE_SIGN",
               4: "TYPE_CYCLIST"}


def frame_boxes(frame) -> AgentBoxes:
    """The ``laser_labels`` of a parsed ``dataset_pb2.Frame``, in its vehicle frame."""
    labels = list(frame.laser_labels)
    n = len(labels)
    center, size = np.zeros((n, 3)), np.zeros((n, 3))
    yaw, velocity = np.zeros(n), np.full((n, 2), np.nan)
    category, instance = [], []
    for i, lab in enumerate(labels):
        b = lab.box
        center[i] = (b.center_x, b.center_y, b.center_z)
        size[i] = (b.length, b.width, b.height)
        yaw[i] = b.heading
        if lab.HasField("metadata"):
            velocity[i] = (lab.metadata.speed_x, lab.metadata.speed_y)
        category.append(LABEL_TYPES.get(int(lab.type), f"TYPE_{int(lab.type)}"))
        instance.append(str(lab.id))
    if not (np.isfinite(center).all() and np.isfinite(size).all() and np.isfinite(yaw).all()):
        raise FrameError("laser_labels hold a non-finite box", reason="implausible")
    return AgentBoxes(center, size, yaw, velocity, tuple(category), tuple(instance))


@dataclass(frozen=True)
class FrameBoxLoader:
    """Picklable loader of one record's boxes: ``FrameBoxLoader(path, index, offset, crc)()``."""

    path: str
    index: int
    offset: int
    check_crc: bool = True

    def __call__(self) -> AgentBoxes:
        from ogmbench.data.sources.waymo.protos import dataset_pb2   # late: the protos are heavy

        data = read_frame_bytes(self.path, self.index, self.offset, self.check_crc)
        where = f"{self.path}: record {self.index}"
        try:
            frame = dataset_pb2().Frame.FromString(data)
        except Exception as ex:  # noqa: BLE001 - DecodeError and bad fields alike
            raise FrameError(f"{where}: not a Waymo Frame ({ex})") from None
        try:
            return frame_boxes(frame)
        except FrameError as exc:
            raise FrameError(f"{where}: {exc}", reason=exc.reason) from None
