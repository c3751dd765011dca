"""Leaderboard: results files of ``ogmbench evaluate`` gathered into the paper's table.

Every number comes from a results file (read as :class:`~ogmbench.evaluation.results.Results`, which
refuses a file with a missing or non-numeric field, naming the file and field); rows are never
typed by hand. Columns (CSV):

    model, inputs, protocol, frame, fill, calibration, samples_vary, IS_5->15, IS_5->15_se, IS_5->30, IS_5->30_se, Acc, Acc_se, params, latency_ms,
    windows, scenes, K, then: latency_p90_ms, Acc_windows, Acc_left_out, IS_5->15_sample_mean,
    IS_5->30_sample_mean, Acc_sample_mean, per horizon h and class c (occupied, occluded, free)
    IS_5->h_<c> (the class's part of IS) and missing_<c>_5->h (fraction of predicted frames
    1..h without a cell of class c), the agent columns per horizon h (empty for a run without
    agent metrics: a store without boxes, or results of format 2) MAR_5->h, MAR_5->h_se
    (moving-agent recall), MAR_slow_5->h, MAR_fast_5->h, recall_static_5->h,
    agent_cell_recall_5->h, static_cell_recall_5->h, and moving_agents_scored, the motion-field
    columns (empty for a model without a field) disp_err_<g>_<mean|median> and
    zero_motion_err_<g>_<mean|median> per speed group g (static, slow, fast), then stochastic,
    store (the store's folder name, e.g. ``bench.zarr``), split, checkpoint_sha256, results

IS and Acc columns are the best-of-K scores (deterministic models: K = 1, the only sample); the
``*_sample_mean`` columns are the means over the K samples. ``*_se`` are scene-bootstrap
standard errors (``docs/evaluation.md``). ``inputs`` lists the modalities beside the OGM that
the model reads (``ego_pose`` marks rows that use the ego's own motion). The protocol columns
say how the forecast was framed (``ogmbench.models.frames``): ``protocol`` paper / compensated
/ own (a model that moves its forecast itself), ``frame`` ego / last_past / own, ``fill`` of
the cells that come into view, ``calibration`` none / constant / line (the sharpness chosen on
val; ``none (chosen on val)``: calibrated, and no sharpening scored best), and
``samples_vary``: what the K samples of a best-of-K row differ in (z, ego speed, both, or - for
one sample).

Runs are checked before they share a table: one protocol (split, windows, thresholds, rule,
grid) and stores built alike (the store's ``source`` and recorded ``build`` options, the scene
list); ``allow_mixed`` tabulates anyway and reports every difference. Never allowed: the same
file twice, two copies of one run, or two rows of one label.

Runs on several stores (the benchmark store and the unseen-seed store, say) make one
leaderboard with a section per store, in the order the stores first appear: rows of one store
are checked as above; rows of different stores may differ in their scenes and windows only.
The CSV holds every row (its ``store`` column tells them apart); the Markdown has one set of
tables per store under a heading naming it.
"""
from __future__ import annotations

import csv
import io
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from ogmbench.data.build_store import option_differences
from ogmbench.errors import OgmbenchError
from ogmbench.evaluation.evaluate import load_results
from ogmbench.evaluation.results import IS_CLASSES, Results
from ogmbench.outputs import check_output, write_atomic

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
    ("store.source", lambda r: r.store.attrs.get("source")),
    # store.build.*: the recorded build options, compared option by option (_build_differences)
    ("store.scenes", lambda r: r.store.scenes),
    ("windows.sha256", lambda r: r.windows.sha256),
)
# What rows of different stores may differ in (a store's own scenes, and so its windows).
_PER_STORE = ("store.scenes", "windows.sha256")
_HORIZONS = (15, 30)  # the paper's two IS columns


class LeaderboardError(OgmbenchError, ValueError):
    """Results that cannot share one table."""


def inputs_label(inputs: Iterable[str]) -> str:
    """The modalities a model reads, ``+``-joined (``ogm``, ``ogm+ego_pose``, ...)."""
    return "+".join(inputs)


class _Words(str):
    """A value told in words: shown without quotes."""

    def __repr__(self) -> str:
        return str(self)


NOT_RECORDED = _Words("not recorded")  # a value a results file does not have


@dataclass(frozen=True)
class Difference:
    """One way two results files are not comparable: ``field`` is ``first`` in the file
    ``first_path`` and ``second`` in ``second_path``."""

    first_path: Path
    second_path: Path
    field: str
    first: Any
    second: Any

    def __str__(self) -> str:
        return (f"{self.first_path} and {self.second_path} differ in {self.field} "
                f"({self.first!r} vs {self.second!r})")


def differences(first: tuple[Path, Results], second: tuple[Path, Results]) -> list[Difference]:
    """Every way two runs (``(path, results)``) are not comparable, in the order of
    ``_COMPARABLE`` with the build options after ``store.source``; empty when they can share a
    table."""
    (pa, a), (pb, b) = first, second
    out: list[Difference] = []
    for name, get in _COMPARABLE:
        va, vb = get(a), get(b)
        if va != vb:
            if name == "store.scenes":
                va, vb = _scenes_in_words(va, vb), _scenes_in_words(vb, va)
            out.append(Difference(pa, pb, name, NOT_RECORDED if va is None else va,
                                  NOT_RECORDED if vb is None else vb))
        if name == "store.source":
            out += [Difference(pa, pb, f, x, y) for f, x, y in _build_differences(a, b)]
    return out


def _build_differences(a: Results, b: Results) -> list[tuple[str, Any, Any]]:
    """``(field, a's value, b's value)`` for each recorded build option of the two runs' stores
    that differs, as :func:`ogmbench.data.build_store.option_differences` counts differences (so a store
    whose record predates a field's current spelling does not differ by it), sorted by field."""
    build_a, build_b = a.store.attrs.get("build"), b.store.attrs.get("build")
    if build_a is None and build_b is None:
        return []
    if build_a is None or build_b is None:
        recorded = _Words("recorded")
        return [("store.build", NOT_RECORDED if build_a is None else recorded,
                 NOT_RECORDED if build_b is None else recorded)]
    # option_differences compares a store's record with the one a build asks for and forgives
    # an old spelling on the store's side only: an option differs when it differs both ways.
    both = [{d.split(": ", 1)[0] for d in option_differences({"build": x}, {"build": y})}
            for x, y in ((build_a, build_b), (build_b, build_a))]
    flat_a, flat_b = _flat(build_a, "build"), _flat(build_b, "build")
    return [(f"store.{k}", flat_a.get(k, NOT_RECORDED), flat_b.get(k, NOT_RECORDED))
            for k in sorted(both[0] & both[1])]


def _flat(record, prefix: str) -> dict:
    """``{"build.fusion.l_occ": 0.85, ...}``: a nested record by dotted field (as
    ``option_differences`` names them)."""
    if not isinstance(record, dict):
        return {prefix: record}
    out = {}
    for k, v in record.items():
        out.update(_flat(v, f"{prefix}.{k}"))
    return out


def _scenes_in_words(scenes: list[str], other: list[str]) -> _Words:
    """A scene list told by what sets it apart from ``other`` (the lists can be long)."""
    extra = sorted(set(scenes) - set(other))
    if extra:
        more = f" and {len(extra) - 1} more" if len(extra) > 1 else ""
        return _Words(f"{len(scenes)} scenes with {extra[0]!r}{more}")
    if set(scenes) == set(other):
        return _Words(f"{len(scenes)} scenes in another order")
    return _Words(f"{len(scenes)} scenes")


def _refuse_duplicates(runs: list[tuple[Path, Results]]) -> None:
    """The same file twice, two copies of one run, two rows of one label: never tabulated."""
    seen_files: dict[Path, Path] = {}
    seen_runs: dict[tuple, Path] = {}
    seen_labels: dict[str, Path] = {}
    for path, run in runs:
        resolved = path.resolve()
        if resolved in seen_files:
            first = seen_files[resolved]
            raise LeaderboardError(
                (f"{path} is given twice" if str(first) == str(path) else
                 f"{first} and {path} are the same file ({resolved})")
                + ": give each results file once")
        seen_files[resolved] = path
        identity = (run.label, run.model.name, run.model.checkpoint_sha256,
                    json.dumps(run.model.config, sort_keys=True), run.protocol.K,
                    run.protocol.seed, run.split, run.windows.sha256)
        if identity in seen_runs:
            raise LeaderboardError(
                f"{seen_runs[identity]} and {path} are copies of one run ({run.label!r}: same "
                "model, checkpoint, model config, K, seed, split and windows): give it once")
        seen_runs[identity] = path
        name = _row_name(run)
        if name in seen_labels:
            raise LeaderboardError(
                f"{seen_labels[name]} and {path} both name their row {name!r}: a table needs "
                "one name per row; pass --label to `ogmbench evaluate` to tell the runs apart")
        seen_labels[name] = path


def _row_name(run: Results) -> str:
    return run.label or run.model.name


def leaderboard_rows(results_paths: Iterable[str | Path], *, allow_mixed: bool = False,
                     sort_by: str | None = None,
                     notes: Callable[[str], None] | None = None) -> list[dict]:
    """One row per results file (in the given order unless ``sort_by`` names a column, which
    sorts ascending with missing values last).

    :param allow_mixed: tabulate runs that are not comparable (:func:`differences`); each
        difference to the first file is passed to ``notes`` as one line, e.g. ``a.json and
        b.json differ in store.build.fusion.l_occ (0.85 vs 0.9)``.
    :raises ResultsFormatError: a file of an older or unknown format, or with a missing or
        non-numeric field (naming the file and field).
    :raises LeaderboardError: runs of different protocols or of stores built otherwise (unless
        ``allow_mixed``), the same file twice, two copies of one run, two rows of one label
        (even with ``allow_mixed``), or a run without the paper's horizons.
    """
    paths = [Path(p) for p in results_paths]
    if not paths:
        raise LeaderboardError("no results files given")
    runs = [(p, load_results(p)) for p in paths]
    by_store: dict[str, list[tuple[Path, Results]]] = {}
    for path, run in runs:
        by_store.setdefault(store_name(run), []).append((path, run))
    groups = list(by_store.values())
    for group in groups:
        _refuse_duplicates(group)
    # within a store everything must agree; across stores all but the scenes and windows
    found = [d for group in groups for other in group[1:] for d in differences(group[0], other)]
    found += [d for group in groups[1:] for d in differences(groups[0][0], group[0])
              if d.field not in _PER_STORE]
    if found and not allow_mixed:
        raise LeaderboardError(f"{found[0]}: not comparable; pass --allow-mixed to "
                               "tabulate anyway")
    if notes is not None:
        for difference in found:
            notes(str(difference))
    rows = []
    for group in groups:
        store_rows = [_row(path, run) for path, run in group]
        if sort_by is not None:
            if sort_by not in store_rows[0]:
                raise LeaderboardError(f"cannot sort by {sort_by!r}; columns: "
                                       f"{', '.join(store_rows[0])}")
            store_rows.sort(key=lambda r: (r[sort_by] is None, r[sort_by]))
        rows += store_rows
    return rows


def _row(path: Path, run: Results) -> dict:
    best, mean = run.metrics.best_of_k, run.metrics.sample_mean
    keys = [f"IS_{run.protocol.past}->{h}" for h in _HORIZONS]
    for key in keys:
        if key not in best.IS:
            raise LeaderboardError(f"{path}: metrics.best_of_k.IS.{key} is missing (the run's "
                                   f"horizons are {run.is_keys})")
    row: dict = {"model": _row_name(run), "inputs": inputs_label(run.model.inputs),
                 **protocol_columns(run)}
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
    # displacement error of the model's motion field at +1 s (metres), and zero motion's
    for side, prefix in (("model", "disp_err"), ("zero_motion", "zero_motion_err")):
        for g in ("static", "slow", "fast"):
            for stat in ("mean", "median"):
                value = run.motion[side][g][stat] if run.motion is not None else None
                row[f"{prefix}_{g}_{stat}"] = value
    row["stochastic"] = run.model.stochastic
    row["store"] = store_name(run)
    row["split"] = run.split
    row["checkpoint_sha256"] = run.model.checkpoint_sha256
    row["results"] = str(path)
    return row


def protocol_columns(run: Results) -> dict:
    """``protocol``, ``frame``, ``fill``, ``calibration`` and ``samples_vary`` of a run, from
    its recorded forecast protocol (or, for results written before it was recorded, from the
    model's recorded config)."""
    described = run.model.forecast_protocol
    if described is None:
        from ogmbench.models.frames import ProtocolError, describe, split_config

        own_model = "ego_pose" in run.model.inputs
        try:
            _, protocol = split_config(run.model.config, ("fill",) if own_model else ())
        except (ProtocolError, TypeError) as exc:
            raise LeaderboardError(f"{run.model.name} (results of {run.label}): its recorded "
                                   f"config has no valid protocol: {exc}") from None
        described = describe(protocol, tuple(run.model.inputs), run.model.stochastic,
                             run.model.config.get("fill"))
    calibration = described["calibration"]
    if described.get("calibrated_on") and calibration == "none":
        calibration = "none (chosen on val)"   # calibrated, and no sharpening scored best
    return {"protocol": described["name"], "frame": described["frame"],
            "fill": described.get("fill") or "-", "calibration": calibration,
            "samples_vary": described["samples_vary"] if run.protocol.K > 1 else "-"}


def store_name(run: Results) -> str:
    """The short name of the store a run was scored on: its folder's name (``bench.zarr``)."""
    return Path(run.store.path).name


def write_leaderboard(results_paths: Iterable[str | Path], out_csv: str | Path,
                      out_markdown: str | Path | None = None, *, allow_mixed: bool = False,
                      sort_by: str | None = None,
                      notes: Callable[[str], None] | None = None) -> tuple[Path, Path]:
    """Write the leaderboard CSV and its Markdown table (default: ``out_csv`` with ``.md``).
    ``allow_mixed`` and ``notes`` as in :func:`leaderboard_rows`.

    :return: (csv path, markdown path).
    """
    results_paths = list(results_paths)
    out_csv = Path(out_csv)
    out_md = Path(out_markdown) if out_markdown is not None else out_csv.with_suffix(".md")
    check_output(out_csv, "leaderboard-csv", inputs=tuple(results_paths))  # never an input
    check_output(out_md, "leaderboard-md", inputs=tuple(results_paths))
    rows = leaderboard_rows(results_paths, allow_mixed=allow_mixed, sort_by=sort_by,
                            notes=notes)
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
    horizon, the per-class IS parts and the share of predicted frames missing each class (and
    the agent and motion-field tables where the rows have them). Rows of several stores get one
    set of tables per store, each under a heading ``## <store>, <split> split (<n> windows)``."""
    stores = list(dict.fromkeys(r["store"] for r in rows))
    if len(stores) == 1:
        return _store_tables(rows)
    sections = []
    for store in stores:
        mine = [r for r in rows if r["store"] == store]
        sections.append(f"## {markdown_escape(store)}, {markdown_escape(mine[0]['split'])} split "
                        f"({mine[0]['windows']} windows)\n\n" + _store_tables(mine))
    return "\n".join(sections)


def _store_tables(rows: list[dict]) -> str:
    """:func:`markdown_table`'s tables for the rows of one store."""
    keys = [k for k in rows[0] if re.fullmatch(r"IS_\d+->\d+", k)]
    head = ["model", "inputs", "protocol", "frame", "fill", "calibration", "K", "samples vary",
            *keys, "Acc", "params", "latency (ms/window)", "windows", "store"]
    lines = [_md_row(head), _md_align(len(head))]
    for r in rows:
        cells = [markdown_escape(r["model"]), r["inputs"]]  # inputs: names from MODALITIES
        cells += [markdown_escape(r[c]) for c in ("protocol", "frame", "fill", "calibration")]
        cells += [str(r["K"]), markdown_escape(r["samples_vary"])]
        cells += [_pm(r[k], r[k + "_se"]) for k in keys]
        cells += [_pm(r["Acc"], r["Acc_se"], 3), _count(r["params"]), _num(r["latency_ms"], 3),
                  str(r["windows"]), markdown_escape(r["store"])]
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
    fields = [r for r in rows if r.get("disp_err_fast_mean") is not None
              or r.get("disp_err_slow_mean") is not None]
    if fields:
        groups = ("static", "slow", "fast")
        head = ["model"] + [f"{g} mean / median" for g in groups]
        lines += ["", "Motion fields: displacement error at +1 s (metres) on the last past grid's "
                      "occupied cells, by true speed (static <= 0.5 m/s, slow <= 5, fast > 5; "
                      "docs/evaluation.md); zero motion is the floor.", "",
                  _md_row(head), _md_align(len(head))]
        for r in fields + [dict(fields[0], model="zero motion")]:
            prefix = "zero_motion_err" if r["model"] == "zero motion" else "disp_err"
            cells = [markdown_escape(r["model"])]
            cells += [f"{_num(r[f'{prefix}_{g}_mean'])} / {_num(r[f'{prefix}_{g}_median'])}"
                      for g in groups]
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
