"""``ogmbench evaluate``: one forecaster on one store's split -> results JSON."""
from __future__ import annotations

import sys
from pathlib import Path

import click

from cli._user_errors import user_errors


@click.command("evaluate")
@click.option("--model", "model_name", required=True,
              help="Installed forecaster name (see `ogmbench models`).")
@click.option("--store", required=True, type=click.Path(path_type=Path),
              help="Zarr store built by build-grids.")
@click.option("--split", default="test", show_default=True, help="Scene split to evaluate on.")
@click.option("--checkpoint", type=click.Path(path_type=Path), default=None,
              help="Weights (.safetensors or .pt) written by ogmbench.forecaster.save_checkpoint.")
@click.option("--samples", "-k", type=click.IntRange(min=1), default=10, show_default=True,
              help="Samples K from a stochastic model (best-of-K); deterministic models use 1.")
@click.option("--batch-size", type=click.IntRange(min=1), default=16, show_default=True)
@click.option("--max-windows", type=click.IntRange(min=1), default=None,
              help="Evaluate only the first N windows (deterministic order).")
@click.option("--stride", type=click.IntRange(min=1), default=1, show_default=True,
              help="Frames between window starts.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--device", default="cpu", show_default=True)
@click.option("--label", default=None, help="Row name in the leaderboard (default: model name).")
@click.option("--out", type=click.Path(path_type=Path), default=Path("results.json"),
              show_default=True, help="Results JSON to write.")
@click.option("--no-progress", is_flag=True, help="Hide the progress bar.")
def evaluate(model_name, store, split, checkpoint, samples, batch_size, max_windows, stride,
             seed, device, label, out, no_progress):
    """Evaluate MODEL on STORE with the common protocol (5 past, 30 future frames)."""
    from ogmbench.evaluate import EvalConfig, evaluate_model, read_results

    if device.startswith("cuda"):
        import torch
        if not torch.cuda.is_available():
            raise click.UsageError(f"--device {device}: this torch has no CUDA device")
    config = EvalConfig(split=split, samples=samples, batch_size=batch_size,
                        max_windows=max_windows, stride=stride, seed=seed, device=device,
                        label=label)
    with user_errors():
        path = evaluate_model(model_name, store, config, checkpoint=checkpoint, out=out,
                              progress=not no_progress, command=sys.argv)
        run = read_results(path)
    m, t = run["metrics"]["best_of_k"], run["timing"]
    n, f = run["windows"]["count"], run["protocol"]["future"]
    parts = [f"{key} {m[key]['mean']:.3f}" for key in m if key.startswith("IS_") and "->" in key]
    acc = m["Acc"]["mean"]
    parts.append(f"Acc {acc:.3f}" if acc is not None else "Acc n/a")
    k = run["protocol"]["K"]
    click.echo(f"{run['label']}: " + ", ".join(parts) + f" over {n} windows (K={k})")
    click.echo(f"evaluated {n} windows x {f} frames in {t['total_s']:.1f} s "
               f"({t['windows_per_s']:.1f} windows/s; predict {t['predict_s']:.1f} s, "
               f"metrics {t['metric_s']:.1f} s)")
    click.echo(f"results: {path}")
