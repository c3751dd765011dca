"""``simulate``: the whole simulated dataset, scenes in parallel over a process pool."""
from __future__ import annotations

import json
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass

from ogmbench.data.sim.scene import make_scene
from ogmbench.data.sim.terrain import TERRAINS
from ogmbench.errors import OgmbenchError

FORMATS = ("nuscenes", "waymo")
MARKER = ".ogmbench_sim.json"


class SimulationError(OgmbenchError, ValueError):
    """A bad request (arguments, output directory); the message is one line for the user."""


@dataclass(frozen=True)
class SimConfig:
    """What to simulate.

    :param out: output directory (nuScenes dataroot, or the folder of Waymo segments).
    :param format: "nuscenes" or "waymo". :param scenes: number of scenes. :param seconds:
        length of each scene. :param seed: master seed (scene i uses (seed, i)).
    :param camera_width, camera_height: image size of every camera (nuScenes 1600x900 scaled).
    :param version: nuScenes table folder; the devkit loads any name, "v1.0-mini" is its default.
    :param lasers: Waymo: "top" (the TOP laser) or "all" (TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR).
    :param terrain: "flat" (the ground plane z = 0: what the fixed benchmark store is built from,
        and byte-identical to the simulator before terrain existed) or "varied" (grades, crown,
        curbs, ramps and dips, rough verges, vehicle ground clearance; docs/simulator.md).
    """

    out: str
    format: str = "nuscenes"
    scenes: int = 8
    seconds: float = 20.0
    seed: int = 0
    workers: int = 0
    overwrite: bool = False
    all_cameras: bool = False
    camera_width: int = 800
    camera_height: int = 450
    version: str = "v1.0-mini"
    lasers: str = "top"
    terrain: str = "flat"

    def validate(self) -> None:
        if self.format not in FORMATS:
            raise SimulationError(f"format must be one of {', '.join(FORMATS)}, got {self.format!r}")
        if not isinstance(self.scenes, int) or self.scenes < 1:
            raise SimulationError(f"--scenes must be a positive integer, got {self.scenes!r}")
        if not (self.seconds >= 1.0 and self.seconds <= 600):
            raise SimulationError(f"--seconds must be between 1 and 600, got {self.seconds!r}")
        if self.seed < 0:
            raise SimulationError(f"--seed must be >= 0, got {self.seed!r}")
        if self.workers < 0:
            raise SimulationError(f"--workers must be >= 0 (0 = one per CPU), got {self.workers!r}")
        if self.camera_width < 16 or self.camera_height < 16 or self.camera_width % 2 or self.camera_height % 2:
            raise SimulationError("camera size must be even and at least 16x16")
        if self.terrain not in TERRAINS:
            raise SimulationError(f"--terrain must be one of {', '.join(TERRAINS)}, got {self.terrain!r}")
        if self.lasers not in ("top", "all"):
            raise SimulationError(f"--lasers must be 'top' or 'all', got {self.lasers!r}")
        if not self.version or os.sep in self.version or self.version.startswith("."):
            raise SimulationError(f"--version must be a plain folder name, got {self.version!r}")


def _outputs(cfg: SimConfig) -> list[str]:
    """Top-level entries of ``out`` this simulator writes (and may remove with overwrite)."""
    if cfg.format == "nuscenes":
        return ["samples", "sweeps", "maps", "lidarseg", cfg.version, MARKER]
    return [MARKER] + [f for f in os.listdir(cfg.out) if f.endswith(".tfrecord")]


def prepare_out(cfg: SimConfig) -> None:
    """Create or check the output directory; with ``overwrite`` remove what a previous run wrote."""
    out = cfg.out
    if os.path.exists(out) and not os.path.isdir(out):
        raise SimulationError(f"output path {out} exists and is not a directory")
    if os.path.isdir(out) and os.listdir(out):
        if not cfg.overwrite:
            raise SimulationError(f"output directory {out} is not empty (use --overwrite to replace a previous run)")
        for name in _outputs(cfg):
            p = os.path.join(out, name)
            if os.path.isdir(p):
                shutil.rmtree(p)
            elif os.path.exists(p):
                os.remove(p)
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, MARKER)
        with open(probe, "w") as f:
            f.write("{}")
    except OSError as e:
        raise SimulationError(f"cannot write to output directory {out}: {e.strerror or e}") from None
    if not os.access(out, os.W_OK):
        raise SimulationError(f"cannot write to output directory {out}")


def _scene_job(args):
    cfg, index = args
    # one numba/numpy thread per worker: parallelism is across scenes
    sc = make_scene(cfg.seed, index, cfg.seconds, terrain=cfg.terrain)
    size = (cfg.camera_width, cfg.camera_height)
    if cfg.format == "nuscenes":
        from ogmbench.data.sim import nuscenes_writer
        return nuscenes_writer.write_scene(sc, cfg.out, cfg.version, cfg.seconds, size, cfg.all_cameras)
    from ogmbench.data.sim import waymo_writer
    return waymo_writer.write_scene(sc, cfg.out, cfg.seconds, size, lasers=cfg.lasers)


def _recorded_scene_job(args):
    """:func:`_scene_job` and the numba compiles it took in the process that ran it."""
    from ogmbench.compile_time import record_compiles

    with record_compiles() as compiles:
        result = _scene_job(args)
    return result, compiles


def simulate(cfg: SimConfig, progress: bool = True, compiles: list | None = None) -> dict:
    """Simulate ``cfg.scenes`` scenes into ``cfg.out``; returns a summary dict.

    Deterministic: the same config gives byte-identical files, whatever ``workers`` is.

    :param compiles: when given a list, one :class:`ogmbench.compile_time.CompileStats` per
        scene is appended to it: the numba compiles of the process that simulated the scene (a
        worker's, or this process's with one worker; see
        :func:`ogmbench.compile_time.total_over_processes`).
    """
    cfg.validate()
    prepare_out(cfg)
    from tqdm import tqdm

    jobs = [(cfg, i) for i in range(cfg.scenes)]
    workers = cfg.workers or min(os.cpu_count() or 1, cfg.scenes)
    results = []
    job = _scene_job if compiles is None else _recorded_scene_job
    bar = tqdm(total=cfg.scenes, desc=f"simulate {cfg.format}", unit="scene", disable=not progress)

    def record(r) -> None:
        if compiles is not None:
            r, stats = r
            compiles.append(stats)
        results.append(r)
        bar.update()

    if workers == 1:
        for j in jobs:
            record(job(j))
    else:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for r in ex.map(job, jobs):
                record(r)
    bar.close()
    # what made the files (lasers only for Waymo: nuScenes has the one LIDAR_TOP)
    # (terrain only when varied, so flat output stays byte-identical to the pre-terrain simulator)
    skip = (("out", "workers", "overwrite") + (("lasers",) if cfg.format == "nuscenes" else ())
            + (("terrain",) if cfg.terrain == "flat" else ()))
    # "ogmbench.sim" names the simulator in the written metadata (kept when the package moved,
    # so that the simulated files stay byte-identical)
    meta = {"generator": "ogmbench.sim", "config": {k: v for k, v in asdict(cfg).items() if k not in skip}}
    if cfg.format == "nuscenes":
        from ogmbench.data.sim import nuscenes_writer
        from ogmbench.data.sim.camera import nuscenes_cameras

        channels = ["LIDAR_TOP"] + [c.channel for c in nuscenes_cameras(
            cfg.camera_width, cfg.camera_height, cfg.all_cameras)]
        nuscenes_writer.write_tables(cfg.out, cfg.version, results, channels, meta)
        summary = {**meta, "scenes": [r["_meta"] for r in results]}
    else:
        summary = {**meta, "scenes": results}
    with open(os.path.join(cfg.out, MARKER), "w") as f:
        json.dump(summary, f, indent=1, sort_keys=True)
    return summary
