"""The Waymo proto modules (imported on first use) and the enum values ogmbench reads."""
from __future__ import annotations

from ogmbench.data.sources.base import SourceError

#: Waymo ``LaserName`` values.
LASER_NAMES = {"TOP": 1, "FRONT": 2, "SIDE_LEFT": 3, "SIDE_RIGHT": 4, "REAR": 5}
#: Waymo ``CameraName`` values.
CAMERA_NAMES = {"FRONT": 1, "FRONT_LEFT": 2, "FRONT_RIGHT": 3, "SIDE_LEFT": 4, "SIDE_RIGHT": 5}
#: nuScenes-like channel names accepted by :meth:`WaymoSceneReader.camera_images`.
CAMERA_ALIASES = {"CAM_FRONT": "FRONT", "CAM_FRONT_LEFT": "FRONT_LEFT",
                   "CAM_FRONT_RIGHT": "FRONT_RIGHT", "CAM_SIDE_LEFT": "SIDE_LEFT",
                   "CAM_SIDE_RIGHT": "SIDE_RIGHT"}
#: Map layers this source can rasterize (named like nuScenes' layers).
MAP_LAYERS = ("drivable_area", "ped_crossing", "stop_line")
#: Gap between consecutive frames of a segment (10 Hz).
FRAME_PERIOD_US = 100_000


def dataset_pb2():
    """The ``waymo_open_dataset.dataset_pb2`` module; SourceError if it is not installed."""
    try:
        from waymo_open_dataset import dataset_pb2
    except ImportError as e:  # pragma: no cover - installed with the project's instructions
        raise SourceError("waymo: the Waymo proto modules are missing: "
                          "pip install --no-deps waymo-open-dataset-tf-2-12-0==1.6.7") from e
    return dataset_pb2
