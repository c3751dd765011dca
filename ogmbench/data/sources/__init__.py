"""Source adapters: raw driving logs to time-ordered sweeps, images and map rasters."""
from ogmbench.data.sources.base import (CameraImage, FrameError, LidarSweep, SceneInfo, SceneReader,
                                        Source, SourceError, hash_split)

__all__ = ["CameraImage", "FrameError", "LidarSweep", "SceneInfo", "SceneReader", "Source",
           "SourceError", "hash_split"]

DATASETS = ("nuscenes", "waymo", "pointclouds", "kitti")


def open_source(dataset: str, dataroot: str, **options) -> Source:
    """The source adapter for ``dataset`` over ``dataroot`` (options as its constructor takes)."""
    if dataset == "nuscenes":
        from ogmbench.data.sources.nuscenes import NuScenesSource

        return NuScenesSource(dataroot, **options)
    if dataset == "waymo":
        from ogmbench.data.sources.waymo import WaymoSource

        return WaymoSource(dataroot, **options)
    if dataset == "pointclouds":
        from ogmbench.data.sources.pointclouds import PointCloudSource

        return PointCloudSource(dataroot, **options)
    if dataset == "kitti":
        from ogmbench.data.sources.kitti import KittiSource

        return KittiSource(dataroot, **options)
    raise SourceError(f"unknown dataset {dataset!r}; known: {', '.join(DATASETS)}")
