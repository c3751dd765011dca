"""Leaderboard: rows from results files, comparability, Markdown, and the CLI."""
from __future__ import annotations

import csv
import re
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from conftest import SceneSpec

from ogmbench.evaluation.evaluate import EvalConfig, ResultsFormatError, evaluate
from ogmbench.outputs import OutputError
from ogmbench.evaluation.leaderboard import (LeaderboardError, leaderboard_rows, markdown_table,
                                             write_leaderboard)
from baselines.last_frame import LastFrame


class AllUnknown:
    """Deterministic fake: every future cell 0.5."""

    name = "all-unknown"
    stochastic = False
    inputs = ("ogm",)
    num_parameters = 1234

    def predict(self, batch, horizon, num_samples):
        b, _, h, w = batch["ogm"].shape
        return torch.full((b, 1, horizon, h, w), 0.5)


class Jitter:
    """Stochastic fake: the last frame with random cells flipped to free."""

    name = "jitter"
    stochastic = True
    inputs = ("ogm",)

    def predict(self, batch, horizon, num_samples):
        last = batch["ogm"][:, -1][:, None, None].expand(-1, num_samples, horizon, -1, -1)
        keep = torch.rand(last.shape) > 0.1
        return torch.where(keep, last, torch.zeros(())).contiguous()


@pytest.fixture
def runs(make_store, tmp_path):
    store = make_store({"a": SceneSpec(frames=45), "b": SceneSpec(frames=40)})
    paths = {}
    for model, cfg in ((LastFrame(), EvalConfig()), (AllUnknown(), EvalConfig()),
                       (Jitter(), EvalConfig(samples=3)),
                       (LastFrame(), EvalConfig(max_windows=4, label="last-frame (4 windows)"))):
        name = cfg.label or model.name
        paths[name] = tmp_path / f"{name.replace(' ', '_')}.json"
        evaluate(model, store, cfg, out=paths[name], progress=False)
    return paths


def test_rows_carry_the_results_numbers(runs):
    import json
    rows = leaderboard_rows([runs["last-frame"], runs["all-unknown"], runs["jitter"]])
    assert [r["model"] for r in rows] == ["last-frame", "all-unknown", "jitter"]
    for row, key in zip(rows, ("last-frame", "all-unknown", "jitter")):
        res = json.loads(runs[key].read_text())
        best, mean = res["metrics"]["best_of_k"], res["metrics"]["sample_mean"]
        assert row["IS_5->15"] == best["IS"]["IS_5->15"]["mean"]
        assert row["IS_5->30_se"] == best["IS"]["IS_5->30"]["se"]
        assert row["Acc"] == best["Acc"]["mean"]
        assert row["IS_5->30_sample_mean"] == mean["IS"]["IS_5->30"]["mean"]
        assert row["latency_ms"] == res["latency_ms_per_window"]["median"]
        assert row["windows"] == 11 + 6 and row["scenes"] == 2 and row["inputs"] == "ogm"
        for c in ("occupied", "occluded", "free"):
            assert row[f"IS_5->30_{c}"] == best["IS_parts"][c]["IS_5->30"]["mean"]
            assert row[f"missing_{c}_5->15"] == best["missing_class_rate"][c]["IS_5->15"]
        assert sum(row[f"IS_5->15_{c}"] for c in ("occupied", "occluded", "free")) == \
            pytest.approx(row["IS_5->15"])
    # all-unknown predicts 0.5 everywhere: every frame lacks the occupied and free classes
    assert rows[1]["missing_occupied_5->30"] == rows[1]["missing_free_5->15"] == 1.0
    assert rows[1]["missing_occluded_5->30"] == 0.0
    assert [r["K"] for r in rows] == [1, 1, 3]
    assert [r["params"] for r in rows] == [0, 1234, None]
    # best-of-3 is never worse than the mean over the 3 samples
    assert rows[2]["IS_5->30"] <= rows[2]["IS_5->30_sample_mean"]


def test_sorting_and_markdown(runs):
    rows = leaderboard_rows([runs["all-unknown"], runs["last-frame"]], sort_by="IS_5->30")
    assert rows[0]["IS_5->30"] <= rows[1]["IS_5->30"]
    md = markdown_table(rows).splitlines()
    assert md[0] == ("| model | inputs | protocol | frame | fill | calibration | K | "
                     "samples vary | IS_5->15 | IS_5->30 | Acc | params | latency (ms/window) | "
                     "windows | store |")
    assert len(md) == 4 + 3 + 4 and " ± " in md[2]  # scores, caption, diagnostics
    diag = [line for line in md[7:] if line.startswith("| all-unknown | ")]
    assert len(diag) == 1 and diag[0].endswith("| 100.0 % | 0.0 % | 100.0 % |")
    assert "1.2k" in "\n".join(md)  # all-unknown's 1234 parameters
    with pytest.raises(LeaderboardError, match="cannot sort by 'speed'"):
        leaderboard_rows([runs["last-frame"]], sort_by="speed")


def test_runs_on_other_windows_are_not_mixed(runs, tmp_path):
    with pytest.raises(LeaderboardError, match=r"differ in windows\.sha256.*--allow-mixed"):
        leaderboard_rows([runs["last-frame"], runs["last-frame (4 windows)"]])
    rows = leaderboard_rows([runs["last-frame"], runs["last-frame (4 windows)"]], allow_mixed=True)
    assert [r["windows"] for r in rows] == [17, 4]


def test_write_leaderboard_files(runs, tmp_path):
    csv_path, md_path = write_leaderboard([runs["last-frame"], runs["jitter"]],
                                          tmp_path / "out" / "lb.csv")
    assert md_path == tmp_path / "out" / "lb.md"
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    assert [r["model"] for r in rows] == ["last-frame", "jitter"]
    assert rows[1]["params"] == ""  # unknown parameter count: empty cell, not a made-up number
    assert md_path.read_text().count("\n") == 4 + 3 + 4  # scores, caption, diagnostics
    # the store column: the store's folder name, just before split; the files keep their heads
    assert csv_path.read_bytes().startswith(b"model,inputs,")
    assert md_path.read_bytes().startswith(b"| model | inputs |")
    columns = list(rows[0])
    assert columns[columns.index("store") + 1:] == ["split", "checkpoint_sha256", "results"]
    assert [r["store"] for r in rows] == ["store0.zarr", "store0.zarr"]
    md = md_path.read_text().splitlines()
    assert md[0].endswith("| windows | store |") and md[2].endswith("| store0.zarr |")
    assert [(r["protocol"], r["frame"], r["calibration"]) for r in rows] == \
        [("paper", "ego", "none")] * 2


def test_leaderboard_cli(runs, tmp_path):
    from ogmbench.cli.main import main
    out = tmp_path / "board.csv"
    r = CliRunner().invoke(main, ["leaderboard", str(runs["last-frame"]), str(runs["jitter"]),
                                  "--out", str(out), "--sort-by", "IS_5->30"])
    assert r.exit_code == 0, r.output
    assert out.exists() and out.with_suffix(".md").exists()
    assert "| model | IS_5->15" in r.output
    r = CliRunner().invoke(main, ["leaderboard", str(runs["last-frame"]),
                                  str(runs["last-frame (4 windows)"]), "--out", str(out)])
    assert r.exit_code == 1
    assert r.output.count("\n") == 1 and r.output.startswith("Error: ") and "windows.sha256" in r.output


def variant(path, out, edit):
    """A copy of the results file ``path`` at ``out`` with ``edit(dict)`` applied; read back
    through ``load_results`` so it stays a valid results file."""
    import json

    from ogmbench.evaluation.evaluate import load_results

    data = json.loads(path.read_text())
    edit(data)
    out.write_text(json.dumps(data))
    load_results(out)
    return out


def with_build(path, out, l_occ=0.85, origin_height="ego_from_sensor", source=None):
    """``path`` as if scored on a store built with these options."""
    def edit(data):
        data["store"]["attrs"]["build"] = {
            "fusion": {"l_occ": l_occ, "l_free": -0.4},
            "occupancy": {"ground_origin_height": None, "ground": {"origin_height": origin_height}}}
        if source is not None:
            data["store"]["attrs"]["source"] = source
    return variant(path, out, edit)


def test_the_same_file_twice_is_refused_through_the_cli(runs, tmp_path, monkeypatch):
    from ogmbench.cli.main import main
    monkeypatch.chdir(tmp_path)
    given = runs["last-frame"]
    for twice, said in (([str(given), str(given)], f"{given} is given twice"),
                        ([str(given), "./" + given.name],
                         f"{given} and {given.name} are the same file ({given.resolve()})")):
        for extra in ([], ["--allow-mixed"]):
            r = CliRunner().invoke(main, ["leaderboard", *twice, "--out",
                                          str(tmp_path / "board.csv"), *extra])
            assert r.exit_code == 1, r.output
            assert r.output.count("\n") == 1 and r.output.startswith("Error: "), r.output
            assert said + ": give each results file once" in r.output
    assert not (tmp_path / "board.csv").exists()


def test_copies_of_one_run_and_rows_of_one_label_are_refused(runs, tmp_path):
    import shutil

    copy = tmp_path / "copy.json"
    shutil.copy(runs["last-frame"], copy)
    for allow_mixed in (False, True):
        with pytest.raises(LeaderboardError, match=rf"^{re.escape(str(runs['last-frame']))} and "
                                                   rf"{re.escape(str(copy))} are copies of one "
                                                   r"run \('last-frame'"):
            leaderboard_rows([runs["last-frame"], runs["jitter"], copy], allow_mixed=allow_mixed)
    # another model under the same label: two rows nobody can tell apart
    same_label = variant(runs["all-unknown"], tmp_path / "renamed.json",
                         lambda d: d.update(label="last-frame"))
    for allow_mixed in (False, True):
        with pytest.raises(LeaderboardError) as err:
            leaderboard_rows([runs["last-frame"], same_label], allow_mixed=allow_mixed)
        message = str(err.value)
        assert message.startswith(f"{runs['last-frame']} and {same_label} both name their row "
                                  "'last-frame'") and "--label" in message
        assert "ogmbench evaluate" in message and "\n" not in message


def test_stores_built_with_other_options_are_refused(runs, tmp_path):
    a = with_build(runs["last-frame"], tmp_path / "a.json", l_occ=0.85)
    b = with_build(runs["all-unknown"], tmp_path / "b.json", l_occ=0.9)
    with pytest.raises(LeaderboardError, match=rf"^{re.escape(str(a))} and {re.escape(str(b))} "
                                               r"differ in store\.build\.fusion\.l_occ "
                                               r"\(0\.85 vs 0\.9\): not comparable; pass "
                                               r"--allow-mixed"):
        leaderboard_rows([a, b])
    other_source = with_build(runs["all-unknown"], tmp_path / "c.json", source="nuscenes")
    with pytest.raises(LeaderboardError,
                       match=r"differ in store\.source \('synthetic-test' vs 'nuscenes'\)"):
        leaderboard_rows([a, other_source])
    with pytest.raises(LeaderboardError,
                       match=r"differ in store\.build \(recorded vs not recorded\)"):
        leaderboard_rows([a, runs["all-unknown"]])
    # a store recorded before "ego_from_sensor" was written (the default shown never ran) is
    # built alike (ogmbench.data.build_store.option_differences): no difference, either way round
    old = with_build(runs["all-unknown"], tmp_path / "old.json", origin_height=1.84)
    assert len(leaderboard_rows([a, old])) == len(leaderboard_rows([old, a])) == 2
    # another scene list (here: a scene added to the record) is named too
    more = variant(b, tmp_path / "more.json",
                   lambda d: d["store"]["scenes"].append("scene-extra"))
    notes = []
    leaderboard_rows([a, more], allow_mixed=True, notes=notes.append)
    assert notes == [f"{a} and {more} differ in store.build.fusion.l_occ (0.85 vs 0.9)",
                     f"{a} and {more} differ in store.scenes (2 scenes vs 3 scenes with "
                     "'scene-extra')"]


def test_allow_mixed_writes_the_table_and_lists_every_difference(runs, tmp_path):
    from ogmbench.cli.main import main
    a = with_build(runs["last-frame"], tmp_path / "a.json", l_occ=0.85)
    b = with_build(runs["all-unknown"], tmp_path / "b.json", l_occ=0.9, source="nuscenes")
    c = with_build(runs["last-frame (4 windows)"], tmp_path / "c.json", l_occ=0.85)
    out = tmp_path / "board.csv"
    r = CliRunner().invoke(main, ["leaderboard", str(a), str(b), str(c), "--out", str(out)])
    assert r.exit_code == 1 and r.output.count("\n") == 1 and "store.source" in r.output
    r = CliRunner().invoke(main, ["leaderboard", str(a), str(b), str(c), "--out", str(out),
                                  "--allow-mixed"])
    assert r.exit_code == 0, r.output
    assert r.stderr.splitlines() == [
        f"note: {a} and {b} differ in store.source ('synthetic-test' vs 'nuscenes')",
        f"note: {a} and {b} differ in store.build.fusion.l_occ (0.85 vs 0.9)",
        f"note: {a} and {c} differ in windows.sha256 ({runs_sha(a)!r} vs {runs_sha(c)!r})"]
    with open(out) as f:
        assert [row["model"] for row in csv.DictReader(f)] == [
            "last-frame", "all-unknown", "last-frame (4 windows)"]


def runs_sha(path):
    import json
    return json.loads(path.read_text())["windows"]["sha256"]


def test_unknown_files_are_refused(tmp_path):
    other = tmp_path / "other.json"
    other.write_text('{"metrics": {}}')
    with pytest.raises(ResultsFormatError, match="not an ogmbench results file"):
        leaderboard_rows([other])
    with pytest.raises(ResultsFormatError, match="not found"):
        leaderboard_rows([tmp_path / "missing.json"])
    with pytest.raises(LeaderboardError, match="no results"):
        leaderboard_rows([])


def test_labels_are_escaped_and_the_inputs_column_marks_ego_motion(make_store, tmp_path):
    class EgoAware(LastFrame):
        name = "ego-aware"
        inputs = ("ogm", "ego_pose")

    store = make_store({"a": SceneSpec(frames=40)})
    paths = [tmp_path / "a.json", tmp_path / "b.json"]
    evaluate(LastFrame(), store, EvalConfig(label="two\nlines | *bold* <b>"), out=paths[0],
             progress=False)
    evaluate(EgoAware(), store, EvalConfig(), out=paths[1], progress=False)
    _, md_path = write_leaderboard(paths, tmp_path / "lb.csv")
    lines = md_path.read_text().splitlines()
    assert lines[2].startswith("| two lines \\| \\*bold\\* \\<b\\> | ogm | ")
    assert lines[3].startswith("| ego-aware | ogm+ego_pose | ")
    # every table row has as many cells as its header: no label broke a row
    for table in (lines[0:4], lines[7:11]):
        widths = {len(re.split(r"(?<!\\)\|", line)) for line in table}
        assert len(widths) == 1, table
    with open(tmp_path / "lb.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows[0]["model"] == "two\nlines | *bold* <b>"  # the CSV keeps the label as given
    assert rows[1]["inputs"] == "ogm+ego_pose"


def test_leaderboard_run_scores_models_on_the_same_windows_and_skips_unweighted(make_store,
                                                                                 tmp_path,
                                                                                 monkeypatch):
    import json

    from ogmbench.models import registry as forecaster
    from leaderboard_run import run_leaderboard
    from ogmbench.evaluation.evaluate import read_results

    # as an installation that ships no weights (prednet's shipped ones are for 128x128 grids)
    monkeypatch.setattr(forecaster, "shipped_checkpoint", lambda name, protocol=None: None)

    store = make_store({"t0": SceneSpec(frames=45, split="test"),
                        "t1": SceneSpec(frames=40, split="test")})
    summary = run_leaderboard(str(store.path), tmp_path / "lb", stride=5,
                              models=["cv-warp", "last-frame", "prednet"], progress=False)
    runs = summary["runs"]
    assert "no checkpoint" in runs["prednet"]["skipped"]
    assert runs["last-frame"]["wall_s"] >= 0 and "load_1min_before" in runs["cv-warp"]
    windows = [read_results(tmp_path / "lb" / f"{m}.json")["windows"]
               for m in ("last-frame", "cv-warp")]
    assert windows[0] == windows[1] and windows[0]["count"] == 5  # starts 0,5,10 and 0,5
    rows = list(csv.DictReader(open(tmp_path / "lb" / "leaderboard.csv")))
    assert [r["model"] for r in rows] == ["last-frame", "cv-warp"]
    assert json.loads((tmp_path / "lb" / "runs.json").read_text())["stride"] == 5


def test_leaderboard_run_plans_one_row_per_shipped_protocol(monkeypatch):
    import leaderboard_run
    from ogmbench.models.registry import ShippedCheckpoint

    def shipped(name, protocol=None):   # simvp ships a compensated default and a paper variant
        files = {"simvp": {None: "simvp.safetensors", "compensated": "simvp.safetensors",
                           "paper": "simvp-paper.safetensors"},
                 "prednet": {None: "prednet.safetensors", "paper": "prednet.safetensors"}}
        path = files.get(name, {}).get(protocol)
        return None if path is None else ShippedCheckpoint(name, Path(path), "0" * 64, {})

    monkeypatch.setattr(leaderboard_run, "shipped_checkpoint", shipped)
    rows = leaderboard_run.plan_rows(["simvp", "prednet", "last-frame"], {})
    assert [(r.label, r.model, r.protocol) for r in rows] == [
        ("last-frame", "last-frame", None), ("prednet", "prednet", None),
        ("simvp", "simvp", None), ("simvp (paper)", "simvp", "paper")]


def test_runs_on_two_stores_make_one_section_per_store(runs, make_store, tmp_path):
    """The same labels on another store are rows of its own section; a protocol difference
    across stores is still refused."""
    other = make_store({"c": SceneSpec(frames=50)})
    last, stride2 = tmp_path / "other-last.json", tmp_path / "other-stride2.json"
    evaluate(LastFrame(), other, EvalConfig(), out=last, progress=False)
    evaluate(LastFrame(), other, EvalConfig(stride=2, label="s2"), out=stride2, progress=False)
    rows = leaderboard_rows([runs["last-frame"], last, runs["all-unknown"]])
    assert [(r["model"], r["store"]) for r in rows] == [
        ("last-frame", "store0.zarr"), ("all-unknown", "store0.zarr"),
        ("last-frame", "store1.zarr")]
    md = markdown_table(rows)
    first, second = md.index("## store0.zarr, test split"), md.index("## store1.zarr, test split")
    assert first < second and md.count("| model | inputs |") == 2
    assert "all-unknown" not in md[second:]
    with pytest.raises(LeaderboardError, match="protocol.stride"):
        leaderboard_rows([runs["last-frame"], stride2])
    # the two-store table is the leaderboard's own: written again over itself, not refused
    out = tmp_path / "lb" / "leaderboard.csv"
    for _ in range(2):
        write_leaderboard([runs["last-frame"], last], out)
    assert out.with_suffix(".md").read_text().startswith("## store0.zarr, test split")
    notes = tmp_path / "notes.md"
    notes.write_text("## my notes\n\nnot a table\n")
    with pytest.raises(OutputError, match="left alone"):
        write_leaderboard([runs["last-frame"], last], tmp_path / "lb2.csv", notes)
    fewer = tmp_path / "other-fewer.json"
    evaluate(LastFrame(), other, EvalConfig(max_windows=2), out=fewer, progress=False)
    with pytest.raises(LeaderboardError, match="both name their row 'last-frame'"):
        leaderboard_rows([runs["last-frame"], last, fewer], allow_mixed=True)


def test_learned_part_is_the_paired_difference_on_the_same_windows(runs):
    """scripts/learned_part.py: model - reference per window, averaged; the bootstrap SE of a
    run against itself is 0; runs on other windows are refused."""
    import numpy as np
    from learned_part import paired_difference

    from ogmbench.evaluation.evaluate import load_results

    last, unknown = load_results(runs["last-frame"]), load_results(runs["all-unknown"])
    mean, se = paired_difference(unknown, last, "IS_5->30_best")
    want = np.mean(np.subtract(unknown.per_window["IS_5->30_best"],
                               last.per_window["IS_5->30_best"]))
    assert mean == pytest.approx(want) and mean != 0 and se > 0
    assert paired_difference(last, last, "IS_5->15_best") == (0.0, 0.0)
    with pytest.raises(ValueError, match="other windows"):
        paired_difference(load_results(runs["last-frame (4 windows)"]), last, "IS_5->30_best")


def test_learned_part_wide_table_puts_each_reference_side_by_side(runs):
    from learned_part import paired_difference, wide_table

    from ogmbench.evaluation.evaluate import load_results

    folder = Path(runs["last-frame"]).parent
    last, unknown = Path(runs["last-frame"]).stem, Path(runs["all-unknown"]).stem
    md = wide_table({"s": folder}, [last, unknown], [unknown], ["ΔIS_5->30"]).splitlines()
    assert md[0] == "| store | model | ΔIS_5->30 vs last-frame | ΔIS_5->30 vs all-unknown |"
    mean, se = paired_difference(load_results(runs["all-unknown"]),
                                 load_results(runs["last-frame"]), "IS_5->30_best")
    assert md[2] == f"| s | all-unknown | {mean:+.2f} ± {se:.2f} | +0.00 ± 0.00 |"
    with pytest.raises(SystemExit, match="unknown column"):
        wide_table({"s": folder}, [last], [unknown], ["IS"])
