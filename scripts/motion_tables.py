"""The agent and motion-field tables of docs/results.md, from results files.

    python scripts/motion_tables.py --run benchmark=runs/bench-test --run "unseen seeds=runs/unseen-test" \\
        --model last-frame --model cv-warp --model cv-warp-ca-edge --model flow-warp \\
        --model motionnet --model cv-agents

prints, as Markdown, per store and model: its protocol (paper / compensated / own, and the
calibration where there is one: docs/evaluation.md), K, IS_5->15, IS_5->30, Acc, MAR 5->30
(IS_5->30 and MAR 5->30 ± scene-bootstrap SE) and MAR fast 5->30; then the displacement errors at +1 s of every model with a motion field,
by speed group, with zero motion's.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ogmbench.evaluation.evaluate import load_results
from ogmbench.evaluation.leaderboard import protocol_columns


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, metavar="NAME=DIR",
                    help="a store's name in the table and the folder of its results files")
    ap.add_argument("--model", action="append", required=True,
                    help="a row: the results file DIR/<model>.json (its label), in order")
    args = ap.parse_args()
    scores = ["| store | forecaster | protocol | K | IS_5->15 | IS_5->30 | Acc | MAR 5->30 | "
              "MAR fast 5->30 |", "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    fields = ["| store | forecaster | cells static / slow / fast | static mean / median | "
              "slow mean / median | fast mean / median |", "|---|---|---|---:|---:|---:|"]
    for spec in args.run:
        name, _, folder = spec.partition("=")
        first = True
        zero = None
        for model in args.model:
            run = load_results(Path(folder) / f"{model}.json")
            m = run.metrics.best_of_k
            mar = m.agents.horizons["moving_recall"]["5->30"]
            fast = m.agents.horizons["recall_fast"]["5->30"]
            store = f"{name} ({run.windows.count} windows)" if first else ""
            columns = protocol_columns(run)
            protocol = columns["protocol"] + ("" if columns["calibration"] == "none"
                                              else f", {columns['calibration']}")
            long = m.IS["IS_5->30"]
            scores.append(f"| {store} | {run.label} | {protocol} | {run.protocol.K} | "
                          f"{m.IS['IS_5->15'].mean:.2f} | {long.mean:.2f} ± {long.se:.2f} | "
                          f"{m.Acc.mean:.3f} | {mar.mean:.3f} ± {mar.se:.3f} | {fast.mean:.3f} |")
            if run.motion is not None:
                fields.append(_field_row("" if zero is not None else name, run.label, run.motion,
                                         "model"))
                zero = run.motion
            first = False
        if zero is not None:
            fields.append(_field_row("", "zero motion", zero, "zero_motion"))
    print("\n".join(scores))
    print()
    print("\n".join(fields))


def _field_row(store: str, label: str, motion: dict, side: str) -> str:
    cells = motion["cells"]
    parts = [f"{motion[side][g]['mean']:.2f} / {motion[side][g]['median']:.2f}"
             if motion[side][g]["mean"] is not None else "–" for g in ("static", "slow", "fast")]
    return (f"| {store} | {label} | {cells['static']} / {cells['slow']} / {cells['fast']} | "
            + " | ".join(parts) + " |")


if __name__ == "__main__":
    main()
