"""Leaderboard: results JSONs of ``ogmbench evaluate`` gathered into the paper's table.

Every number comes from a results file; rows are never typed by hand. Columns (CSV):

    model, IS_5->15, IS_5->15_se, IS_5->30, IS_5->30_se, Acc, Acc_se, params, latency_ms,
    windows, K, then: latency_p90_ms, Acc_windows, Acc_left_out, IS_5->15_sample_mean,
    IS_5->30_sample_mean, Acc_sample_mean, stochastic, split, checkpoint_sha256, results

IS and Acc columns are the best-of-K scores (deterministic models: K = 1, the only sample); the
``*_sample_mean`` columns are the means over the K samples. Runs are checked to share one
protocol (split, windows, thresholds, rule, grid) before they share a table.
"""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Iterable

from ogmbench.evaluate import is_key, read_results

# Protocol fields that must agree for two rows to be comparable.
_COMPARABLE = (
    ("split",), ("protocol", "past"), ("protocol", "future"), ("protocol", "stride"),
    ("protocol", "acc_frame"), ("protocol", "occupied_threshold"),
    ("protocol", "free_threshold"), ("protocol", "empty_class_rule"), ("store", "grid"),
    ("windows", "sha256"),
)


class LeaderboardError(ValueError):
    """Results that cannot share one table."""


def _get(d: dict, keys: tuple):
    for key in keys:
        d = d.get(key) if isinstance(d, dict) else None
    return d


def leaderboard_rows(results_paths: Iterable[str | Path], *, allow_mixed: bool = False,
                     sort_by: str | None = None) -> list[dict]:
    """One row per results file (in the given order unless ``sort_by`` names a column, which
    sorts ascending with missing values last).

    :raises ResultsFormatError: a file of an older or unknown format.
    :raises LeaderboardError: runs of different protocols (unless ``allow_mixed``).
    """
    paths = [Path(p) for p in results_paths]
    if not paths:
        raise LeaderboardError("no results files given")
    runs = [(p, read_results(p)) for p in paths]
    ref_path, ref = runs[0]
    if not allow_mixed:
        for path, run in runs[1:]:
            for keys in _COMPARABLE:
                if _get(run, keys) != _get(ref, keys):
                    raise LeaderboardError(
                        f"{path} and {ref_path} differ in {'.'.join(keys)} "
                        f"({_get(run, keys)!r} vs {_get(ref, keys)!r}): not comparable; "
                        "pass --allow-mixed to tabulate anyway")
    rows = [_row(path, run) for path, run in runs]
    if sort_by is not None:
        if sort_by not in rows[0]:
            raise LeaderboardError(f"cannot sort by {sort_by!r}; columns: {', '.join(rows[0])}")
        rows.sort(key=lambda r: (r[sort_by] is None, r[sort_by]))
    return rows


def _row(path: Path, run: dict) -> dict:
    past = run["protocol"]["past"]
    best, mean = run["metrics"]["best_of_k"], run["metrics"]["sample_mean"]
    short, long_ = (is_key(past, h) for h in (15, 30))
    row = {"model": run.get("label") or run["model"]["name"]}
    for key in (short, long_):
        row[key] = _stat(best, key, "mean")
        row[key + "_se"] = _stat(best, key, "se")
    row["Acc"] = best["Acc"]["mean"]
    row["Acc_se"] = best["Acc"]["se"]
    row["params"] = run["model"]["parameters"]
    row["latency_ms"] = run["latency_ms_per_window"]["median"]
    row["windows"] = run["windows"]["count"]
    row["K"] = run["protocol"]["K"]
    row["latency_p90_ms"] = run["latency_ms_per_window"]["p90"]
    row["Acc_windows"] = best["Acc"]["n"]
    row["Acc_left_out"] = best["Acc"]["left_out"]
    row[short + "_sample_mean"] = _stat(mean, short, "mean")
    row[long_ + "_sample_mean"] = _stat(mean, long_, "mean")
    row["Acc_sample_mean"] = mean["Acc"]["mean"]
    row["stochastic"] = run["model"]["stochastic"]
    row["split"] = run["split"]
    row["checkpoint_sha256"] = run["model"]["checkpoint_sha256"]
    row["results"] = str(path)
    return row


def _stat(summary: dict, key: str, what: str):
    entry = summary.get(key)  # absent when the run's future was shorter than the horizon
    return None if entry is None else entry[what]


def write_leaderboard(results_paths: Iterable[str | Path], out_csv: str | Path,
                      out_markdown: str | Path | None = None, *, allow_mixed: bool = False,
                      sort_by: str | None = None) -> tuple[Path, Path]:
    """Write the leaderboard CSV and its Markdown table (default: ``out_csv`` with ``.md``).

    :return: (csv path, markdown path).
    """
    rows = leaderboard_rows(results_paths, allow_mixed=allow_mixed, sort_by=sort_by)
    out_csv = Path(out_csv)
    out_md = Path(out_markdown) if out_markdown is not None else out_csv.with_suffix(".md")
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    with open(out_csv, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if v is None else v for k, v in row.items()})
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text(markdown_table(rows))
    return out_csv, out_md


def markdown_table(rows: list[dict]) -> str:
    """The paper's columns as a Markdown table, ``mean ± se``."""
    keys = [k for k in rows[0] if k.startswith("IS_") and not k.endswith(("_se", "_sample_mean"))]
    head = ["model", *keys, "Acc", "params", "latency (ms/window)", "windows", "K"]
    align = ["---"] + ["---:"] * (len(head) - 1)  # numbers right-aligned
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(align) + "|"]
    for r in rows:
        cells = [str(r["model"]).replace("|", "\\|")]
        cells += [_pm(r[k], r[k + "_se"]) for k in keys]
        cells += [_pm(r["Acc"], r["Acc_se"], 3), _count(r["params"]), _num(r["latency_ms"], 3),
                  str(r["windows"]), str(r["K"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _num(v, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _pm(mean, se, digits: int = 2) -> str:
    if mean is None:
        return "–"
    return f"{mean:.{digits}f}" + ("" if se is None else f" ± {se:.{digits}f}")


def _count(n) -> str:
    if n is None:
        return "–"
    for div, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if n >= div:
            return f"{n / div:.1f}{unit}"
    return str(n)
