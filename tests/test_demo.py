"""The main job end to end: simulate -> build-grids -> evaluate -> leaderboard -> figures."""
from __future__ import annotations

import csv

import numpy as np
from click.testing import CliRunner

from ogmbench.cli.main import main
from ogmbench.data.store import OgmStore, uint8_to_probability
from ogmbench.evaluation import metrics


def test_built_store_evaluates_to_a_leaderboard_row_equal_to_a_direct_computation(
        sim_nuscenes_store, tmp_path):
    runner = CliRunner()
    results = tmp_path / "last-frame.json"
    out = runner.invoke(main, ["evaluate", "--model", "last-frame", "--store",
                               str(sim_nuscenes_store), "--split", "test", "--out", str(results),
                               "--no-progress"])
    assert out.exit_code == 0, out.output
    board = tmp_path / "board.csv"
    assert runner.invoke(main, ["leaderboard", str(results), "--out", str(board)]).exit_code == 0
    with open(board) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1
    row = rows[0]
    # Direct: every 35-frame window of the test scene(s), prediction = last past frame.
    store = OgmStore.open(sim_nuscenes_store)
    per15, per30, acc = [], [], []
    for name in store.scene_names(split="test"):
        ogm = uint8_to_probability(store.scene(name).ogm[:])
        for s in range(len(ogm) - 35 + 1):
            truth = ogm[s + 5:s + 35]
            pred = np.repeat(ogm[s + 4][None], 30, axis=0)
            is_ = metrics.image_similarity(pred, truth)
            per15.append(is_[:15].mean())
            per30.append(is_.mean())
            acc.append(metrics.occupied_accuracy(pred[-1], truth[-1]))
    assert int(row["windows"]) == len(per30) > 0
    assert abs(float(row["IS_5->15"]) - np.mean(per15)) < 1e-9 * max(1, np.mean(per15))
    assert abs(float(row["IS_5->30"]) - np.mean(per30)) < 1e-9 * max(1, np.mean(per30))
    assert abs(float(row["Acc"]) - np.nanmean(acc)) < 1e-9


def test_demo_writes_everything_into_one_folder(tmp_path):
    out = tmp_path / "demo"
    r = CliRunner().invoke(main, ["demo", "--out", str(out), "--scenes", "2", "--seconds", "5",
                                  "--seed", "2", "--max-windows", "6", "--no-progress"])
    assert r.exit_code == 0, r.output
    with open(out / "leaderboard.csv") as f:
        rows = list(csv.DictReader(f))
    from ogmbench.models.registry import available_forecasters, shipped_checkpoint
    shipped = sorted(n for n in available_forecasters() if shipped_checkpoint(n) is not None)
    training_free = ["cv-agents", "cv-warp", "flow-warp"]
    assert [row["model"] for row in rows] == ["last-frame", *sorted([*training_free, *shipped])]
    by_name = {row["model"]: row for row in rows}
    assert [by_name[n]["inputs"] for n in ("last-frame", "cv-warp", "flow-warp", "cv-agents")] == \
        ["ogm", "ogm+ego_pose", "ogm+ego_pose", "ogm+ego_pose+past_boxes"]
    # every row on the same windows: all of them (capped at 6), or every 5th when a learned
    # model is scored
    assert {row["windows"] for row in rows} == {"6" if not shipped else "4"}
    if shipped:
        assert "every model scored on every 5th test window" in r.output
    board = (out / "leaderboard.md").read_text()
    assert board.count("| last-frame | ogm |") == 1 and board.count("| cv-warp | ogm+ego_pose |") == 1
    figures = sorted(p.name for p in (out / "figures").iterdir())
    assert "is_vs_horizon.png" in figures and any(f.endswith(".gif") for f in figures)
    assert "motion_fields.png" in figures      # cv-agents' and flow-warp's fields, and the truth
    assert (out / "results" / "last-frame.json").is_file()
    assert (out / "results" / "cv-warp.json").is_file() and "cv-warp_predictions.png" in figures
    for path in (out / "figures").iterdir():
        assert path.stat().st_size > 1000
    assert "leaderboard:" in r.output and "done in" in r.output
    assert "one-time compilation (numba, cached for later runs): " in r.output
    # learned models without a shipped or given checkpoint are skipped and said so, never
    # scored on random weights
    for name in available_forecasters():
        if name not in ("last-frame", *training_free) and shipped_checkpoint(name) is None:
            assert f"note: {name}: skipped (no shipped checkpoint" in r.output
