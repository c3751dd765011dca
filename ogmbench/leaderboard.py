"""Leaderboard: results files of ``ogmbench evaluate`` gathered into the paper's table.

Every number comes from a results file (read as :class:`~ogmbench.results.Results`, which
refuses a file with a missing or non-numeric field, naming the file and field); rows are never
typed by hand. Columns (CSV):

    model, inputs, IS_5->15, IS_5->15_se, IS_5->30, IS_5->30_se, Acc, Acc_se, params, latency_ms,
    windows, scenes, K, then: latency_p90_ms, Acc_windows, Acc_left_out, IS_5->15_sample_mean,
    IS_5->30_sample_mean, Acc_sample_mean, per horizon h and class c (occupied, occluded, free)
    IS_5->h_<c> (the class's part of IS) and missing_<c>_5->h (fraction of predicted frames
    1..h without a cell of class c), the agent columns per horizon h (empty for a run without
    agent metrics: a store without boxes, or results of format 2) MAR_5->h, MAR_5->h_se
    (moving-agent recall), MAR_slow_5->h, MAR_fast_5->h, recall_static_5->h,
    agent_cell_recall_5->h, static_cell_recall_5->h, and moving_agents_scored, then stochastic,
    split, checkpoint_sha256, results

IS and Acc columns are the best-of-K scores (deterministic models: K = 1, the only sample); the
``*_sample_mean`` columns are the means over the K samples. ``*_se`` are scene-bootstrap
standard errors (``docs/evaluation.md``). ``inputs`` lists the modalities beside the OGM that
the model reads (``ego_pose`` marks rows that use the ego's own motion). Runs are checked to
share one protocol (split, windows, thresholds, rule, grid) before they share a table.
"""
from __future__ import annotations

import csv
import io
import re
from pathlib import Path
from typing import Callable, Iterable

from ogmbench.errors import OgmbenchError
from ogmbench.evaluate import load_results
from ogmbench.outputs import check_output, write_atomic
from ogmbench.results import IS_CLASSES, Results

# Protocol fields that must agree for two rows to be comparable.
_COMPARABLE: tuple[tuple[str, Callable[[Results], object]], ...] = (
    ("split", lambda r: r.split),
    ("protocol.past", lambda r: r.protocol.past),
    ("protocol.future", lambda r: r.protocol.future),
    ("protocol.stride", lambda r: r.protocol.stride),
    ("protocol.acc_frame", lambda r: r.protocol.acc_frame),
    ("protocol.occupied_threshold", lambda r: r.protocol.occupied_threshold),
    ("protocol.free_threshold", lambda r: r.protocol.free_threshold),
    ("protocol.empty_class_rule", lambda r: r.protocol.empty_class_rule),
    ("store.grid", lambda r: r.store.grid),
    ("windows.sha256", lambda r: r.windows.sha256),
)
_HORIZONS = (15, 30)  # the paper's two IS columns


class LeaderboardError(OgmbenchError, ValueError):
    """Results that cannot share one table."""


def inputs_label(inputs: Iterable[str]) -> str:
    """The modalities a model reads, ``+``-joined (``ogm``, ``ogm+ego_pose``, ...)."""
    return "+".join(inputs)


def leaderboard_rows(results_paths: Iterable[str | Path], *, allow_mixed: bool = False,
                     sort_by: str | None = None) -> list[dict]:
    """One row per results file (in the given order unless ``sort_by`` names a column, which
    sorts ascending with missing values last).

    :raises ResultsFormatError: a file of an older or unknown format, or with a missing or
        non-numeric field (naming the file and field).
    :raises LeaderboardError: runs of different protocols (unless ``allow_mixed``), or a run
        without the paper's horizons.
    """
    paths = [Path(p) for p in results_paths]
    if not paths:
        raise LeaderboardError("no results files given")
    runs = [(p, load_results(p)) for p in paths]
    ref_path, ref = runs[0]
    if not allow_mixed:
        for path, run in runs[1:]:
            for name, get in _COMPARABLE:
                if get(run) != get(ref):
                    raise LeaderboardError(
                        f"{path} and {ref_path} differ in {name} ({get(run)!r} vs {get(ref)!r}): "
                        "not comparable; pass --allow-mixed to tabulate anyway")
    rows = [_row(path, run) for path, run in runs]
    if sort_by is not None:
        if sort_by not in rows[0]:
            raise LeaderboardError(f"cannot sort by {sort_by!r}; columns: {', '.join(rows[0])}")
        rows.sort(key=lambda r: (r[sort_by] is None, r[sort_by]))
    return rows


def _row(path: Path, run: Results) -> dict:
    best, mean = run.metrics.best_of_k, run.metrics.sample_mean
    keys = [f"IS_{run.protocol.past}->{h}" for h in _HORIZONS]
    for key in keys:
        if key not in best.IS:
            raise LeaderboardError(f"{path}: metrics.best_of_k.IS.{key} is missing (the run's "
                                   f"horizons are {run.is_keys})")
    row: dict = {"model": run.label or run.model.name, "inputs": inputs_label(run.model.inputs)}
    for key in keys:
        row[key] = best.IS[key].mean
        row[key + "_se"] = best.IS[key].se
    row["Acc"] = best.Acc.mean
    row["Acc_se"] = best.Acc.se
    row["params"] = run.model.parameters
    row["latency_ms"] = run.latency_ms_per_window.median
    row["windows"] = run.windows.count
    row["scenes"] = run.windows.scenes
    row["K"] = run.protocol.K
    row["latency_p90_ms"] = run.latency_ms_per_window.p90
    row["Acc_windows"] = best.Acc.n
    row["Acc_left_out"] = best.Acc.left_out
    for key in keys:
        row[key + "_sample_mean"] = mean.IS[key].mean
    row["Acc_sample_mean"] = mean.Acc.mean
    for key in keys:
        for c in IS_CLASSES:
            row[f"{key}_{c}"] = best.IS_parts[c][key].mean
    for key in keys:
        horizon = key.split("_", 1)[1]  # "5->15"
        for c in IS_CLASSES:
            row[f"missing_{c}_{horizon}"] = best.missing_class_rate[c][key]
    agents = best.agents
    for h in _HORIZONS:
        key = f"{run.protocol.past}->{h}"
        for column, metric in (("MAR", "moving_recall"), ("MAR_slow", "recall_slow"),
                               ("MAR_fast", "recall_fast"), ("recall_static", "recall_static"),
                               ("agent_cell_recall", "agent_cell_recall"),
                               ("static_cell_recall", "static_cell_recall")):
            stat = agents.horizons[metric].get(key) if agents is not None else None
            row[f"{column}_{key}"] = stat.mean if stat is not None else None
            if column == "MAR":
                row[f"MAR_{key}_se"] = stat.se if stat is not None else None
    row["moving_agents_scored"] = agents.scored["moving"] if agents is not None else None
    row["stochastic"] = run.model.stochastic
    row["split"] = run.split
    row["checkpoint_sha256"] = run.model.checkpoint_sha256
    row["results"] = str(path)
    return row


def write_leaderboard(results_paths: Iterable[str | Path], out_csv: str | Path,
                      out_markdown: str | Path | None = None, *, allow_mixed: bool = False,
                      sort_by: str | None = None) -> tuple[Path, Path]:
    """Write the leaderboard CSV and its Markdown table (default: ``out_csv`` with ``.md``).

    :return: (csv path, markdown path).
    """
    results_paths = list(results_paths)
    out_csv = Path(out_csv)
    out_md = Path(out_markdown) if out_markdown is not None else out_csv.with_suffix(".md")
    check_output(out_csv, "leaderboard-csv", inputs=tuple(results_paths))  # never an input
    check_output(out_md, "leaderboard-md", inputs=tuple(results_paths))
    rows = leaderboard_rows(results_paths, allow_mixed=allow_mixed, sort_by=sort_by)
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(rows[0]))
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else v for k, v in row.items()})
    write_atomic(out_csv, text.getvalue())
    write_atomic(out_md, markdown_table(rows))
    return out_csv, out_md


_MD_SPECIAL = re.compile(r"([\\`*_\[\]<>|])")


def markdown_escape(text: str) -> str:
    """``text`` safe inside one Markdown table cell: whitespace runs (newlines included) become
    one space, and Markdown/HTML punctuation is backslash-escaped, so a label can neither break
    the row nor format the table."""
    return _MD_SPECIAL.sub(r"\\\1", " ".join(str(text).split()))


def markdown_table(rows: list[dict]) -> str:
    """The paper's columns as a Markdown table (``mean ± se``), then a diagnostics table: per
    horizon, the per-class IS parts and the share of predicted frames missing each class."""
    keys = [k for k in rows[0] if re.fullmatch(r"IS_\d+->\d+", k)]
    head = ["model", "inputs", *keys, "Acc", "params", "latency (ms/window)", "windows", "K"]
    lines = [_md_row(head), _md_align(len(head))]
    for r in rows:
        cells = [markdown_escape(r["model"]), r["inputs"]]  # inputs: names from MODALITIES
        cells += [_pm(r[k], r[k + "_se"]) for k in keys]
        cells += [_pm(r["Acc"], r["Acc_se"], 3), _count(r["params"]), _num(r["latency_ms"], 3),
                  str(r["windows"]), str(r["K"])]
        lines.append(_md_row(cells))
    short = {k: k.split("_", 1)[1] for k in keys}  # IS_5->15 -> 5->15
    head = ["model"] + [f"IS_{short[k]} {c}" for k in keys for c in IS_CLASSES] \
        + [f"no {c} ({short[k]})" for k in keys for c in IS_CLASSES]
    lines += ["", "Diagnostics (best-of-K): per-class parts of IS, and the share of predicted "
                  "frames with no cell of a class.", "", _md_row(head), _md_align(len(head))]
    for r in rows:
        cells = [markdown_escape(r["model"])]
        cells += [_num(r[f"{k}_{c}"]) for k in keys for c in IS_CLASSES]
        cells += [_percent(r[f"missing_{c}_{short[k]}"]) for k in keys for c in IS_CLASSES]
        lines.append(_md_row(cells))
    if any(r.get("moving_agents_scored") is not None for r in rows):
        head = ["model"] + [f"MAR {short[k]}" for k in keys] \
            + [f"MAR {g} ({short[keys[-1]]})" for g in ("slow", "fast")] \
            + [f"{name} ({short[keys[-1]]})" for name in ("agent-cell recall",
                                                         "static-cell recall")]
        lines += ["", "Agents (best-of-K): moving-agent recall (MAR) and occupied recall on the "
                      "moving agents' and the static cells (docs/evaluation.md).", "",
                  _md_row(head), _md_align(len(head))]
        last = short[keys[-1]]
        for r in rows:
            cells = [markdown_escape(r["model"])]
            cells += [_pm(r[f"MAR_{short[k]}"], r[f"MAR_{short[k]}_se"], 3) for k in keys]
            cells += [_num(r[f"MAR_{g}_{last}"], 3) for g in ("slow", "fast")]
            cells += [_num(r[f"{c}_{last}"], 3) for c in ("agent_cell_recall",
                                                         "static_cell_recall")]
            lines.append(_md_row(cells))
    return "\n".join(lines) + "\n"


def _md_row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _md_align(n: int) -> str:
    return "|" + "|".join(["---"] + ["---:"] * (n - 1)) + "|"  # numbers right-aligned


def _num(v, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _percent(v) -> str:
    return "–" if v is None else f"{100 * v:.1f} %"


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
