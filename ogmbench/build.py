"""build-grids: every scene of a source to a complete scene group of the store.

Per scene (:func:`build_scene`, run in a worker process or a Ray task):

1. list the LiDAR sweeps (native rate, ~20 Hz for nuScenes) and the 10 Hz frame times
   ``t0 + k * 100 ms``; each frame is emitted right after fusing its nearest sweep;
2. per sweep: read points, :func:`ogmbench.occupancy.sweep_measurement` (clean, ground, ray cast)
   and :class:`ogmbench.fusion.OccupancyFilter` (warp to the sweep's ego pose, decay, combine);
3. per frame: the fused grid as uint8, the nearest image of each camera channel resized to the
   grid, the map layers around the ego pose;
4. :meth:`ogmbench.store.OgmStore.write_scene` writes the scene whole and marks it complete last.

A sweep that cannot be read is skipped and counted (fatal with ``strict``); a frame whose sweep is
missing is dropped, which leaves a timestamp gap that window datasets do not cross.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ogmbench.fusion import FusionParams, OccupancyFilter
from ogmbench.grid import GridSpec
from ogmbench.occupancy import OccupancyParams, sweep_measurement
from ogmbench.sources.base import FrameError, SceneInfo, Source, SourceError
from ogmbench.store import OgmStore, probability_to_uint8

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
        """JSON-ready dict of the options (tuples become lists)."""
        d = asdict(self)
        d.pop("strict")
        return _jsonable(d)


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


class BuildError(RuntimeError):
    """A scene could not be built (only raised for per-frame faults under ``strict``)."""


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
    import cv2

    small = cv2.resize(image, (grid.width, grid.height), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(small.transpose(2, 0, 1))


def build_scene(source: Source, info: SceneInfo, store_path: str, config: BuildConfig
                ) -> SceneReport:
    """Build one scene into an existing store. Safe to run in another process."""
    start = time.perf_counter()
    report = SceneReport(info.name, info.split)
    grid = config.grid
    reader = source.open_scene(info)
    sweeps = reader.sweeps()
    report.sweeps = len(sweeps)
    emit = set(frame_schedule(np.array([s.timestamp_us for s in sweeps]),
                              config.frame_interval_us).tolist())
    filt = OccupancyFilter(grid, config.fusion)
    ogm, stamps, poses, frame_sweeps = [], [], [], []
    for i, sweep in enumerate(sweeps):
        try:
            points = sweep.load_points()
            state, stats = sweep_measurement(points, sweep.ego_from_sensor, grid, config.occupancy)
        except (FrameError, ValueError) as exc:
            message = str(exc) if sweep.path in str(exc) else f"{sweep.path}: {exc}"
            if config.strict:
                raise BuildError(message) from None
            report.fault("unreadable sweep", message)
            if i in emit:
                report.skipped["frame dropped (its sweep unreadable)"] += 1
            continue
        report.dropped_points["non-finite"] += stats.n_nonfinite
        report.dropped_points["within min_range of the sensor"] += stats.n_close
        report.dropped_points["on the ego body"] += stats.n_ego_body
        filt.update(state, sweep.global_from_ego)
        if i in emit:
            ogm.append(probability_to_uint8(filt.probability()))
            stamps.append(sweep.timestamp_us)
            poses.append(sweep.global_from_ego)
            frame_sweeps.append(i)
    t = len(ogm)
    camera = None
    if config.cameras:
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
    maps = None
    if config.map_layers:
        rasterize = reader.map_rasterizer(grid, config.map_layers)
        if rasterize is None:
            report.skipped["no map for this source (map left empty)"] += t
            maps = np.zeros((t, len(config.map_layers), grid.height, grid.width), dtype=np.uint8)
        else:
            maps = np.stack([rasterize(p) for p in poses]) if t else np.zeros(
                (0, len(config.map_layers), grid.height, grid.width), dtype=np.uint8)
    store = OgmStore.open(store_path, mode="r+")
    store.write_scene(
        info.name,
        ogm=np.stack(ogm) if t else np.zeros((0, *grid.shape), np.uint8),
        timestamp_us=np.array(stamps, dtype=np.int64),
        ego_pose=np.stack(poses) if t else np.zeros((0, 4, 4)),
        split=info.split, location=info.location, camera=camera, map=maps,
        sweeps=len(sweeps), skipped=dict(report.skipped))
    report.frames = t
    report.seconds = time.perf_counter() - start
    return report


@dataclass
class BuildSummary:
    """A whole run: per-scene reports of built scenes, the scenes skipped as already complete."""

    store: str
    built: list[SceneReport] = field(default_factory=list)
    already_complete: list[str] = field(default_factory=list)
    failed: list[SceneReport] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def frames(self) -> int:
        return sum(r.frames for r in self.built)

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def skipped(self) -> Counter:
        total = Counter()
        for r in self.built:
            total.update(r.skipped)
        return total

    def faults(self) -> list[str]:
        return [m for r in self.built for m in r.faults]

    def dropped_points(self) -> Counter:
        total = Counter()
        for r in self.built:
            total.update(r.dropped_points)
        return total


def prepare_store(source: Source, out: str | Path, config: BuildConfig, overwrite: bool
                  ) -> OgmStore:
    """Create the store (or reopen it for resuming), refusing one built with other options."""
    import shutil

    out = Path(out)
    if overwrite and out.exists():
        shutil.rmtree(out)
    attrs = {"build": config.to_attrs(), "source_config": _jsonable(
        {k: v for k, v in asdict(source).items() if k != "name"}),
        "split_rule": "official nuScenes split where listed, else sha256(name) -> "
                      "train < 0.7 <= val < 0.85 <= test"}
    if (out / "zarr.json").exists():
        store = OgmStore.open(out, mode="r+")
        if store.attrs.get("build") != attrs["build"] or store.attrs.get("source") != source.name:
            from ogmbench.store import StoreError

            raise StoreError(f"{out}: existing store was built with other options or source; "
                             "use --overwrite to rebuild it or choose another --out")
        return store
    return OgmStore.create(out, source=source.name, grid=config.grid, **attrs)


def _run_scene(args):
    source, info, store_path, config = args
    try:
        return build_scene(source, info, store_path, config)
    except BuildError as exc:
        return SceneReport(info.name, info.split, error=str(exc))


def build_store(source: Source, out: str | Path, config: BuildConfig = BuildConfig(), *,
                workers: int = 2, executor: str = "process", address: str | None = None,
                overwrite: bool = False, scenes: list[str] | None = None,
                progress: bool = True) -> BuildSummary:
    """Build (or resume) a store from ``source``.

    :param workers: processes for ``executor="process"`` (1 runs in this process).
    :param executor: "process" (local pool) or "ray" (a Ray cluster at ``address``, or a local
        Ray instance when None).
    :param scenes: only these scene names (default: all).
    """
    from tqdm import tqdm

    start = time.perf_counter()
    store = prepare_store(source, out, config, overwrite)
    infos = source.scenes()
    if scenes is not None:
        wanted = set(scenes)
        unknown = wanted - {i.name for i in infos}
        if unknown:
            raise SourceError(f"--scene: unknown scene(s) {', '.join(sorted(unknown))}")
        infos = [i for i in infos if i.name in wanted]
    summary = BuildSummary(str(out))
    todo = []
    for info in infos:
        if store.is_complete(info.name):
            summary.already_complete.append(info.name)
        else:
            todo.append(info)
    jobs = [(source, info, str(out), config) for info in todo]
    bar = tqdm(total=len(jobs), unit="scene", disable=not progress, dynamic_ncols=True)

    def record(report: SceneReport) -> None:
        (summary.failed if report.error else summary.built).append(report)
        bar.update(1)
        elapsed = time.perf_counter() - start
        bar.set_postfix(frames=summary.frames, fps=f"{summary.frames / max(elapsed, 1e-9):.0f}")

    try:
        if executor == "ray":
            _run_ray(jobs, record, workers, address)
        elif workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                record(_run_scene(job))
        else:
            import multiprocessing as mp

            # spawn, not fork: numba, zarr and the devkit hold threads and caches that forked
            # children must not inherit.
            with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
                for report in pool.imap_unordered(_run_scene, jobs):
                    record(report)
    finally:
        bar.close()
    summary.seconds = time.perf_counter() - start
    return summary


def _run_ray(jobs, record, workers: int, address: str | None) -> None:
    try:
        import ray
    except ImportError:
        raise SourceError("--executor ray needs Ray: pip install -e \".[ray]\"") from None
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(num_cpus=max(workers, 1), include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(_run_scene)
        pending = [remote.remote(job) for job in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            record(ray.get(done[0]))
    finally:
        if started_here:
            ray.shutdown()
