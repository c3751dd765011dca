"""build-grids: every scene of a source to a complete scene group of the store.

Per scene (:func:`build_scene`, run in a worker process or a Ray task):

1. list the LiDAR sweeps (native rate, ~20 Hz for nuScenes) and the 10 Hz frame times
   ``t0 + k * 100 ms``; each frame is emitted right after fusing its nearest sweep;
2. per sweep: read points, :func:`ogmbench.data.occupancy.sweep_measurement` (clean, ground, ray cast)
   and :class:`ogmbench.data.fusion.OccupancyFilter` (warp to the sweep's ego pose, decay, combine);
3. per frame: the fused grid as uint8, the nearest image of each camera channel resized to the
   grid, the map layers around the ego pose, and (sources with boxes) the ground-truth boxes of
   the emitted sweep that reach the grid, with the sweep's returns inside each counted;
4. :meth:`ogmbench.data.store.OgmStore.write_scene` writes the scene whole and marks it complete last.

A sweep that cannot be read is skipped and counted (fatal with ``strict``); a frame whose sweep is
missing is dropped, which leaves a timestamp gap that window datasets do not cross.

Each scene runs under a :class:`~ogmbench.data.stages.StageClock`: its report carries the wall
seconds of every stage (open, read, plausibility, select, ground, ray cast, fusion, camera, map,
boxes, write), which ``build-grids --profile`` prints summed over the run.
"""
from __future__ import annotations

import os
import time
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from ogmbench.compile_time import CompileStats
from ogmbench.config_loader import jsonable as _jsonable
from ogmbench.data.agent_boxes import boxes_in_grid, points_in_boxes_sensor, scene_boxes
from ogmbench.data.fusion import FusionParams, OccupancyFilter
from ogmbench.data.occupancy import OccupancyParams, sweep_measurement
from ogmbench.data.sources.base import AgentBoxes, SceneInfo, Source
from ogmbench.data.stages import StageClock
from ogmbench.data.store import OgmStore, probability_to_uint8
from ogmbench.errors import BuildError, FrameError, StoreError
from ogmbench.grid import GridSpec
from ogmbench.hooks import pause_point

DEFAULT_MAP_LAYERS = ("drivable_area", "ped_crossing", "stop_line")
MAX_FAULT_MESSAGES = 20


@dataclass(frozen=True)
class BuildConfig:
    """Everything that decides the content of a built store (recorded in its attributes)."""

    grid: GridSpec = field(default_factory=GridSpec)
    occupancy: OccupancyParams = field(default_factory=OccupancyParams)
    fusion: FusionParams = field(default_factory=FusionParams)
    frame_interval_us: int = 100_000
    cameras: tuple[str, ...] = ("CAM_FRONT",)
    map_layers: tuple[str, ...] = DEFAULT_MAP_LAYERS
    strict: bool = False

    def to_attrs(self) -> dict:
        """JSON-ready dict of the options (tuples become lists), as they run: without
        ``occupancy.ground_origin_height`` the segmenter takes the sensor's height from each
        sweep's ``ego_from_sensor``, so ``ground.origin_height`` says so (each scene records the
        heights used, ``ground_origin_height_m``) instead of showing a default that never ran."""
        d = asdict(self)
        d.pop("strict")
        if self.occupancy.ground_origin_height is None:
            d["occupancy"]["ground"]["origin_height"] = "ego_from_sensor"
        return _jsonable(d)


@dataclass
class SceneReport:
    """What one scene's build did."""

    name: str
    split: str
    frames: int = 0
    sweeps: int = 0
    seconds: float = 0.0
    skipped: Counter = field(default_factory=Counter)   # reason -> count
    dropped_points: Counter = field(default_factory=Counter)
    faults: list = field(default_factory=list)          # first messages, naming their files
    error: str = ""
    stage_seconds: dict = field(default_factory=dict)   # stage -> wall seconds (ogmbench.data.stages)
    # numba compiles of the process that built the scene, while it did (build_store sets it)
    compiles: CompileStats | None = None

    def fault(self, reason: str, message: str) -> None:
        self.skipped[reason] += 1
        if len(self.faults) < MAX_FAULT_MESSAGES:
            self.faults.append(message)


def frame_schedule(timestamps_us: np.ndarray, interval_us: int) -> np.ndarray:
    """Index of the sweep emitted as each 10 Hz frame.

    Frame k targets ``t0 + k * interval`` (t0 the first sweep) up to the last sweep's time; its sweep
    is the nearest in time (ties to the earlier). Targets that share a sweep (a gap in the
    recording) keep it once. Returns sorted unique <np.int64: T> sweep indices.
    """
    ts = np.asarray(timestamps_us, dtype=np.int64)
    if ts.size == 0:
        return np.zeros(0, dtype=np.int64)
    targets = np.arange(ts[0], ts[-1] + 1, interval_us, dtype=np.int64)
    right = np.clip(np.searchsorted(ts, targets), 0, ts.size - 1)
    left = np.clip(right - 1, 0, ts.size - 1)
    nearest = np.where(np.abs(ts[left] - targets) <= np.abs(ts[right] - targets), left, right)
    return np.unique(nearest)


def _resize_rgb(image: np.ndarray, grid: GridSpec) -> np.ndarray:
    """<np.uint8: 3, H, W> of an <np.uint8: h, w, 3> image, resized by area averaging (a view:
    the caller copies it into the scene's camera array)."""
    import cv2

    small = cv2.resize(image, (grid.width, grid.height), interpolation=cv2.INTER_AREA)
    return small.transpose(2, 0, 1)


def build_scene(source: Source, info: SceneInfo, store_path: str, config: BuildConfig
                ) -> SceneReport:
    """Build one scene into an existing store. Safe to run in another process.

    The report's ``stage_seconds`` says where the scene's wall time went
    (:mod:`ogmbench.data.stages`)."""
    start = time.perf_counter()
    report = SceneReport(info.name, info.split)
    clock = StageClock()
    with clock.active():
        t = _build_scene(source, info, store_path, config, report, clock)
    report.frames = t
    report.seconds = time.perf_counter() - start
    report.stage_seconds = dict(clock.seconds)
    return report


def _build_scene(source: Source, info: SceneInfo, store_path: str, config: BuildConfig,
                 report: SceneReport, clock: StageClock) -> int:
    """:func:`build_scene`'s work, each stage on ``clock``; returns the frames written."""
    grid = config.grid
    with clock.stage("open"):
        reader = source.open_scene(info)
        sweeps = reader.sweeps()
    report.sweeps = len(sweeps)
    emit = set(frame_schedule(np.array([s.timestamp_us for s in sweeps]),
                              config.frame_interval_us).tolist())
    filt = OccupancyFilter(grid, config.fusion)
    ogm, stamps, poses, frame_sweeps, frame_boxes = [], [], [], [], []
    with_boxes = any(s.boxes is not None for s in sweeps)
    heights = set()  # the ground segmenter's origin heights, as they ran
    for i, sweep in enumerate(sweeps):
        try:
            with clock.stage("read"):   # the source's plausibility checks count for their own stage
                points = sweep.load_points()
            # select, ground and ray cast: stages inside sweep_measurement
            state, stats = sweep_measurement(points, sweep.ego_from_sensor, grid, config.occupancy)
            heights.add(round(float(sweep.ego_from_sensor[2, 3]) if config.occupancy.ground_origin_height is None
                              else float(config.occupancy.ground_origin_height), 4))
        except FrameError as exc:  # bad data only: a bug elsewhere keeps its traceback
            message = str(exc) if sweep.path in str(exc) else f"{sweep.path}: {exc}"
            if config.strict:
                raise BuildError(message) from None
            report.fault(f"{getattr(exc, 'reason', 'unreadable')} sweep", message)
            if i in emit:
                report.skipped[f"frame dropped (its sweep {getattr(exc, 'reason', 'unreadable')})"] += 1
            continue
        report.dropped_points["non-finite"] += stats.n_nonfinite
        report.dropped_points["within min_range of the sensor"] += stats.n_close
        report.dropped_points["on the ego body"] += stats.n_ego_body
        with clock.stage("fusion"):
            filt.update(state, sweep.global_from_ego)
            if i in emit:
                ogm.append(probability_to_uint8(filt.probability()))
        if i in emit:
            stamps.append(sweep.timestamp_us)
            poses.append(sweep.global_from_ego)
            frame_sweeps.append(i)
            if with_boxes:
                with clock.stage("boxes"):
                    frame_boxes.append(_sweep_boxes(sweep, points, grid, report, config.strict))
    t = len(ogm)
    need = t * frame_bytes(config)
    available = available_memory()
    if need > available:
        raise BuildError(f"scene {info.name}: {t} frames of {grid.height}x{grid.width} cells "
                         f"need {need / 2**30:.1f} GiB, {available / 2**30:.1f} GiB available; "
                         "use a smaller --grid-size or fewer --cameras/--map-layers")
    with clock.stage("camera"):
        camera = _scene_camera(reader, stamps, config, report)
    with clock.stage("map"):
        maps = _scene_map(reader, poses, config, report)
    with clock.stage("boxes"):
        boxes = scene_boxes(frame_boxes) if with_boxes else None
    with clock.stage("write"):
        store = OgmStore.open(store_path, mode="r+")
        try:
            store.write_scene(
                info.name,
                ogm=np.stack(ogm) if t else np.zeros((0, *grid.shape), np.uint8),
                timestamp_us=np.array(stamps, dtype=np.int64),
                ego_pose=np.stack(poses) if t else np.zeros((0, 4, 4)),
                split=info.split, location=info.location, camera=camera, map=maps,
                boxes=boxes, sweeps=len(sweeps), skipped=dict(report.skipped),
                ground_origin_height_m=sorted(heights))
        except OSError as exc:  # a full disk, a read-only file system: fatal for the whole run
            raise StoreError(f"{store_path}: cannot write scene {info.name}: "
                             f"{exc.strerror or exc} (the scene stays incomplete; complete scenes "
                             "are kept and a rerun resumes)") from None
    pause_point("build-scene-written")   # a test's stop: a scene complete, the lock held
    return t


def _scene_camera(reader, stamps: list[int], config: BuildConfig, report: SceneReport
                  ) -> np.ndarray | None:
    """<np.uint8: T, n_cam, 3, H, W>: for each frame time and camera channel the nearest image,
    resized to the grid (black where a channel has no image or one is unreadable); None
    without cameras."""
    if not config.cameras:
        return None
    grid, t = config.grid, len(stamps)
    camera = np.zeros((t, len(config.cameras), 3, grid.height, grid.width), dtype=np.uint8)
    for c, channel in enumerate(config.cameras):
        images = reader.camera_images(channel, min_size=grid.shape)
        if not images:
            report.skipped[f"no {channel} images (frames left black)"] += t
            continue
        image_ts = np.array([im.timestamp_us for im in images])
        for k, stamp in enumerate(stamps):
            j = int(np.argmin(np.abs(image_ts - stamp)))
            try:
                camera[k, c] = _resize_rgb(images[j].load(), grid)
            except FrameError as exc:
                if config.strict:
                    raise BuildError(str(exc)) from None
                report.fault(f"unreadable {channel} image (frame left black)", str(exc))
    return camera


def _scene_map(reader, poses: list[np.ndarray], config: BuildConfig, report: SceneReport
               ) -> np.ndarray | None:
    """<np.uint8: T, n_layers, H, W>: the map layers around each frame's ego pose (zeros for a
    source without maps); None without map layers."""
    if not config.map_layers:
        return None
    grid, t = config.grid, len(poses)
    rasterize = reader.map_rasterizer(grid, config.map_layers)
    if rasterize is None:
        report.skipped["no map for this source (map left empty)"] += t
        return np.zeros((t, len(config.map_layers), grid.height, grid.width), dtype=np.uint8)
    if not t:
        return np.zeros((0, len(config.map_layers), grid.height, grid.width), dtype=np.uint8)
    return np.stack([rasterize(p) for p in poses])


def _sweep_boxes(sweep, points: np.ndarray, grid: GridSpec, report: SceneReport,
                 strict: bool) -> tuple[AgentBoxes, np.ndarray]:
    """The boxes of an emitted sweep that reach the grid, with the sweep's returns in each.

    Unreadable boxes leave the frame without boxes (counted; fatal with ``strict``)."""
    try:
        boxes = sweep.load_boxes()
    except FrameError as exc:
        message = str(exc) if sweep.path in str(exc) else f"{sweep.path}: {exc}"
        if strict:
            raise BuildError(message) from None
        report.fault("unreadable boxes (frame left without boxes)", message)
        boxes = None
    if boxes is None or not len(boxes):
        return AgentBoxes.empty(), np.zeros(0, np.int32)
    keep = np.flatnonzero(boxes_in_grid(boxes, grid))
    boxes = AgentBoxes(boxes.center[keep], boxes.size[keep], boxes.yaw[keep],
                       boxes.velocity[keep], tuple(boxes.category[i] for i in keep),
                       tuple(boxes.instance[i] for i in keep))
    return boxes, points_in_boxes_sensor(points, sweep.ego_from_sensor, boxes)


def frame_bytes(config: BuildConfig) -> int:
    """Bytes one frame of a scene takes in memory before it is written (ogm, cameras, maps)."""
    cells = config.grid.height * config.grid.width
    return cells * (1 + 3 * len(config.cameras) + len(config.map_layers))


def available_memory() -> int:
    """MemAvailable of /proc/meminfo in bytes (physical memory where that is unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
