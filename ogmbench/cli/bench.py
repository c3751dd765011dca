"""``ogmbench bench``: measure the kernels on this machine, and build the fixed benchmark stores."""
from __future__ import annotations

import json

import click


@click.group()
def bench() -> None:
    """Benchmarks; every figure is measured in this run."""


@bench.command("kernels")
@click.option("--pairs", default=10_000, show_default=True, type=click.IntRange(min=10),
              help="Grid pairs in the batched image-similarity timing.")
@click.option("--reference-pairs", default=3, show_default=True, type=click.IntRange(min=1),
              help="Pairs timed with the pure-Python reference image similarity.")
@click.option("--cold/--no-cold", default=True, show_default=True,
              help="Also measure numba compile time in a fresh process with an empty cache.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
def kernels(pairs: int, reference_pairs: int, cold: bool, as_json: bool) -> None:
    """Image similarity, ground segmentation, ray casting and fusion timings."""
    from ogmbench.bench import format_report, machine_summary
    from ogmbench.bench.kernels import bench_occupancy, cold_compile_s
    from ogmbench.bench.metrics_bench import bench_image_similarity

    results = {
        "machine": machine_summary(),
        "image_similarity": bench_image_similarity(n_batch=pairs, n_reference=reference_pairs),
        "occupancy": bench_occupancy(),
    }
    if cold:
        results["occupancy"]["compile_cold_s"] = cold_compile_s()
    if as_json:
        click.echo(json.dumps(results, indent=2, default=float))
    else:
        click.echo(format_report("ogmbench bench kernels (measured in this run)", results))


@bench.command("store")
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="Folder for the simulated data, the stores and their fingerprints.")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=1))
@click.option("--only", type=click.Choice(["bench", "unseen"]), default=None,
              help="Build one of the two stores.")
@click.option("--rebuild", is_flag=True,
              help="Rebuild the stores from the simulated data already in --out.")
@click.option("--check", is_flag=True,
              help="Compare with docs/benchmark_store.json; exit 1 on a difference.")
def store(out: str, workers: int, only: str | None, rebuild: bool, check: bool) -> None:
    """The fixed benchmark stores (bench.zarr, unseen.zarr) the shipped checkpoints used."""
    from ogmbench.bench.benchmark_store import build_benchmark_stores

    status = build_benchmark_stores(out, workers, only, rebuild, check, echo=click.echo)
    if status:
        raise SystemExit(status)


@bench.command("latency")
@click.option("--model", required=True, help="Installed forecaster name (see `ogmbench models`).")
@click.option("--store", required=True, type=click.Path(exists=True, file_okay=False),
              help="Store to read the windows from.")
@click.option("--checkpoint", default=None, type=click.Path(exists=True, dir_okay=False),
              help="Weights (default: the shipped ones).")
@click.option("--windows", default=11, show_default=True, type=click.IntRange(min=2),
              help="Windows timed (the first is left out).")
@click.option("--stride", default=25, show_default=True, type=click.IntRange(min=1))
@click.option("--out", required=True, type=click.Path(file_okay=False),
              help="Folder for the results files and latency_<model>.json.")
def latency(model: str, store: str, checkpoint: str | None, windows: int, stride: int,
            out: str) -> None:
    """Prediction latency per window through the evaluator: 15 frames x 1 sample, 30 x 10."""
    import sys

    from ogmbench.bench.latency import measure_latency

    summary = measure_latency(model, store, out, checkpoint, windows, stride,
                              command=["ogmbench", *sys.argv[1:]])
    for key, row in summary.items():
        click.echo(f"{key}: median {row['median_ms']:.1f} ms, p90 {row['p90_ms']:.1f} ms "
                   f"({row['batches_timed']} windows timed)")


@bench.command("evaluation")
@click.option("--windows/--no-windows", default=True, show_default=True,
              help="Window-reading throughput (5+15 windows, batch 16).")
@click.option("--evaluate/--no-evaluate", "evaluate_1000", default=True, show_default=True,
              help="A whole last-frame evaluation of 1,000 windows x 30 frames.")
@click.option("--cv-warp/--no-cv-warp", "cv_warp", default=True, show_default=True,
              help="cv-warp predict latency per 30-frame window on one thread.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
def evaluation(windows: bool, evaluate_1000: bool, cv_warp: bool, as_json: bool) -> None:
    """Window reading, a 1,000-window evaluation and cv-warp latency on 128x128 grids."""
    import os

    from ogmbench.bench import format_report, machine_summary
    from ogmbench.bench.eval_timing import bench_evaluation

    results = {"machine": machine_summary(),
               "load_average_1_5_15": " ".join(f"{x:.2f}" for x in os.getloadavg()),
               **bench_evaluation(windows, evaluate_1000, cv_warp)}
    if as_json:
        click.echo(json.dumps(results, indent=2, default=float))
    else:
        click.echo(format_report("ogmbench bench evaluation (measured in this run)", results))


@bench.command("ground")
@click.option("--dataset", type=click.Choice(["nuscenes", "kitti"]), default="nuscenes", show_default=True,
              help="nuscenes: lidarseg labels; kitti: SemanticKITTI labels (needs --dataroot).")
@click.option("--dataroot", "dataroots", type=click.Path(file_okay=False), multiple=True,
              help="nuScenes dataroot with lidarseg, or KITTI folder holding sequences/ (kitti); repeat "
                   "for several (nuscenes default: simulate now, see --terrain).")
@click.option("--version", default="v1.0-mini", show_default=True, help="nuscenes only.")
@click.option("--sequences", default=None,
              help="kitti: comma-separated sequences, e.g. 00,08 (default: all with labels).")
@click.option("--sensor-height", default=None, type=float,
              help="kitti: the velodyne's height above the ground (m; default 1.73).")
@click.option("--max-sweeps", default=400, show_default=True, type=click.IntRange(min=1),
              help="Labelled sweeps read from each dataroot.")
@click.option("--terrain", type=click.Choice(["flat", "varied", "both"]), default="both", show_default=True,
              help="Without --dataroot: simulate 3 seeds x 1 scene of 2 s on this terrain (both: one "
                   "report each).")
@click.option("--compare", type=click.Choice(["patchworkpp"]), multiple=True,
              help="Also run this method on the same sweeps (patchworkpp: pip install -e '.[patchworkpp]'; "
                   "kitti: run whenever it is installed).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
def ground(dataset: str, dataroots: tuple[str, ...], version: str, sequences: str | None,
           sensor_height: float | None, max_sweeps: int, terrain: str, compare: tuple[str, ...],
           as_json: bool) -> None:
    """Ground segmentation precision/recall per class and range band against lidarseg labels,
    with the time per sweep (and Patchwork++ on the same sweeps with --compare patchworkpp).

    With --dataset kitti: precision, recall and F1 of the ground class per range band against
    SemanticKITTI labels (ground: 40 road, 44 parking, 48 sidewalk, 49 other-ground, 60
    lane-marking, 72 terrain; 0 unlabeled and 1 outlier not scored), and Patchwork++ on the same
    scans when pypatchworkpp is installed."""
    import tempfile

    from ogmbench.cli._user_errors import user_errors
    from ogmbench.bench import machine_summary
    from ogmbench.bench.ground_bench import bench_ground, format_ground_report

    if dataset == "kitti":
        _ground_kitti(dataroots, sequences, sensor_height, max_sweeps, compare, as_json)
        return
    for value, hint in ((sequences, "--sequences"), (sensor_height, "--sensor-height")):
        if value is not None:
            raise click.BadParameter("only with --dataset kitti", param_hint=hint)
    with tempfile.TemporaryDirectory() as tmp, user_errors():
        sets = {"given": list(dataroots)} if dataroots else {}
        if not dataroots:
            from ogmbench.data.sim.run import SimConfig, simulate

            for t in (("flat", "varied") if terrain == "both" else (terrain,)):
                sets[t] = []
                for seed in (1, 2, 3):
                    out = f"{tmp}/{t}{seed}"
                    click.echo(f"simulating 1 scene of 2 s (seed {seed}, terrain {t}) ...", err=True)
                    simulate(SimConfig(out=out, scenes=1, seconds=2.0, seed=seed, workers=1, terrain=t,
                                       camera_width=16, camera_height=16, version=version), progress=False)
                    sets[t].append(out)
        try:
            results = {"machine": machine_summary(),
                       "ground": {k: bench_ground(v, version, max_sweeps, compare=compare) for k, v in sets.items()}}
        except ValueError as exc:
            raise click.ClickException(str(exc).splitlines()[0]) from None
    if as_json:
        click.echo(json.dumps(results, indent=2))
    else:
        click.echo("ogmbench bench ground (measured in this run)")
        click.echo(f"machine: {results['machine']}")
        for k, r in results["ground"].items():
            click.echo(f"\n[{k}] " + format_ground_report(r))


def _ground_kitti(dataroots, sequences, sensor_height, max_sweeps, compare, as_json) -> None:
    from ogmbench.cli._user_errors import first_line, user_errors
    from ogmbench.bench import machine_summary
    from ogmbench.bench.ground_bench import bench_ground_kitti, format_ground_report_kitti

    if not dataroots:
        raise click.UsageError("--dataset kitti needs --dataroot (the folder holding sequences/)")
    with user_errors():
        try:
            result = bench_ground_kitti(list(dataroots), sequences=sequences, max_sweeps=max_sweeps,
                                        compare=compare or None, sensor_height=sensor_height)
        except ValueError as exc:
            raise click.ClickException(first_line(exc)) from None
    results = {"machine": machine_summary(), "ground": {"kitti": result}}
    if as_json:
        click.echo(json.dumps(results, indent=2))
    else:
        click.echo("ogmbench bench ground --dataset kitti (measured in this run)")
        click.echo(f"machine: {results['machine']}")
        click.echo("\n[kitti] " + format_ground_report_kitti(result))
