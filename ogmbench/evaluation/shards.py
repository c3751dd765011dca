"""Sharded evaluation: a split scored as n shards of whole scenes, merged exactly.

``ogmbench evaluate ... --shard i/n`` scores the i-th of n contiguous blocks of the split's
scenes (in the evaluator's scene order), so windows never straddle shards and the scene-level
bootstrap still sees whole scenes. A shard's results file is a valid results file of its own
scenes, and carries in ``shard`` what a merge needs: its index and count, the split's scene
list, and the scored per-window arrays (IS per frame, per-class parts, missing classes, Acc,
agent counts, per-sample scores) and motion-field errors per cell, exactly (float64 / float32
bytes, base64).

:func:`merge_shards` concatenates them in shard order, which is the single-process order, and
recomputes every figure with the evaluator's own functions, so means, per-frame curves, agent
metrics, missing-class rates and the scene-bootstrap standard errors (same seed) equal those of
one process; only timings and latencies differ. It refuses shards of other models, checkpoints,
stores, protocols or window lists, a shard given twice, and a missing shard, with one line.

:func:`evaluate_sharded` runs all n shards, in this process or as Ray tasks (``executor="ray"``,
as build-grids does), and merges them.
"""
from __future__ import annotations

import base64
import datetime as _dt
from dataclasses import replace
from pathlib import Path

import numpy as np

from ogmbench.errors import OgmbenchError

ARRAYS = ("is_best", "is_mean", "parts_best", "parts_mean", "missing_best", "missing_mean",
          "acc_best", "acc_mean", "agents_best", "agents_mean", "sample_scores")


class MergeError(OgmbenchError, ValueError):
    """Shards that cannot be merged into one run."""


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> (i, n), 1 <= i <= n."""
    try:
        i, n = (int(part) for part in text.split("/"))
    except ValueError:
        raise MergeError(f"--shard {text!r}: expected I/N, e.g. 2/3") from None
    if not 1 <= i <= n:
        raise MergeError(f"--shard {text!r}: needs 1 <= I <= N")
    return i, n


def shard_scenes(store, split: str | None, index: int, count: int) -> list[str]:
    """The scenes of shard ``index`` of ``count`` (1-based): the split's complete scenes in the
    evaluator's order, scene k of S going to shard ``k * count // S + 1``.

    :raises MergeError: a shard with no scene (more shards than scenes).
    """
    names = store.scene_names(split)
    chosen = [name for k, name in enumerate(names) if k * count // max(len(names), 1) + 1 == index]
    if not chosen:
        raise MergeError(f"{store.path}: shard {index}/{count} of split {split!r} has no scene "
                         f"(the split has {len(names)}); use at most {len(names)} shards")
    return chosen


def _encode(array: np.ndarray) -> dict:
    a = np.ascontiguousarray(array)
    return {"dtype": str(a.dtype), "shape": list(a.shape),
            "data": base64.b64encode(a.tobytes()).decode("ascii")}


def _decode(record: dict, where: str) -> np.ndarray:
    try:
        raw = base64.b64decode(record["data"], validate=True)
        return np.frombuffer(raw, dtype=np.dtype(record["dtype"])).reshape(record["shape"]).copy()
    except (KeyError, TypeError, ValueError) as exc:
        raise MergeError(f"{where}: a damaged shard array ({type(exc).__name__})") from None


def shard_record(store, config, scored) -> dict:
    """The ``shard`` block of a shard's results (see the module docstring)."""
    g = scored.gathered
    arrays = {}
    for name in ARRAYS:
        values = getattr(g, name)
        if not values:
            continue
        # the evaluator's own dtypes, so a merge computes on the very same numbers
        arrays[name] = _encode(np.stack(values) if np.ndim(values[0]) else np.asarray(values))
    motion = None
    if scored.motion is not None:
        motion = {side: {group: _encode(np.concatenate(parts[group]) if parts[group]
                                        else np.zeros(0, np.float32))
                         for group in parts}
                  for side, parts in (("model", scored.motion.model),
                                      ("zero_motion", scored.motion.zero))}
    index, count = config.shard
    return {"index": index, "count": count, "split_scenes": store.scene_names(config.split),
            "best_sample": list(g.best_sample), "arrays": arrays, "motion_cells": motion,
            "latencies_ms": list(scored.latencies_ms), "predict_s": scored.predict_s,
            "metric_s": scored.metric_s, "total_s": scored.total_s}


def _same(runs, what: str, value) -> None:
    first = value(runs[0][1])
    for path, run in runs[1:]:
        if value(run) != first:
            raise MergeError(f"{path}: another {what} than {runs[0][0]} "
                             f"({value(run)!r} vs {first!r}); shards of one run only")


def _config_of(run):
    """The EvalConfig a run was scored with, from its protocol record."""
    from ogmbench.evaluation.evaluate import EvalConfig

    p = run.protocol
    return EvalConfig(split=run.split, past=p.past, future=p.future, stride=p.stride,
                      samples=p.samples_requested, batch_size=p.batch_size,
                      max_windows=p.max_windows, seed=p.seed, is_horizons=tuple(p.is_horizons),
                      acc_frame=p.acc_frame, occupied_threshold=p.occupied_threshold,
                      free_threshold=p.free_threshold, empty_class_rule=p.empty_class_rule,
                      bootstrap_resamples=p.bootstrap_resamples,
                      device=run.latency_ms_per_window.device, label=run.label,
                      agent_metrics=p.agent_metrics is not None,
                      motion_horizon_s=run.motion["horizon_s"] if run.motion else 1.0)


def merge_shards(paths, command: list[str] | None = None):
    """One :class:`~ogmbench.evaluation.results.Results` from the results files of all n shards of a run.

    :raises MergeError: one line naming the file at fault.
    """
    from ogmbench.evaluation.evaluate import (_Accumulator, _Scored, load_results, run_protocol,
                                              scored_parts)
    from ogmbench.models.motion import DisplacementErrors

    paths = [Path(p) for p in paths]
    if not paths:
        raise MergeError("no shard results given")
    runs = [(p, load_results(p)) for p in paths]
    for path, run in runs:
        if run.shard is None:
            raise MergeError(f"{path}: not a shard's results (evaluate with --shard I/N)")
    _same(runs, "model", lambda r: (r.model.name, r.model.config))
    _same(runs, "checkpoint", lambda r: r.model.checkpoint_sha256)
    _same(runs, "store", lambda r: (r.store.path, r.store.attrs.get("store_id"), r.store.grid))
    _same(runs, "protocol", lambda r: (r.split, r.protocol))
    _same(runs, "scene list of the split", lambda r: r.shard["split_scenes"])
    _same(runs, "shard count", lambda r: r.shard["count"])
    _same(runs, "motion horizon", lambda r: None if r.motion is None else r.motion["horizon_s"])
    count = runs[0][1].shard["count"]
    seen: dict[int, Path] = {}
    for path, run in runs:
        i = run.shard["index"]
        if i in seen:
            raise MergeError(f"{path}: shard {i}/{count} again (also {seen[i]}); each shard once")
        seen[i] = path
    missing = sorted(set(range(1, count + 1)) - set(seen))
    if missing:
        raise MergeError(f"shards {', '.join(f'{i}/{count}' for i in missing)} missing: a merge "
                         f"needs all {count}")
    runs.sort(key=lambda pr: pr[1].shard["index"])
    scenes_seen: dict[str, Path] = {}
    for path, run in runs:
        for scene in run.store.scenes:
            if scene in scenes_seen:
                raise MergeError(f"{path}: scene {scene!r} is also in {scenes_seen[scene]}: "
                                 "overlapping shards")
            scenes_seen[scene] = path
    first = runs[0][1]
    config = _config_of(first)
    gathered = _Accumulator()
    for path, run in runs:
        arrays = {name: _decode(rec, str(path)) for name, rec in run.shard["arrays"].items()}
        gathered.scene += list(run.per_window["scene"])
        gathered.start += [int(s) for s in run.per_window["start"]]
        gathered.best_sample += [int(b) for b in run.shard["best_sample"]]
        for name in ARRAYS:
            if name in arrays:
                getattr(gathered, name).extend(list(arrays[name]))
    motion = None
    if first.motion is not None:
        motion = DisplacementErrors(first.motion["horizon_s"], first.motion["occupied_threshold"])
        for path, run in runs:
            cells = run.shard["motion_cells"]
            for side, parts in (("model", motion.model), ("zero_motion", motion.zero)):
                for group in parts:
                    parts[group].append(_decode(cells[side][group], str(path)))
    scored = _Scored(gathered, [x for _, r in runs for x in r.shard["latencies_ms"]],
                     sum(r.shard["predict_s"] for _, r in runs),
                     sum(r.shard["metric_s"] for _, r in runs),
                     sum(r.shard["total_s"] for _, r in runs), first.protocol.K, motion)
    parts = scored_parts(scored, config)
    protocol = run_protocol(config, first.protocol.K, parts.pop("agents_computed"))
    return replace(first, created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                   store=replace(first.store, scenes=[s for _, r in runs for s in r.store.scenes]),
                   protocol=protocol, **parts, shard=None,
                   command=list(command) if command is not None else first.command,
                   source=None)


def shard_paths(out: str | Path, count: int) -> list[Path]:
    """Where :func:`evaluate_sharded` writes the shards of ``out``: ``<out>.shard-i-of-n.json``."""
    out = Path(out)
    return [out.with_name(f"{out.stem}.shard-{i}-of-{count}.json") for i in range(1, count + 1)]


def _run_shard(job: dict) -> str:
    from ogmbench.evaluation.evaluate import evaluate_model

    return str(evaluate_model(job["name"], job["store"], job["config"],
                              checkpoint=job["checkpoint"], out=job["out"],
                              model_config=job["model_config"], progress=False,
                              command=job["command"], wait=job["wait"]))


def evaluate_sharded(name: str, store: str | Path, config, shards: int, *,
                     out: str | Path = "results.json", checkpoint=None, model_config=None,
                     executor: str = "process", address: str | None = None,
                     command: list[str] | None = None, wait: bool = False) -> Path:
    """Evaluate ``name`` as ``shards`` shards (``executor``: "process", one after another here;
    "ray", as Ray tasks on the cluster at ``address`` or a local one), merge them into ``out``;
    return ``out``. The shard files stay beside it (:func:`shard_paths`)."""
    from ogmbench.outputs import check_output

    if executor not in ("process", "ray"):
        raise MergeError(f"--executor must be process or ray, got {executor!r}")
    check_output(out, "results", inputs=(store, checkpoint))
    jobs = [{"name": name, "store": str(store), "config": replace(config, shard=(i, shards)),
             "checkpoint": checkpoint, "out": str(path), "model_config": model_config,
             "command": command, "wait": wait}
            for i, path in enumerate(shard_paths(out, shards), start=1)]
    if executor == "process":
        written = [_run_shard(job) for job in jobs]
    else:
        written = _run_ray(jobs, address)
    merged = merge_shards(written, command=command)
    merged.to_json(out)
    return Path(out)


def _run_ray(jobs: list[dict], address: str | None) -> list[str]:
    from ogmbench.ray_tasks import ray_results

    return list(ray_results(_run_shard, jobs, address, min(len(jobs), 2), MergeError))
