"""What each forecaster adds over a reference scored on the same windows, as Markdown tables of
paired differences for docs/results.md.

    python scripts/learned_part.py --run benchmark=runs/bench-test --run "unseen seeds=runs/unseen-test" \\
        --reference copy-last-calibrated --reference cv-warp-edge-calibrated \\
        --model prednet --model simvp --model lopr-det --model lopr

Each ``--model`` and ``--reference`` names a results file ``DIR/<name>.json`` of every ``--run``
(``scripts/leaderboard_run.py`` names them after the row's label). Per store and reference, a row
per model gives ``model - reference`` per window (the windows must be the same), averaged over
the windows both score, with its scene-bootstrap SE (the evaluator's bootstrap, same seed):

- IS_5->15 and IS_5->30 (best-of-K; negative: the model is closer to the truth);
- MAR 5->30, the moving-agent recall, and the agent recall by speed group over the same frames:
  static (<= 0.5 m/s), slow (<= 5 m/s), fast (positive: the model keeps more agents).

``--wide COLUMN`` (repeatable, e.g. ``--wide "ΔIS_5->30" --wide "ΔMAR 5->30"``) prints one row
per store and model instead, with those columns for each reference side by side.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ogmbench.evaluation.evaluate import load_results
from ogmbench.evaluation.results import Results
from ogmbench.evaluation.summary import scene_bootstrap_se

#: (column, per-window key of a results file)
COLUMNS = (("ΔIS_5->15", "IS_5->15_best"), ("ΔIS_5->30", "IS_5->30_best"),
           ("ΔMAR 5->30", "moving_recall_5->30_best"),
           ("Δ static", "recall_static_5->30_best"), ("Δ slow", "recall_slow_5->30_best"),
           ("Δ fast", "recall_fast_5->30_best"))


def paired_difference(model: Results, reference: Results, key: str) -> tuple[float, float | None]:
    """Mean over windows of ``model - reference`` for per-window ``key`` (windows where either
    is undefined left out), and its scene-bootstrap SE.

    :raises ValueError: the two runs were not scored on the same windows.
    """
    if model.windows.sha256 != reference.windows.sha256:
        raise ValueError(f"{model.label} and {reference.label} were scored on other windows")
    a = np.array(model.per_window[key], dtype=np.float64)   # None -> nan
    b = np.array(reference.per_window[key], dtype=np.float64)
    diff = a - b
    se = scene_bootstrap_se(diff, model.per_window["scene"], model.protocol.bootstrap_resamples,
                            model.protocol.seed)
    return float(np.nanmean(diff)), se


def table(runs: dict[str, Path], references: list[str], models: list[str]) -> str:
    """The Markdown table: a block of rows per store and reference."""
    head = ["store", "reference", "model", *(c for c, _ in COLUMNS)]
    lines = ["| " + " | ".join(head) + " |", "|---|---|---|" + "---:|" * len(COLUMNS)]
    for store, folder in runs.items():
        for ref_name in references:
            reference = load_results(folder / f"{ref_name}.json")
            for i, name in enumerate(models):
                model = load_results(folder / f"{name}.json")
                cells = [store if i == 0 else "", reference.label if i == 0 else "", model.label]
                cells += [_cell(model, reference, key) for _, key in COLUMNS]
                lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(model: Results, reference: Results, key: str) -> str:
    digits = 2 if key.startswith("IS") else 3
    mean, se = paired_difference(model, reference, key)
    return f"{mean:+.{digits}f}" + ("" if se is None else f" ± {se:.{digits}f}")


def wide_table(runs: dict[str, Path], references: list[str], models: list[str],
               columns: list[str]) -> str:
    """One row per store and model; per reference, the named ``COLUMNS`` side by side."""
    keys = dict(COLUMNS)
    unknown = [c for c in columns if c not in keys]
    if unknown:
        raise SystemExit(f"--wide: unknown column {unknown[0]!r} (one of {', '.join(keys)})")
    first = next(iter(runs.values()))
    labels = [load_results(first / f"{name}.json").label for name in references]
    head = ["store", "model", *(f"{c} vs {label}" for label in labels for c in columns)]
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    for store, folder in runs.items():
        refs = [load_results(folder / f"{name}.json") for name in references]
        for i, name in enumerate(models):
            model = load_results(folder / f"{name}.json")
            cells = [store if i == 0 else "", model.label]
            cells += [_cell(model, ref, keys[c]) for ref in refs for c in columns]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, metavar="NAME=DIR",
                    help="a store's name in the table and the folder of its results files")
    ap.add_argument("--reference", action="append", required=True,
                    help="results file DIR/<name>.json subtracted, repeatable")
    ap.add_argument("--model", action="append", required=True,
                    help="results file DIR/<name>.json, a row, repeatable")
    ap.add_argument("--wide", action="append", metavar="COLUMN",
                    help="one row per store and model, these columns per reference")
    args = ap.parse_args()
    runs = {}
    for spec in args.run:
        name, _, folder = spec.partition("=")
        runs[name] = Path(folder)
    print(wide_table(runs, args.reference, args.model, args.wide) if args.wide
          else table(runs, args.reference, args.model))


if __name__ == "__main__":
    main()
