"""``ogmbench demo``: the whole main job on the built-in simulated data, in one folder.

simulate (nuScenes format) -> build-grids -> evaluate every installed forecaster (training-free
ones as they are, learned ones from their shipped checkpoint or one found in ``checkpoints``;
see :func:`demo_models`) -> leaderboard CSV and Markdown -> figures (IS against horizon, prediction strips, a scene GIF). Every step calls the
same library function as its own CLI command.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from ogmbench.compile_time import CompileStats, record_compiles, total_over_processes
from ogmbench.data.build import BuildConfig

from ogmbench.data.build_store import build_store
from ogmbench.data.sources.nuscenes import NuScenesSource
from ogmbench.data.store import OgmStore
from ogmbench.evaluation.evaluate import EvalConfig, evaluate_model, load_results
from ogmbench.evaluation.figures import (plot_is_vs_horizon, plot_motion_fields, visualize_results,
                                         visualize_scene)
from ogmbench.evaluation.leaderboard import write_leaderboard
from ogmbench.models.registry import (available_forecasters, create_forecaster, is_learned,
                                      shipped_checkpoint)

DEMO_VERSION = "v1.0-mini"


@dataclass(frozen=True)
class DemoConfig:
    """Size of the demo. The defaults finish in a few minutes on 2 cores.

    :param seed: simulator seed; the default puts 2 of the 8 scenes in the test split
        (splits of simulated scenes follow ``hash_split`` of their names).
    :param checkpoints: folder searched for ``<model>.safetensors`` forecaster checkpoints
        (e.g. from ``ogmbench train``); they replace the shipped checkpoints.
    :param learned_stride: window stride of every model when one with parameters is scored
        (their evaluation is the costly part); with training-free models only, every window.
    """

    out: str = "ogmbench-demo"
    scenes: int = 8
    seconds: float = 15.0   # 8 x 15 s simulates in about a minute on 2 cores (docs/simulator.md)
    seed: int = 10
    workers: int = 2
    samples: int = 10
    max_windows: int | None = None
    checkpoints: str | None = None
    learned_stride: int = 5
    progress: bool = True


@dataclass
class DemoResult:
    out: Path
    dataroot: Path
    store: Path
    results: list[Path] = field(default_factory=list)
    leaderboard_csv: Path | None = None
    leaderboard_md: Path | None = None
    figures: list[Path] = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    # stage -> numba compiles of the stage, summed over this process and its workers
    compiles: dict = field(default_factory=dict)
    compile_processes: int = 0      # processes that compiled anything, this one included
    notes: list[str] = field(default_factory=list)

    def compile_line(self, wall_seconds: float | None = None) -> str:
        """The one line saying how much of the run was one-time numba compilation.

        The seconds are wall seconds spent inside numba's compiler (cache misses only,
        :mod:`ogmbench.compile_time`), per stage. Where workers compiled too, they are summed
        over the processes, which compile side by side: the sum is then no share of the wall
        time (``wall_seconds``, default the sum of the stages), and the line says so.
        """
        wall = sum(self.seconds.values()) if wall_seconds is None else wall_seconds
        head = "one-time compilation (numba, cached for later runs): "
        specialisations = sum(c.specialisations for c in self.compiles.values())
        if not specialisations:
            return head + f"0 s of the {wall:.0f} s (every kernel came from the numba cache)"
        total = sum(c.seconds for c in self.compiles.values())
        detail = ", ".join(f"{k} {_seconds(c.seconds)} s" for k, c in self.compiles.items()
                           if c.specialisations)
        detail += f"; {specialisations} specialisations compiled"
        if self.compile_processes <= 1:
            return head + f"{_seconds(total)} s of the {wall:.0f} s ({detail})"
        return head + (f"{_seconds(total)} s summed over {self.compile_processes} processes that "
                       f"compile side by side, so no share of the {wall:.0f} s wall time "
                       f"({detail})")


def _seconds(s: float) -> str:
    """Seconds to print: one decimal below 10 s (a warm run's few small compiles), else none."""
    return f"{s:.1f}" if s < 10 else f"{s:.0f}"


def find_checkpoints(folder: str | Path | None) -> dict[str, Path]:
    """``{model name: checkpoint}`` for ``<folder>/<model>.safetensors`` files."""
    if folder is None or not Path(folder).is_dir():
        return {}
    return {p.stem: p for p in sorted(Path(folder).glob("*.safetensors"))}


def demo_models(config: DemoConfig, result: "DemoResult") -> list[tuple[str, Path | None, int]]:
    """(model, checkpoint, window stride) for every installed forecaster the demo can score.

    Weights come from ``config.checkpoints/<model>.safetensors`` if there, else from the
    checkpoint shipped with the model; a learned model with neither is skipped with a note
    (it is never scored on random weights). When a learned model is scored, every model is
    scored on every ``config.learned_stride``-th window (the same windows, so the rows compare)
    to keep the demo short; with training-free models only, on every window.
    """
    given = find_checkpoints(config.checkpoints)
    chosen = []
    # last-frame first: the reference row every other row is read against
    for name in sorted(available_forecasters(), key=lambda n: (n != "last-frame", n)):
        if name in given:
            checkpoint = given[name]
        else:
            shipped = shipped_checkpoint(name)
            checkpoint = shipped.path if shipped is not None else None
        learned = is_learned(create_forecaster(name))
        if learned and checkpoint is None:
            result.notes.append(f"{name}: skipped (no shipped checkpoint; pass --checkpoints)")
            continue
        chosen.append((name, checkpoint, learned))
    stride = config.learned_stride if any(learned for *_, learned in chosen) else 1
    if stride > 1:
        result.notes.append(f"every model scored on every {stride}th test window (stride "
                            f"{stride}) to keep the demo short")
    return [(name, checkpoint, stride) for name, checkpoint, _ in chosen]


@contextmanager
def _stage(result: DemoResult, name: str, processes: set[str]) -> Iterator[list[CompileStats]]:
    """Time stage ``name`` and record its numba compiles: this process's, plus those its
    workers report into the yielded list (``result.seconds``, ``result.compiles``)."""
    clock = time.perf_counter()
    workers: list[CompileStats] = []
    with record_compiles() as parent:
        yield workers
    result.seconds[name] = time.perf_counter() - clock
    result.compiles[name], _ = total_over_processes(parent, workers)
    processes.update(c.process for c in (parent, *workers) if c.specialisations)
    result.compile_processes = len(processes)


def run_demo(config: DemoConfig = DemoConfig()) -> DemoResult:
    from ogmbench.data.sim.run import SimConfig, simulate

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    result = DemoResult(out=out, dataroot=out / "nuscenes-sim", store=out / "grids.zarr")
    processes: set[str] = set()   # the processes that compiled anything

    with _stage(result, "simulate", processes) as workers:
        simulate(SimConfig(out=str(result.dataroot), format="nuscenes", scenes=config.scenes,
                           seconds=config.seconds, seed=config.seed, workers=config.workers,
                           overwrite=True, version=DEMO_VERSION), progress=config.progress,
                 compiles=workers)

    with _stage(result, "build_grids", processes) as workers:
        summary = build_store(NuScenesSource(str(result.dataroot), DEMO_VERSION), result.store,
                              BuildConfig(), workers=config.workers, overwrite=True,
                              progress=config.progress)
        workers.extend(summary.compiles())

    results_dir = out / "results"
    with _stage(result, "evaluate", processes):
        for name, checkpoint, stride in demo_models(config, result):
            eval_config = EvalConfig(samples=config.samples, max_windows=config.max_windows,
                                     stride=stride)
            result.results.append(evaluate_model(name, result.store, eval_config,
                                                  checkpoint=checkpoint,
                                                  out=results_dir / f"{name}.json",
                                                  progress=config.progress,
                                                  command=["ogmbench", "demo"]))

    with _stage(result, "report", processes):
        result.leaderboard_csv, result.leaderboard_md = write_leaderboard(
            result.results, out / "leaderboard.csv")
        figures = out / "figures"
        result.figures.append(plot_is_vs_horizon(result.results, figures / "is_vs_horizon.png"))
        for path in result.results:
            result.figures.append(visualize_results(path, figures / f"{path.stem}_predictions.png"))
        with_fields = [p for p in result.results if load_results(p).motion is not None]
        if with_fields:
            result.figures.append(plot_motion_fields(with_fields, figures / "motion_fields.png"))
        scene = OgmStore.open(result.store).scene_names(split="test")[0]
        result.figures.append(visualize_scene(result.store, scene, figures / f"{scene}.gif"))
        result.figures.append(visualize_scene(result.store, scene, figures / f"{scene}.png"))
    return result
