"""What a training run leaves beside its checkpoints: loss curves (CSV + PNG) and a summary.

Every trainer calls :func:`write_train_report` once at the end of a run (or of a stage). It
merges the Lightning CSV logs of every attempt of the run (``run_dir/logs/version_*/
metrics.csv``: a resumed run opens a new version), so the curves cover the whole schedule, and
writes

- ``run_dir/loss_curves.csv``: one row per logged step, one column per logged metric;
- ``run_dir/loss_curves.png``: one panel per metric against the optimizer step;
- ``run_dir/train_summary.json``: the trainer's own summary (steps, wall time, frames/s, ...)
  plus the machine: cores, the load average at the end, torch threads.
"""
from __future__ import annotations

import csv
import json
import math
import os
import platform
from pathlib import Path

from ogmbench.machine import cpu_model

CURVES_CSV = "loss_curves.csv"
CURVES_PNG = "loss_curves.png"
SUMMARY_JSON = "train_summary.json"


def read_lightning_logs(run_dir: Path) -> dict[int, dict[str, float]]:
    """{step: {metric: value}} from every ``metrics.csv`` under ``run_dir/logs``.

    Later attempts (higher version numbers) win where two attempts logged the same step, since
    a resumed run repeats the steps after its last checkpoint.
    """
    rows: dict[int, dict[str, float]] = {}
    logs = sorted(Path(run_dir).glob("logs/version_*/metrics.csv"),
                  key=lambda p: int(p.parent.name.split("_")[-1]))
    for path in logs:
        with path.open(newline="") as fh:
            for rec in csv.DictReader(fh):
                step = rec.get("step")
                if not step:
                    continue
                out = rows.setdefault(int(float(step)), {})
                for key, value in rec.items():
                    if key in ("step", "epoch") or value in ("", None):
                        continue
                    try:
                        out[key] = float(value)
                    except ValueError:
                        continue
    return dict(sorted(rows.items()))


def machine_facts() -> dict:
    """Cores, load average and torch threads at the time of the call."""
    facts = {"cpu_count": os.cpu_count(), "platform": platform.platform(),
             "processor": platform.processor() or platform.machine(), "cpu_model": cpu_model()}
    try:
        facts["load_average_1_5_15"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    try:
        import torch
        facts["torch_threads"] = torch.get_num_threads()
        facts["torch"] = torch.__version__
        facts["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:
        pass
    return facts


def write_curves(rows: dict[int, dict[str, float]], run_dir: Path) -> list[str]:
    """Write loss_curves.csv and loss_curves.png; return the metric names plotted."""
    metrics = sorted({k for r in rows.values() for k in r})
    with (run_dir / CURVES_CSV).open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["step", *metrics])
        for step, rec in rows.items():
            writer.writerow([step, *(rec.get(m, "") for m in metrics)])
    if metrics:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        cols = min(3, len(metrics))
        nrows = math.ceil(len(metrics) / cols)
        fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 2.6 * nrows), squeeze=False)
        for ax, name in zip(axes.flat, metrics):
            pts = [(s, r[name]) for s, r in rows.items() if name in r]
            ax.plot([p[0] for p in pts], [p[1] for p in pts], lw=1)
            ax.set_title(name, fontsize=9)
            ax.set_xlabel("step", fontsize=8)
            ax.tick_params(labelsize=7)
        for ax in list(axes.flat)[len(metrics):]:
            ax.axis("off")
        fig.tight_layout()
        fig.savefig(run_dir / CURVES_PNG, dpi=90)
        plt.close(fig)
    return metrics


def write_train_report(run_dir: Path, summary: dict) -> Path:
    """Loss curves and ``train_summary.json`` for the run in ``run_dir``; returns the JSON path.

    :param summary: the trainer's figures, e.g. ``{"model": ..., "steps": ..., "wall_s": ...,
        "frames_per_s": ..., "command": ...}``; must be JSON-serialisable.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    rows = read_lightning_logs(run_dir)
    metrics = write_curves(rows, run_dir)
    report = {**summary, "machine": machine_facts(), "logged_metrics": metrics,
              "logged_steps": len(rows)}
    path = run_dir / SUMMARY_JSON
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=1))
    os.replace(tmp, path)
    return path
