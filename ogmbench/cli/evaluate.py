"""``ogmbench evaluate``: one forecaster on one store's split -> results JSON."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import click

from ogmbench.cli._user_errors import user_errors


@click.command("evaluate")
@click.option("--model", "model_name", required=True,
              help="Installed forecaster name (see `ogmbench models`).")
@click.option("--store", required=True, type=click.Path(path_type=Path),
              help="Zarr store built by build-grids.")
@click.option("--split", default="test", show_default=True, help="Scene split to evaluate on.")
@click.option("--checkpoint", type=click.Path(path_type=Path), default=None,
              help="Weights (.safetensors or .pt) written by ogmbench.models.registry.save_checkpoint "
                   "(default: the checkpoint shipped with the model, see `ogmbench models`).")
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
@click.option("--protocol", "protocol_name", default=None,
              type=click.Choice(["paper", "compensated"]),
              help="Which protocol's checkpoint to score (default: the model's shipped default, "
                   "see `ogmbench models`); for a model without weights, the protocol applied "
                   "to it. See docs/evaluation.md, 'Protocols'.")
@click.option("--model-option", "model_options", multiple=True, metavar="KEY=VALUE",
              help="Constructor keyword of the model, repeatable (e.g. motion=damped for "
                   "cv-warp); recorded in the results.")
@click.option("--out", type=click.Path(path_type=Path), default=Path("results.json"),
              show_default=True, help="Results JSON to write.")
@click.option("--no-progress", is_flag=True, help="Hide the progress bar.")
@click.option("--no-agent-metrics", is_flag=True,
              help="Skip the agent metrics (they need a store with ground-truth boxes).")
@click.option("--wait", is_flag=True,
              help="If build-grids is writing the store, wait for it to finish (default: fail "
                   "at once, naming the build's PID).")
@click.option("--shard", default=None, metavar="I/N",
              help="Score only shard I of N (whole scenes; merge the N files with `ogmbench "
                   "merge`). 'auto': I and N from torchrun's RANK and WORLD_SIZE.")
@click.option("--shards", type=click.IntRange(min=1), default=None,
              help="Score all N shards (see --executor) and merge them into --out.")
@click.option("--executor", type=click.Choice(["process", "ray"]), default="process",
              show_default=True, help="With --shards: one after another here, or as Ray tasks.")
@click.option("--address", default=None,
              help="With --executor ray: the cluster's address (default: a local Ray).")
def evaluate(model_name, store, split, checkpoint, samples, batch_size, max_windows, stride,
             seed, device, label, protocol_name, model_options, out, no_progress,
             no_agent_metrics, wait, shard, shards, executor, address):
    """Evaluate MODEL on STORE with the common protocol (5 past, 30 future frames)."""
    from ogmbench.data.store import StoreLock

    if not wait:  # a build writing the store: say so before the seconds of importing torch
        with user_errors():
            StoreLock(store, shared=True).acquire().release()
    from ogmbench.evaluation.evaluate import EvalConfig, evaluate_model, load_results
    from ogmbench.models.registry import resolve_checkpoint

    import torch
    try:
        torch.device(device)
    except (RuntimeError, ValueError):
        raise click.UsageError(f"--device {device!r} is not a torch device (cpu, cuda, cuda:1, ...)") \
            from None
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise click.UsageError(f"--device {device}: this torch has no CUDA device")
    model_config = parse_model_options(model_options)
    if protocol_name is not None:
        from ogmbench.evaluation.evaluate import choose_protocol
        with user_errors():
            checkpoint, model_config = choose_protocol(model_name, protocol_name, checkpoint,
                                                       model_config)
    shard_of = _shard_option(shard, shards, max_windows)
    if shard == "auto":   # every rank gets the same --out: each writes its own shard file
        from ogmbench.evaluation.shards import shard_paths
        out = shard_paths(out, shard_of[1])[shard_of[0] - 1]
        if device == "cpu" and torch.cuda.is_available():
            device = f"cuda:{os.environ.get('LOCAL_RANK', '0')}"   # one shard per GPU
    config = EvalConfig(split=split, samples=samples, batch_size=batch_size,
                        max_windows=max_windows, stride=stride, seed=seed, device=device,
                        label=label, agent_metrics=not no_agent_metrics, shard=shard_of)
    if shards is not None:
        from ogmbench.evaluation.shards import evaluate_sharded, shard_paths
        with user_errors():
            path = evaluate_sharded(model_name, store, config, shards, out=out,
                                    checkpoint=checkpoint, model_config=model_config,
                                    executor=executor, address=address, command=sys.argv,
                                    wait=wait)
        click.echo(f"merged {shards} shards ({', '.join(p.name for p in shard_paths(out, shards))})")
        _summary(load_results(path), path, store)
        return
    with user_errors():
        if checkpoint is None:
            _, shipped = resolve_checkpoint(model_name, None)  # its file's sha256 checked = manifest's
            if shipped is not None:
                click.echo(f"{model_name}: shipped checkpoint {shipped.path.name} "
                           f"(sha256 {shipped.sha256[:12]} as loaded, {shipped.record.get('steps', '?')} "
                           f"training steps; pass --checkpoint to use other weights)")
        path = evaluate_model(model_name, store, config, checkpoint=checkpoint, out=out,
                              model_config=model_config, progress=not no_progress,
                              command=sys.argv, wait=wait)
        run = load_results(path)
    _summary(run, path, store)


def _shard_option(shard: str | None, shards: int | None, max_windows: int | None):
    """(i, n) of ``--shard`` ("I/N" or "auto"), checked against the other options."""
    from ogmbench.evaluation.shards import MergeError, parse_shard

    if shard is not None and shards is not None:
        raise click.UsageError("--shard scores one shard, --shards all of them: give one")
    if (shard is not None or shards is not None) and max_windows is not None:
        raise click.UsageError("--max-windows cannot be combined with --shard/--shards (a "
                               "shard scores whole scenes)")
    if shard is None:
        return None
    if shard == "auto":
        if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
            raise click.UsageError("--shard auto needs RANK and WORLD_SIZE (run under torchrun)")
        return int(os.environ["RANK"]) + 1, int(os.environ["WORLD_SIZE"])
    try:
        return parse_shard(shard)
    except MergeError as exc:
        raise click.UsageError(str(exc)) from None


def _summary(run, path, store) -> None:
    m, t = run.metrics.best_of_k, run.timing
    n, f = run.windows.count, run.protocol.future
    parts = [f"{key} {stat.mean:.3f} ± {stat.se:.3f}" if stat.se is not None
             else f"{key} {stat.mean:.3f}" for key, stat in m.IS.items()]
    parts.append(f"Acc {m.Acc.mean:.3f}" if m.Acc.mean is not None else "Acc n/a")
    click.echo(f"{run.label}: " + ", ".join(parts) + f" over {n} windows of "
               f"{run.windows.scenes} scenes (K={run.protocol.K}; ± scene-bootstrap SE)")
    if m.agents is not None:
        mar = m.agents.horizons["moving_recall"]
        click.echo("moving-agent recall: " + ", ".join(
            f"{v.mean:.3f} ({key})" if v.mean is not None else f"n/a ({key})"
            for key, v in mar.items()) + f" over {m.agents.scored['moving']} moving agent-frames")
    else:
        click.echo("agent metrics: none (the store has no ground-truth boxes, or "
                   "--no-agent-metrics)")
    missing = m.missing_class_rate["occupied"]
    click.echo("predicted frames without an occupied cell: "
               + ", ".join(f"{100 * v:.1f} % ({key})" for key, v in missing.items()))
    click.echo(f"evaluated {n} windows x {f} frames in {t.total_s:.1f} s "
               f"({t.windows_per_s:.1f} windows/s; predict {t.predict_s:.1f} s, "
               f"metrics {t.metric_s:.1f} s)")
    click.echo(f"results: {path}")
    _note_unchecked(store, run.store.scenes)


def _note_unchecked(store, scenes: list[str]) -> None:
    """One line when scored scenes were built before chunk checksums existed."""
    from ogmbench.data.store import OgmStore

    opened = OgmStore.open(store)
    unchecked = sum(not opened.scene(name).has_checksums for name in scenes)
    if unchecked:
        click.echo(f"note: {unchecked} of the {len(scenes)} scenes were built before chunk "
                   "checksums: a flipped bit in them is not detected (rebuild the store to add "
                   "them)")


def parse_model_options(options: tuple[str, ...]) -> dict:
    """``KEY=VALUE`` pairs; a VALUE that parses as JSON (numbers, true, null) is taken as such."""
    parsed = {}
    for option in options:
        key, sep, value = option.partition("=")
        if not sep or not key.strip():
            raise click.BadParameter(f"{option!r} is not KEY=VALUE", param_hint="--model-option")
        try:
            parsed[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            parsed[key.strip()] = value
    return parsed
