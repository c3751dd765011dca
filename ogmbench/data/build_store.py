"""build-grids over a whole source: the store prepared (options recorded, resumed or refused), the
scenes sent to worker processes or Ray tasks (:func:`~ogmbench.data.build.build_scene` each),
the per-scene reports gathered into one :class:`BuildSummary`.

Before any work: the output may not overlap the dataroot, must be a store or absent, and the
frames must fit in memory at the asked number of workers.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ogmbench.compile_time import CompileStats, record_compiles
from ogmbench.config_loader import jsonable as _jsonable
from ogmbench.data.build import (BuildConfig, SceneReport, available_memory, build_scene,
                                 frame_bytes)
from ogmbench.data.sources.base import SceneInfo, Source
from ogmbench.data.stages import StageProfile, stage_profile
from ogmbench.data.store import OgmStore, StoreLock, is_store, remove_store
from ogmbench.errors import BuildError, SourceError, StoreError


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

    def compiles(self) -> list[CompileStats]:
        """The numba compiles of every scene's process while it built the scene (built and
        failed scenes), for :func:`ogmbench.compile_time.total_over_processes`."""
        return [r.compiles for r in (*self.built, *self.failed) if r.compiles is not None]

    def profile(self) -> StageProfile:
        """Where the built scenes' time went, per stage (:mod:`ogmbench.data.stages`), summed
        over the worker processes; ``build-grids --profile`` prints its table."""
        return stage_profile([r.stage_seconds for r in self.built], [r.seconds for r in self.built],
                             self.seconds, frames=self.frames,
                             sweeps=sum(r.sweeps for r in self.built))


# A fused grid keeps a few float64 planes per cell (masses or log odds, the warped copy, ...).
_FILTER_BYTES_PER_CELL = 64


def source_root(source: Source) -> str | None:
    """The dataroot a source reads (``dataroot`` or ``root``), if it has one."""
    root = getattr(source, "dataroot", None) or getattr(source, "root", None)
    if isinstance(root, (list, tuple)):
        return None
    return os.fspath(root) if root else None


def check_out_overlap(out: str | os.PathLike, dataroot: str | None) -> None:
    """Refuse an ``--out`` inside, equal to, or containing the dataroot (path logic only, so it
    runs before anything is created, locked or deleted)."""
    if not dataroot:
        return
    o, d = Path(os.path.realpath(out)), Path(os.path.realpath(dataroot))
    if o == d or o.is_relative_to(d) or d.is_relative_to(o):
        where = "is" if o == d else ("is inside" if o.is_relative_to(d) else "contains")
        raise StoreError(f"--out {out} {where} the dataroot {dataroot}; choose an --out "
                         "outside the raw data")


def check_out_target(out: str | os.PathLike) -> None:
    """Refuse an ``--out`` that is a file or a folder holding anything but a store (checked under
    the writer lock, so a store another build is creating is never mistaken for such a folder)."""
    out = Path(out)
    if out.is_symlink() and not out.exists():
        raise StoreError(f"--out {out}: a dangling symbolic link")
    if out.exists():
        if not out.is_dir():
            raise StoreError(f"--out {out} is an existing file, not a store; choose another --out")
        if not is_store(out) and any(out.iterdir()):
            raise StoreError(f"--out {out} is a folder that is not an ogmbench store (it holds "
                             "other files); nothing was changed, choose another --out")


def check_sizes(config: BuildConfig, workers: int) -> None:
    """Refuse a grid whose per-frame arrays and fusion state cannot fit in memory, before the
    store is created (each worker holds one such grid; a scene's frames are checked again, when
    their number is known, in :func:`build_scene`)."""
    cells = config.grid.height * config.grid.width
    need = max(workers, 1) * (frame_bytes(config) + _FILTER_BYTES_PER_CELL * cells)
    available = available_memory()
    if need > available:
        raise StoreError(f"--grid-size {config.grid.height}: one frame and its fusion state need "
                         f"{need / 2**30:.1f} GiB (x {workers} workers), "
                         f"{available / 2**30:.1f} GiB available; use a smaller --grid-size")


def _flatten(d, prefix: str = "") -> dict:
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def _json_round_trip(value):
    return json.loads(json.dumps(_jsonable(value)))


def recorded_options(source: Source, config: BuildConfig) -> dict:
    """The store attributes that decide its content: checked on every resume."""
    source_config = {k: v for k, v in asdict(source).items() if k != "name"}
    for key in ("dataroot", "root"):
        if isinstance(source_config.get(key), (str, os.PathLike)):
            source_config[key] = os.path.abspath(source_config[key])
    return _json_round_trip({"source": source.name, "build": config.to_attrs(),
                             "source_config": source_config})


def option_differences(store_attrs: dict, wanted: dict) -> list[str]:
    """``key: stored -> wanted`` for every recorded option that differs."""
    have = _flatten({k: store_attrs.get(k) for k in wanted})
    want = _flatten(wanted)
    # Stores built before the record said "ego_from_sensor" show GroundParams' default there; it
    # never ran (the height came from ego_from_sensor then too), so it is no difference.
    key = "build.occupancy.ground.origin_height"
    if want.get(key) == "ego_from_sensor" and isinstance(have.get(key), (int, float)) \
            and have.get("build.occupancy.ground_origin_height") is None:
        have[key] = want[key]
    return [f"{k}: {have.get(k)!r} -> {want.get(k)!r}"
            for k in sorted(set(have) | set(want)) if have.get(k) != want.get(k)]


def prepare_store(source: Source, out: str | Path, config: BuildConfig, overwrite: bool, *,
                  locked: bool = False) -> tuple[OgmStore, bool]:
    """Create the store (or reopen it for resuming), refusing one built with other options.

    Race-free: runs under the store's writer lock (taken here unless the caller holds it,
    ``locked=True``), so two processes never both create, delete or re-attribute one store.
    Only a store (:func:`ogmbench.data.store.is_store`) is ever deleted by ``overwrite``.

    :return: (the store, whether this call created it).
    """
    out = Path(out)
    check_out_overlap(out, source_root(source))
    lock = None if locked else StoreLock(out).acquire()
    try:
        check_out_target(out)
        wanted = recorded_options(source, config)
        if overwrite and is_store(out):
            remove_store(out)
        if is_store(out):
            store = OgmStore.open(out, mode="r+")
            diff = option_differences(store.attrs, wanted)
            if diff:
                raise StoreError(f"{out}: the store was built with other options "
                                 f"(store -> this run: {'; '.join(diff)}); use --overwrite to "
                                 "rebuild it or choose another --out")
            return store, False
        attrs = {"build": wanted["build"], "source_config": wanted["source_config"],
                 "split_rule": "official nuScenes split where listed, else sha256(name) -> "
                               "train < 0.7 <= val < 0.85 <= test"}
        existed = out.exists()
        try:
            return OgmStore.create(out, source=source.name, grid=config.grid, **attrs), True
        except OSError as exc:
            if not existed:  # our own half-made folder: leave nothing behind
                shutil.rmtree(out, ignore_errors=True)
            raise StoreError(f"{out}: cannot create the store: {exc.strerror or exc}") from None
    finally:
        if lock is not None:
            lock.release()


def select_scenes(infos: list[SceneInfo], scenes: list[str] | None
                  ) -> tuple[list[SceneInfo], list[str]]:
    """(the scenes to build, the requested names the source does not have)."""
    if scenes is None:
        return infos, []
    known = {i.name for i in infos}
    unknown = sorted(set(scenes) - known)
    wanted = set(scenes)
    return [i for i in infos if i.name in wanted], unknown


def _run_scene(args):
    source, info, store_path, config = args
    with record_compiles() as compiles:
        try:
            report = build_scene(source, info, store_path, config)
        except BuildError as exc:
            report = SceneReport(info.name, info.split, error=str(exc))
    report.compiles = compiles
    return report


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
    out = Path(out)
    # Everything that can be checked is checked before the store is created or touched.
    check_out_overlap(out, source_root(source))
    check_sizes(config, workers if executor == "process" else 1)
    infos, unknown = select_scenes(source.scenes(), scenes)
    if unknown:
        names = [i.name for i in source.scenes()]
        known = ", ".join(names[:8]) + (f", ... ({len(names)} in all)" if len(names) > 8 else "")
        message = f"--scene: unknown scene(s) {', '.join(unknown)} (this dataroot has: {known})"
        if config.strict or not infos:
            raise SourceError(message)
    summary = BuildSummary(str(out))
    for name in unknown:
        summary.failed.append(SceneReport(name, "", error="not in the dataroot (skipped)"))
    with StoreLock(out):
        check_out_target(out)
        store, created = prepare_store(source, out, config, overwrite, locked=True)
        try:
            _build_scenes(store, source, out, config, infos, summary, workers, executor,
                          address, progress, tqdm, start)
        except BaseException:
            # A fatal error before any scene completed leaves no empty store behind.
            if created and is_store(out) and not OgmStore.open(out).scene_names():
                remove_store(out)
            raise
    summary.seconds = time.perf_counter() - start
    return summary


def _build_scenes(store, source, out, config, infos, summary, workers, executor, address,
                  progress, tqdm, start) -> None:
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


def _run_ray(jobs, record, workers: int, address: str | None) -> None:
    from ogmbench.ray_tasks import ray_results

    for report in ray_results(_run_scene, jobs, address, workers, SourceError):
        record(report)
