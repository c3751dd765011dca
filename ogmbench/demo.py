"""``ogmbench demo``: the whole main job on the built-in simulated data, in one folder.

simulate (nuScenes format) -> build-grids -> evaluate every forecaster that needs no training
(``TRAINING_FREE``: last-frame and cv-warp) and every trained checkpoint found in ``checkpoints`` -> leaderboard CSV and
Markdown -> figures (IS against horizon, prediction strips, a scene GIF). Every step calls the
same library function as its own CLI command.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from ogmbench.build import BuildConfig, build_store
from ogmbench.evaluate import EvalConfig, evaluate_model
from ogmbench.figures import plot_is_vs_horizon, visualize_results, visualize_scene
from ogmbench.leaderboard import write_leaderboard
from ogmbench.sources.nuscenes import NuScenesSource
from ogmbench.store import OgmStore

DEMO_VERSION = "v1.0-mini"
TRAINING_FREE = ("last-frame", "cv-warp")  # 0-parameter forecasters: evaluated without weights


@dataclass(frozen=True)
class DemoConfig:
    """Size of the demo. The defaults finish in a few minutes on 2 cores.

    :param seed: simulator seed; the default puts 2 of the 8 scenes in the test split
        (splits of simulated scenes follow ``hash_split`` of their names).
    :param checkpoints: folder searched for ``<model>.safetensors`` forecaster checkpoints
        (e.g. from ``ogmbench train``); each one found is evaluated too.
    """

    out: str = "ogmbench-demo"
    scenes: int = 8
    seconds: float = 20.0
    seed: int = 10
    workers: int = 2
    samples: int = 10
    max_windows: int | None = None
    checkpoints: str | None = None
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


def find_checkpoints(folder: str | Path | None) -> dict[str, Path]:
    """``{model name: checkpoint}`` for ``<folder>/<model>.safetensors`` files."""
    if folder is None or not Path(folder).is_dir():
        return {}
    return {p.stem: p for p in sorted(Path(folder).glob("*.safetensors"))}


def run_demo(config: DemoConfig = DemoConfig()) -> DemoResult:
    from ogmbench.sim.run import SimConfig, simulate

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    result = DemoResult(out=out, dataroot=out / "nuscenes-sim", store=out / "grids.zarr")
    clock = time.perf_counter()

    simulate(SimConfig(out=str(result.dataroot), format="nuscenes", scenes=config.scenes,
                       seconds=config.seconds, seed=config.seed, workers=config.workers,
                       overwrite=True, version=DEMO_VERSION), progress=config.progress)
    result.seconds["simulate"] = time.perf_counter() - clock

    clock = time.perf_counter()
    build_store(NuScenesSource(str(result.dataroot), DEMO_VERSION), result.store, BuildConfig(),
                workers=config.workers, overwrite=True, progress=config.progress)
    result.seconds["build_grids"] = time.perf_counter() - clock

    clock = time.perf_counter()
    eval_config = EvalConfig(samples=config.samples, max_windows=config.max_windows)
    models: list[tuple[str, Path | None]] = [(name, None) for name in TRAINING_FREE]
    models += sorted(find_checkpoints(config.checkpoints).items())
    results_dir = out / "results"
    for name, checkpoint in models:
        result.results.append(evaluate_model(name, result.store, eval_config, checkpoint=checkpoint,
                                              out=results_dir / f"{name}.json",
                                              progress=config.progress,
                                              command=["ogmbench", "demo"]))
    result.seconds["evaluate"] = time.perf_counter() - clock

    clock = time.perf_counter()
    result.leaderboard_csv, result.leaderboard_md = write_leaderboard(
        result.results, out / "leaderboard.csv")
    figures = out / "figures"
    result.figures.append(plot_is_vs_horizon(result.results, figures / "is_vs_horizon.png"))
    for path in result.results:
        result.figures.append(visualize_results(path, figures / f"{path.stem}_predictions.png"))
    scene = OgmStore.open(result.store).scene_names(split="test")[0]
    result.figures.append(visualize_scene(result.store, scene, figures / f"{scene}.gif"))
    result.figures.append(visualize_scene(result.store, scene, figures / f"{scene}.png"))
    result.seconds["report"] = time.perf_counter() - clock
    return result
