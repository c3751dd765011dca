"""Source adapters: raw driving logs to time-ordered sweeps, images and map rasters."""
from ogmbench.sources.base import (CameraImage, FrameError, LidarSweep, SceneInfo, SceneReader,
                                   Source, SourceError, hash_split)

__all__ = ["CameraImage", "FrameError", "LidarSweep", "SceneInfo", "SceneReader", "Source",
           "SourceError", "hash_split"]
