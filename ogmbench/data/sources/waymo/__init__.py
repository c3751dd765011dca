"""Waymo Open Dataset (perception v1) segments as an ogmbench source, without TensorFlow.

One ``*.tfrecord`` segment file is one scene; each record is a ``dataset_pb2.Frame`` (10 Hz) and
gives one :class:`~ogmbench.data.sources.base.LidarSweep`. Records are read with the project's one
TFRecord reader (:func:`ogmbench.data.formats.tfrecord.read_record_at`: every length and data CRC is
checked) and the range images are turned into points by our own geometry (:mod:`.range_image`).

The pipeline wants points in the SENSOR frame with ``ego_from_sensor``, so the corrected
vehicle-frame points are taken back with ``inv(E)`` of the TOP laser: ``LidarSweep.points`` are
TOP-laser-frame points, ``ego_from_sensor`` is the TOP extrinsic, ``global_from_ego`` the frame
pose and ``timestamp_us`` the frame's ``timestamp_micros``. With ``lasers=("TOP", "FRONT", ...)``
the returns of the other lasers are expressed in the same TOP-laser frame, so the pipeline
ray-casts all of them from the TOP laser's position (an approximation for the short-range side
lasers, see docs/sources.md).

Maps come from the ``map_features`` of the first frame (lanes, road edges, crosswalks, stop
signs, driveways) in the map frame, which is the world frame shifted by each frame's
``map_pose_offset`` (``map = world + offset``). They are rasterized once per scene into a
:class:`~ogmbench.data.sources.map_raster.MapRaster` (:mod:`.maps`) and resampled per frame with a
nearest-neighbour SE(2) lookup.

Modules: :mod:`.protos` (proto import, enum values), :mod:`.source` (segment files, scene names,
options), :mod:`.reader` (one segment: index, lazy loaders, map sampler), :mod:`.range_image`
(range images to points), :mod:`.maps` (map features to layers).

API::

    src = WaymoSource("/data/waymo/validation")
    for info in src.scenes():
        reader = src.open_scene(info)
        for sweep in reader.sweeps():
            points = sweep.load_points()          # <np.float32: 6, n>, FrameError if unreadable
        front = reader.camera_images("CAM_FRONT")  # or "FRONT"
        raster = reader.map_rasterizer(GridSpec(), ("drivable_area", "ped_crossing", "stop_line"))
"""
from ogmbench.data.sources.waymo.maps import drivable_area_polygons
from ogmbench.data.sources.waymo.protos import CAMERA_NAMES, LASER_NAMES, MAP_LAYERS
from ogmbench.data.sources.waymo.range_image import (WAYMO_LIMITS, column_azimuths, frame_points,
                                                     range_image_to_points, row_inclinations)
from ogmbench.data.sources.waymo.reader import WaymoSceneReader
from ogmbench.data.sources.waymo.source import WaymoSource, scene_name_from_path

__all__ = ["WaymoSource", "WaymoSceneReader", "LASER_NAMES", "CAMERA_NAMES", "MAP_LAYERS",
           "range_image_to_points", "row_inclinations", "column_azimuths", "frame_points",
           "drivable_area_polygons", "scene_name_from_path", "WAYMO_LIMITS"]
