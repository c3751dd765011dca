"""``ogmbench bench``: measure the kernels on this machine."""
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
