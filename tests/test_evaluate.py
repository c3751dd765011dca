"""The evaluator: best-of-K, leakage, bootstrap errors, missing classes, end to end through the
CLI, and bad input. (Its speed is measured by ``ogmbench bench evaluation``, not here.)"""
from __future__ import annotations

import csv
import json
import re

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from conftest import SceneSpec

from ogmbench.data.store import uint8_to_probability
from ogmbench.evaluation import metrics
from ogmbench.evaluation.evaluate import (EvalConfig, ResultsFormatError, evaluate, evaluate_model,
                                          load_results, missing_classes, read_results,
                                          score_frames,
                                          scene_bootstrap_se)
from ogmbench.grid import GridSpec
from ogmbench.models.registry import ForecasterError, save_checkpoint
from ogmbench.models.windows import WindowDataset
from baselines.last_frame import LastFrame

LEADERBOARD_COLUMNS = [
    "model", "inputs", "protocol", "frame", "fill", "calibration", "samples_vary",
    "IS_5->15", "IS_5->15_se", "IS_5->30", "IS_5->30_se", "Acc", "Acc_se",
    "params", "latency_ms", "windows", "scenes", "K", "latency_p90_ms", "Acc_windows",
    "Acc_left_out", "IS_5->15_sample_mean", "IS_5->30_sample_mean", "Acc_sample_mean",
    *[f"IS_5->{h}_{c}" for h in (15, 30) for c in ("occupied", "occluded", "free")],
    *[f"missing_{c}_5->{h}" for h in (15, 30) for c in ("occupied", "occluded", "free")],
    *[c for h in (15, 30) for c in (f"MAR_5->{h}", f"MAR_5->{h}_se", f"MAR_slow_5->{h}",
                                    f"MAR_fast_5->{h}", f"recall_static_5->{h}",
                                    f"agent_cell_recall_5->{h}", f"static_cell_recall_5->{h}")],
    "moving_agents_scored",
    *[f"{side}_{g}_{stat}" for side in ("disp_err", "zero_motion_err")
      for g in ("static", "slow", "fast") for stat in ("mean", "median")],
    "stochastic", "store", "split", "checkpoint_sha256", "results"]


def _cli():
    from ogmbench.cli.main import main
    return main


def _frame_index(store):
    """timestamp -> (scene, frame) over the whole store (scenes have disjoint times)."""
    where = {}
    for name in store.scene_names(None):
        for t, ts in enumerate(np.asarray(store.scene(name).timestamp_us[:]).tolist()):
            where[ts] = (name, t)
    return where


def _truth(store, scene, start, past=5, future=30):
    return uint8_to_probability(np.asarray(store.scene(scene).ogm[start + past:start + past + future]))


def _se(v):
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return v.std(ddof=1) / np.sqrt(len(v))


def _bootstrap_se_brute_force(values, scenes, resamples, seed):
    """The scene bootstrap written out loop by loop (the protocol of docs/evaluation.md):
    resample S scene names with replacement, pool their windows, take the mean."""
    values = np.asarray(values, dtype=float)
    names = sorted(set(scenes))
    by_scene = {n: values[[i for i, s in enumerate(scenes) if s == n]] for n in names}
    draws = np.random.default_rng(seed).integers(0, len(names), size=(resamples, len(names)))
    means = []
    for row in draws:
        pooled = np.concatenate([by_scene[names[j]] for j in row])
        pooled = pooled[np.isfinite(pooled)]
        if len(pooled):
            means.append(pooled.mean())
    return np.std(means, ddof=1)


class OracleSampler:
    """Stochastic fake whose samples are known: for the window starting at frame s, sample
    ``s % K`` is the true future read straight from the store (a test-only cheat, so the best
    sample is known), every other sample k is the truth shifted right by 2(k+1) cells."""

    name = "oracle-sampler"
    stochastic = True
    inputs = ("ogm",)

    def __init__(self, store):
        self.store = store
        self.where = _frame_index(store)

    def samples(self, scene, start, horizon, k):
        truth = _truth(self.store, scene, start, future=horizon)
        out = np.stack([truth if j == start % k else np.roll(truth, 2 * (j + 1), axis=-1)
                        for j in range(k)])
        return out.astype(np.float32)

    def predict(self, batch, horizon, num_samples):
        preds = []
        for ts in batch["timestamp_us"][:, 0].tolist():
            scene, start = self.where[ts]
            preds.append(self.samples(scene, start, horizon, num_samples))
        return torch.from_numpy(np.stack(preds))


def test_best_of_k_picks_the_known_best_sample_and_reports_the_sample_mean(make_store):
    store = make_store({"a": SceneSpec(frames=47), "b": SceneSpec(frames=40)})
    model = OracleSampler(store)
    k = 4
    res = evaluate(model, store, EvalConfig(samples=k, batch_size=5), progress=False)
    pw = res.per_window
    windows = list(zip(pw["scene"], pw["start"]))
    assert windows == [("a", s) for s in range(13)] + [("b", s) for s in range(6)]
    assert res.protocol.K == k
    # the truth sample wins in every window, and its index differs between windows
    assert pw["best_sample"] == [s % k for _, s in windows]
    assert len(set(pw["best_sample"])) == k
    # direct computation with the metric functions
    best15, best30, mean15, mean30, acc_best, acc_mean = [], [], [], [], [], []
    for scene, start in windows:
        truth = _truth(store, scene, start)
        samples = model.samples(scene, start, 30, k)
        is_ = np.stack([metrics.image_similarity(s, truth) for s in samples])  # (K, 30)
        acc = np.array([metrics.occupied_accuracy(s[29], truth[29]) for s in samples])
        j = start % k
        assert np.argmin(is_.mean(axis=1)) == j
        best15.append(is_[j, :15].mean()), best30.append(is_[j].mean())
        mean15.append(is_[:, :15].mean()), mean30.append(is_.mean())
        acc_best.append(acc[j]), acc_mean.append(acc.mean())
    best, mean = res.metrics.best_of_k, res.metrics.sample_mean
    np.testing.assert_allclose(pw["IS_5->30_best"], best30)
    np.testing.assert_allclose(pw["IS_5->30_sample_mean"], mean30)
    np.testing.assert_allclose(best.IS["IS_5->15"].mean, np.mean(best15))
    np.testing.assert_allclose(best.IS["IS_5->30"].mean, np.mean(best30))
    np.testing.assert_allclose(best.IS["IS_5->30"].se_iid, _se(best30))
    scenes = [s for s, _ in windows]
    np.testing.assert_allclose(best.IS["IS_5->30"].se,
                               _bootstrap_se_brute_force(best30, scenes, 1000, 0), rtol=1e-10)
    assert best.IS["IS_5->30"].scenes == 2
    np.testing.assert_allclose(mean.IS["IS_5->15"].mean, np.mean(mean15))
    np.testing.assert_allclose(mean.IS["IS_5->30"].mean, np.mean(mean30))
    np.testing.assert_allclose(best.Acc.mean, np.mean(acc_best))
    np.testing.assert_allclose(mean.Acc.mean, np.mean(acc_mean))
    assert best.Acc.mean == pytest.approx(1.0)  # the truth sample has every occupied cell
    assert mean.IS["IS_5->30"].mean > best.IS["IS_5->30"].mean
    # per-class parts add up to the total, per frame and in the horizon means
    parts = best.IS_parts
    total = sum(parts[c]["IS_5->30"].mean for c in ("occupied", "occluded", "free"))
    assert total == pytest.approx(best.IS["IS_5->30"].mean)
    assert np.mean(best.IS_per_frame.mean) == pytest.approx(best.IS["IS_5->30"].mean)


class Spy:
    """Deterministic fake that records everything it is handed."""

    name = "spy"
    stochastic = False
    inputs = ("ogm", "camera", "map", "ego_pose")

    def __init__(self):
        self.batches = []

    def predict(self, batch, horizon, num_samples):
        self.batches.append({k: v.clone() for k, v in batch.items()})
        last = batch["ogm"][:, -1]
        return last[:, None, None].expand(-1, 1, horizon, -1, -1).contiguous()


def test_the_model_never_sees_a_future_frame(make_store):
    store = make_store({"a": SceneSpec(frames=50, jitter_us=10_000),
                        "b": SceneSpec(frames=45, gaps_after=(3,))}, camera=True, map=True)
    spy = Spy()
    res = evaluate(spy, store, EvalConfig(batch_size=4), progress=False)
    where = _frame_index(store)
    seen = []
    for batch in spy.batches:
        assert set(batch) == {"ogm", "timestamp_us", "camera", "map", "ego_pose"}
        assert batch["ogm"].shape[1] == 5
        for i, ts in enumerate(batch["timestamp_us"].tolist()):
            scene, start = where[ts[0]]
            full_ts = np.asarray(store.scene(scene).timestamp_us[:])
            first_future = full_ts[start + 5]
            assert max(ts) < first_future  # nothing at or after the first future frame
            assert ts == full_ts[start:start + 5].tolist()
            # camera and map pixels encode their frame index: past frames only
            assert batch["camera"][i, :, 0, 0, 0, 0].tolist() == list(range(start, start + 5))
            assert batch["map"][i, :, 0, 0, 0].tolist() == list(range(start, start + 5))
            # ego poses: the synthetic ego drives 1 m per frame along x, so past frame j sits at
            # x = j - 4 in the last past frame; any future pose would have x > 0
            pose = store.scene(scene).ego_pose
            expected = np.asarray(pose[start:start + 5])[:, 0, 3] - np.asarray(pose[start + 4])[0, 3]
            np.testing.assert_array_equal(batch["ego_pose"][i, :, 0].numpy(), expected)
            assert expected.tolist() == [-4, -3, -2, -1, 0]
            assert float(batch["ego_pose"][i, :, 0].max()) == 0.0
            np.testing.assert_array_equal(batch["ego_pose"][i, :, 1:].numpy(), 0.0)
            raw = uint8_to_probability(np.asarray(store.scene(scene).ogm[start:start + 5]))
            assert np.array_equal(batch["ogm"][i].numpy(), raw)
            seen.append((scene, start))
    assert seen == list(zip(res.per_window["scene"], res.per_window["start"]))
    assert len(seen) == 16 + 7  # a: 50 - 35 + 1; b: the gap after frame 3 leaves a 41-frame run


def test_the_evaluator_refuses_a_window_whose_past_reaches_its_future(make_store, monkeypatch):
    store = make_store({"a": SceneSpec(frames=40)})
    original = WindowDataset.read_batch

    def leaky(self, indices):
        batch = original(self, indices)
        batch["past"]["timestamp_us"] += 500_000  # claims frames of the future
        return batch

    monkeypatch.setattr(WindowDataset, "read_batch", leaky)
    with pytest.raises(RuntimeError, match="past overlaps its future"):
        evaluate(LastFrame(), store, EvalConfig(), progress=False)


def test_predictions_that_break_the_protocol_are_errors(make_store):
    store = make_store({"a": SceneSpec(frames=40)})

    class WrongShape(LastFrame):
        name = "wrong-shape"

        def predict(self, batch, horizon, num_samples=1):
            return super().predict(batch, horizon - 1, num_samples)

    class OutOfRange(LastFrame):
        name = "out-of-range"

        def predict(self, batch, horizon, num_samples=1):
            return super().predict(batch, horizon, num_samples) * 3.0

    class NotFinite(LastFrame):
        name = "not-finite"

        def predict(self, batch, horizon, num_samples=1):
            pred = super().predict(batch, horizon, num_samples).clone()
            pred[-1, 0, -1, 3, 4] = float("nan")     # one cell of the last frame of a batch
            return pred

    class JustOver(LastFrame):   # rounding beyond [0, 1] by < 1e-6 classes as 0 and 1 would
        name = "just-over"

        def predict(self, batch, horizon, num_samples=1):
            pred = super().predict(batch, horizon, num_samples)
            return torch.where(pred > 0.5, pred + 5e-7, pred - 5e-7)

    with pytest.raises(ForecasterError, match=r"shape \(4, 1, 29, 32, 32\).*\(4, 1, 30, 32, 32\)"):
        evaluate(WrongShape(), store, EvalConfig(batch_size=4), progress=False)
    with pytest.raises(ForecasterError, match="outside \\[0, 1\\]"):
        evaluate(OutOfRange(), store, EvalConfig(), progress=False)
    with pytest.raises(ForecasterError, match="not finite"):
        evaluate(NotFinite(), store, EvalConfig(), progress=False)
    config = EvalConfig(bootstrap_resamples=10)
    over = evaluate(JustOver(), store, config, progress=False).metrics.best_of_k
    exact = evaluate(LastFrame(), store, config, progress=False).metrics.best_of_k
    assert over.IS["IS_5->30"].mean == exact.IS["IS_5->30"].mean and over.Acc.mean == exact.Acc.mean


class NoisySampler:
    """Stochastic fake drawing from torch's RNG."""

    name = "noisy"
    stochastic = True
    inputs = ("ogm",)

    def predict(self, batch, horizon, num_samples):
        b, _, h, w = batch["ogm"].shape
        return torch.rand(b, num_samples, horizon, h, w)


def test_seed_makes_stochastic_runs_repeatable(make_store):
    store = make_store({"a": SceneSpec(frames=38)})
    runs = [evaluate(NoisySampler(), store, EvalConfig(samples=3, seed=s), progress=False)
            for s in (7, 7, 8)]
    key = lambda r: r.per_window["sample_scores"]  # noqa: E731
    assert key(runs[0]) == key(runs[1])
    assert key(runs[0]) != key(runs[2])


def test_results_record_what_reproduces_the_run(make_store, tmp_path):
    store = make_store({"a": SceneSpec(frames=40), "t": SceneSpec(frames=40, split="train")})
    ckpt = tmp_path / "lf.safetensors"
    digest = save_checkpoint(ckpt, LastFrame(), store.grid)
    out = evaluate_model("last-frame", store.path, EvalConfig(max_windows=3, seed=5),
                         checkpoint=ckpt, out=tmp_path / "r.json", progress=False)
    assert load_results(out).model.checkpoint_sha256 == digest  # the typed view of the file
    res = read_results(out)
    assert res["format_version"] == 3 and res["format"] == "ogmbench-results"
    assert res["model"]["name"] == "last-frame" and res["model"]["parameters"] == 0
    assert res["model"]["checkpoint_sha256"] == digest
    assert res["store"]["path"] == str(store.path.resolve())
    assert res["store"]["attrs"]["source"] == "synthetic-test"
    assert res["store"]["scenes"] == ["a"]
    assert res["split"] == "test" and res["windows"]["count"] == 3
    p = res["protocol"]
    assert (p["K"], p["seed"], p["occupied_threshold"], p["free_threshold"],
            p["empty_class_rule"], p["past"], p["future"]) == (1, 5, 0.85, 0.2, "reference", 5, 30)
    assert res["ogmbench_version"] and res["machine"]["cpu_count"] >= 1
    lat = res["latency_ms_per_window"]
    assert 0 < lat["median"] <= lat["p90"]
    assert len(res["windows"]["sha256"]) == 64


def test_end_to_end_last_frame_through_the_cli(make_store, tmp_path):
    """tiny store -> `ogmbench evaluate` -> `ogmbench leaderboard` -> CSV equal to a direct
    computation with the metric functions."""
    store = make_store({"a": SceneSpec(frames=44), "b": SceneSpec(frames=40),
                        "empty": SceneSpec(frames=37, occupied=False),
                        "t": SceneSpec(frames=40, split="train")})
    runner = CliRunner()
    results = tmp_path / "last_frame.json"
    r = runner.invoke(_cli(), ["evaluate", "--model", "last-frame", "--store", str(store.path),
                               "--batch-size", "4", "--out", str(results), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert re.search(r"evaluated 19 windows x 30 frames in [\d.]+ s", r.output)
    lb = tmp_path / "board.csv"
    r = runner.invoke(_cli(), ["leaderboard", str(results), "--out", str(lb)])
    assert r.exit_code == 0, r.output
    with open(lb) as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert reader.fieldnames == LEADERBOARD_COLUMNS
    assert len(rows) == 1
    row = rows[0]
    # direct computation: windows a@0..9, b@0..5, empty@0..2; prediction = last past frame
    per15, per30, acc, scenes = [], [], [], []
    for scene, n in (("a", 10), ("b", 6), ("empty", 3)):
        ogm = uint8_to_probability(np.asarray(store.scene(scene).ogm[:]))
        for s in range(n):
            truth = ogm[s + 5:s + 35]
            pred = np.repeat(ogm[s + 4][None], 30, axis=0)
            is_ = metrics.image_similarity(pred, truth)
            per15.append(is_[:15].mean()), per30.append(is_.mean())
            acc.append(metrics.occupied_accuracy(pred[29], truth[29]))
            scenes.append(scene)
    acc = np.asarray(acc, dtype=float)
    assert int(row["windows"]) == 19 and int(row["K"]) == 1 and int(row["params"]) == 0
    assert row["model"] == "last-frame" and row["stochastic"] == "False" and row["split"] == "test"
    assert float(row["IS_5->15"]) == pytest.approx(np.mean(per15), rel=1e-12)
    boot = lambda v: _bootstrap_se_brute_force(v, scenes, 1000, 0)  # noqa: E731
    assert float(row["IS_5->15_se"]) == pytest.approx(boot(per15), rel=1e-9)
    assert float(row["IS_5->30"]) == pytest.approx(np.mean(per30), rel=1e-12)
    assert float(row["IS_5->30_se"]) == pytest.approx(boot(per30), rel=1e-9)
    assert float(row["Acc"]) == pytest.approx(np.nanmean(acc), rel=1e-12)
    assert float(row["Acc_se"]) == pytest.approx(boot(acc), rel=1e-9)  # NaN windows left out
    assert int(row["scenes"]) == 3 and row["inputs"] == "ogm"
    # the 3 windows of the scene without occupied cells are left out of Acc, and counted
    assert np.isnan(acc).sum() == 3
    assert int(row["Acc_windows"]) == 16 and int(row["Acc_left_out"]) == 3
    assert float(row["latency_ms"]) > 0
    md = lb.with_suffix(".md").read_text().splitlines()
    assert md[0].startswith("| model | inputs | protocol | frame | fill | calibration | K |")
    assert md[2].startswith("| last-frame | ogm | ")
    assert sum(line.startswith("| last-frame |") for line in md) == 2  # scores and diagnostics


# --------------------------------------------------------------------------------------------
# Bad input: one line, non-zero exit, no traceback
# --------------------------------------------------------------------------------------------

def _one_line_error(result, pattern: str) -> None:
    assert result.exit_code != 0
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1, result.output
    assert lines[0].startswith("Error: ") and "Traceback" not in result.output
    assert re.search(pattern, lines[0]), lines[0]


def test_bad_input_store_without_the_split(make_store, tmp_path):
    store = make_store({"a": SceneSpec(frames=40, split="train")})
    r = CliRunner().invoke(_cli(), ["evaluate", "--model", "last-frame", "--store", str(store.path),
                                    "--split", "test", "--out", str(tmp_path / "r.json")])
    _one_line_error(r, r"no complete scene of split 'test' \(complete scenes by split: train \(1\)\)")


def test_bad_input_not_a_store(tmp_path):
    r = CliRunner().invoke(_cli(), ["evaluate", "--model", "last-frame", "--store",
                                    str(tmp_path / "nothing.zarr")])
    _one_line_error(r, "not an ogmbench store")


def test_bad_input_unknown_model_lists_known_ones(make_store):
    store = make_store({"a": SceneSpec(frames=40)})
    r = CliRunner().invoke(_cli(), ["evaluate", "--model", "lorp", "--store", str(store.path)])
    _one_line_error(r, r"unknown model 'lorp'; installed forecasters: .*last-frame")


def test_bad_input_checkpoint_of_another_model_or_grid(make_store, tmp_path):
    store = make_store({"a": SceneSpec(frames=40)})

    class Other(torch.nn.Module):
        name = "other-model"

        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(3))

    other = tmp_path / "other.safetensors"
    save_checkpoint(other, Other(), store.grid)
    wrong_grid = tmp_path / "lf_64.pt"
    save_checkpoint(wrong_grid, LastFrame(), GridSpec(64, 64, 0.5))
    base = ["evaluate", "--model", "last-frame", "--store", str(store.path), "--out",
            str(tmp_path / "r.json"), "--checkpoint"]
    _one_line_error(CliRunner().invoke(_cli(), base + [str(other)]),
                    "belongs to model 'other-model', not 'last-frame'")
    _one_line_error(CliRunner().invoke(_cli(), base + [str(wrong_grid)]),
                    "trained on a 64x64 cells at 0.5 m grid; the store has a 32x32")
    assert not (tmp_path / "r.json").exists()


def test_bad_input_results_of_an_older_format(make_store, tmp_path):
    store = make_store({"a": SceneSpec(frames=36)})
    good = tmp_path / "good.json"
    evaluate(LastFrame(), store, EvalConfig(), out=good, progress=False)
    old = json.loads(good.read_text())
    old["format_version"] = 0
    old_path = tmp_path / "old.json"
    old_path.write_text(json.dumps(old))
    with pytest.raises(ResultsFormatError):
        read_results(old_path)
    for cmd in (["leaderboard", str(good), str(old_path), "--out", str(tmp_path / "lb.csv")],
                ["plot", str(old_path), "--out", str(tmp_path / "p.png")],
                ["visualize", "--results", str(old_path), "--out", str(tmp_path / "v.png")]):
        _one_line_error(CliRunner().invoke(_cli(), cmd),
                        r"old\.json: results format version 0; this ogmbench .* reads versions 2, 3")
    junk = tmp_path / "junk.json"
    junk.write_text("{not json")
    _one_line_error(CliRunner().invoke(_cli(), ["leaderboard", str(junk)]), "not a JSON results file")


# --------------------------------------------------------------------------------------------
# Standard errors, missing classes, results checks
# --------------------------------------------------------------------------------------------

def test_scene_bootstrap_equals_a_loop_over_resamples_and_the_exact_bootstrap():
    rng = np.random.default_rng(1)
    scenes = ["c"] * 7 + ["a"] * 3 + ["b"] * 12 + ["d"] * 5
    values = rng.normal(size=len(scenes)) + np.array([{"a": 0, "b": 2, "c": -1, "d": 5}[s]
                                                      for s in scenes])
    values[[2, 15]] = np.nan  # left out, as Acc's windows without occupied truth
    got = scene_bootstrap_se(values, scenes, resamples=500, seed=9)
    assert got == pytest.approx(_bootstrap_se_brute_force(values, scenes, 500, 9), rel=1e-12)
    assert got == scene_bootstrap_se(values, scenes, resamples=500, seed=9)  # deterministic
    assert got != scene_bootstrap_se(values, scenes, resamples=500, seed=10)
    # columns are bootstrapped independently with the same draws
    both = scene_bootstrap_se(np.stack([values, 2 * values], axis=1), scenes, 500, 9)
    np.testing.assert_allclose(both, [got, 2 * got], rtol=1e-12)
    # the Monte-Carlo SE approaches the exact bootstrap SE: all 4^4 equally likely resamples
    import itertools
    names = sorted(set(scenes))
    by = {n: values[[i for i, s in enumerate(scenes) if s == n]] for n in names}
    means = []
    for pick in itertools.product(names, repeat=len(names)):
        pooled = np.concatenate([by[n] for n in pick])
        means.append(np.nanmean(pooled))
    exact = np.std(means)  # the bootstrap distribution itself (ddof 0)
    assert scene_bootstrap_se(values, scenes, resamples=20000, seed=0) == pytest.approx(exact, rel=0.03)
    assert scene_bootstrap_se(values, ["one"] * len(values)) is None  # one scene: undefined


def test_bootstrap_se_is_larger_than_the_iid_one_for_correlated_windows(make_store):
    """Overlapping windows of one scene have near-equal scores: the per-window SE understates
    the spread between scenes, the scene bootstrap does not."""
    store = make_store({f"s{i}": SceneSpec(frames=60) for i in range(4)})
    res = evaluate(LastFrame(), store, EvalConfig(), progress=False)
    stat = res.metrics.best_of_k.IS["IS_5->30"]
    assert stat.scenes == 4 and stat.n == 4 * 26
    assert stat.se > stat.se_iid
    per = np.asarray(res.per_window["IS_5->30_best"])
    assert stat.se == pytest.approx(
        _bootstrap_se_brute_force(per, res.per_window["scene"], 1000, 0), rel=1e-10)


def test_missing_class_rates_count_predicted_frames_without_a_class(make_store):
    """A fake whose frame t holds only free cells for odd t, and all three classes for even t:
    occupied and occluded are missing from exactly half of frames 1..30, free from none."""

    class HalfEmpty:
        name = "half-empty"
        stochastic = False
        inputs = ("ogm",)

        def predict(self, batch, horizon, num_samples):
            b, _, h, w = batch["ogm"].shape
            out = torch.zeros(b, 1, horizon, h, w)
            out[:, :, 1::2, 0, 0] = 0.9   # frames 2, 4, ...: one occupied cell
            out[:, :, 1::2, 0, 1] = 0.5   # ... and one occluded cell
            return out

    store = make_store({"a": SceneSpec(frames=40)})
    res = evaluate(HalfEmpty(), store, EvalConfig(), progress=False)
    rate = res.metrics.best_of_k.missing_class_rate
    assert rate["occupied"]["IS_5->30"] == rate["occluded"]["IS_5->30"] == 0.5
    assert rate["occupied"]["IS_5->15"] == pytest.approx(8 / 15)  # frames 1, 3, ..., 15
    assert rate["free"]["IS_5->30"] == 0.0
    per_frame = res.metrics.best_of_k.missing_class_per_frame["occupied"]
    assert per_frame == [1.0, 0.0] * 15
    # direct check of the kernel on a 2-sample stack against a per-cell loop
    pred = np.random.default_rng(0).choice(np.float32([0.1, 0.5, 0.9]), size=(2, 2, 3, 4, 4))
    pred[0, 1, 2] = 0.1
    got = missing_classes(pred, EvalConfig())
    # the evaluator's own: the class counts of the IS pass, on the same stack (thresholds on the
    # edge included: 0.85 and 0.2 exactly)
    pred[1, 0, 1, 0, :2] = [0.85, 0.2]
    scores_config = EvalConfig(future=3, is_horizons=(3,), acc_frame=3, motion_horizon_s=0.3)
    scores = score_frames(pred, np.full((2, 3, 4, 4), 0.5, np.float32), scores_config)
    assert scores.pred_invalid == 0
    over = pred.copy()
    over[0, 0, 0, 0, 0] = 1.1                  # one value out of range is one invalid value
    assert score_frames(over, np.full((2, 3, 4, 4), 0.5, np.float32), scores_config).pred_invalid == 1
    for idx in np.ndindex(2, 2, 3):
        cells = pred[idx].ravel()
        want = [not any(c >= 0.85 for c in cells), not any(0.2 <= c < 0.85 for c in cells),
                not any(c < 0.2 for c in cells)]
        assert scores.missing[idx].tolist() == want
        if idx != (1, 0, 1):
            assert got[idx].tolist() == want


@pytest.mark.parametrize("edit, message", [
    (lambda r: r["metrics"]["best_of_k"]["IS"]["IS_5->30"].pop("mean"),
     r"bad\.json: metrics\.best_of_k\.IS\.IS_5->30\.mean is missing"),
    (lambda r: r["metrics"]["best_of_k"]["IS"]["IS_5->30"].update(mean="abc"),
     r"bad\.json: metrics\.best_of_k\.IS\.IS_5->30\.mean is not a number \('abc'\)"),
    (lambda r: r["metrics"]["best_of_k"]["Acc"].update(se=[1]),
     r"bad\.json: metrics\.best_of_k\.Acc\.se is not a number"),
    (lambda r: r["latency_ms_per_window"].pop("median"),
     r"bad\.json: latency_ms_per_window\.median is missing"),
    (lambda r: r["model"].update(inputs="ogm"), r"bad\.json: model\.inputs is not a list"),
])
def test_results_with_a_missing_or_non_numeric_field_are_refused(make_store, tmp_path, edit,
                                                                  message):
    store = make_store({"a": SceneSpec(frames=36)})
    good = tmp_path / "good.json"
    res = evaluate(LastFrame(), store, EvalConfig(), out=good, progress=False)
    assert load_results(good) == res  # the round trip keeps every field
    data = json.loads(good.read_text())
    edit(data)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    with pytest.raises(ResultsFormatError, match=message):
        load_results(bad)
    for cmd in (["leaderboard", str(bad), "--out", str(tmp_path / "lb.csv")],
                ["plot", str(bad), "--out", str(tmp_path / "p.png")]):
        _one_line_error(CliRunner().invoke(_cli(), cmd), message)
    assert not (tmp_path / "lb.csv").exists()


def test_out_naming_a_folder_fails_before_the_run(make_store, tmp_path):
    store = make_store({"a": SceneSpec(frames=36)})
    folder = tmp_path / "adir"
    folder.mkdir()
    r = CliRunner().invoke(_cli(), ["evaluate", "--model", "last-frame", "--store",
                                    str(store.path), "--out", str(folder)])
    _one_line_error(r, r"adir: is a folder")
    assert list(tmp_path.glob("adir*")) == [folder] and not any(folder.iterdir())


def test_bad_input_device_is_one_line(make_store, tmp_path):
    store = make_store({"a": SceneSpec(frames=36)})
    r = CliRunner().invoke(_cli(), ["evaluate", "--model", "last-frame", "--store",
                                    str(store.path), "--device", "banana",
                                    "--out", str(tmp_path / "r.json")])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert "--device 'banana' is not a torch device" in r.output
    assert not (tmp_path / "r.json").exists()


# --------------------------------------------------------------------------------------------
# Truth transforms made once per frame (TruthTransforms): the same numbers, bounded memory
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("config", [
    EvalConfig(batch_size=4, bootstrap_resamples=50),
    EvalConfig(batch_size=3, stride=2, samples=3, bootstrap_resamples=50,
               empty_class_rule="zero_if_both_empty", occupied_threshold=0.7, free_threshold=0.3),
], ids=["stride1", "stride2-rule-thresholds"])
def test_reusing_truth_transforms_changes_no_number(make_store, monkeypatch, config):
    """Every metric and per-window value of a run, bit for bit, with the truth transforms kept
    across batches and the truth read in the store's uint8 encoding, and without either (every
    pair scored by image_similarity on float32 truth, as before); for a deterministic model
    whose forecast is a broadcast view (last-frame), the same forecast copied into memory, and
    a stochastic one."""
    import functools

    from ogmbench.evaluation import evaluate as evaluate_module

    class CopiedLastFrame(LastFrame):
        def predict(self, batch, horizon, num_samples=1):
            return super().predict(batch, horizon, num_samples).contiguous()

    store = make_store({"a": SceneSpec(frames=44), "b": SceneSpec(frames=40),
                        "empty": SceneSpec(frames=37, occupied=False)})
    plain_scoring = functools.partial(evaluate_module.score_batches, reuse_transforms=False)
    float_truth = functools.partial(evaluate_module.make_loader, future_uint8=False)
    assert LastFrame().predict({"ogm": torch.zeros(1, 5, 4, 4)}, 3).stride(2) == 0
    for model in (LastFrame(), CopiedLastFrame(), OracleSampler(store)):
        cached = evaluate(model, store, config, progress=False).to_dict()
        with monkeypatch.context() as patched:
            patched.setattr(evaluate_module, "score_batches", plain_scoring)
            patched.setattr(evaluate_module, "make_loader", float_truth)
            plain = evaluate(model, store, config, progress=False).to_dict()
        for key in ("windows", "metrics", "per_window"):
            assert json.dumps(cached[key], sort_keys=True) == json.dumps(plain[key], sort_keys=True)
        assert cached["windows"]["count"] == (19 if config.stride == 1 else 10)


def test_truth_transforms_hold_only_frames_later_windows_can_use(make_store):
    from ogmbench.evaluation.evaluate import TruthTransforms
    from ogmbench.models.windows import WindowConfig

    store = make_store({"a": SceneSpec(frames=44, gaps_after=(20,)), "b": SceneSpec(frames=40)})
    config = EvalConfig(stride=2, future=10, is_horizons=(10,), acc_frame=10,
                        motion_horizon_s=0.5)
    ds = WindowDataset(store, "test", WindowConfig(past=5, future=10, stride=2))
    batches = [ds.read_batch(range(i, min(i + 3, len(ds)))) for i in range(0, len(ds), 3)]

    def check(batches, bound):
        cache = TruthTransforms(config)
        for batch in batches:
            truth = batch["future"]["ogm"]
            got = cache.for_batch(truth, batch["scene"], batch["start"].tolist())
            fresh = metrics.lane_transforms(truth.reshape(-1, *truth.shape[2:]))
            np.testing.assert_array_equal(got.dist_t[got.index], fresh.dist_t)
            frames = {(scene, start + 5 + t) for t in range(10)
                      for scene, start in zip(batch["scene"], batch["start"].tolist())}
            assert len(got.dist_t) == len(frames)   # one row per distinct truth frame
            if bound:   # in order: only frames the next windows of the last scene can score
                scene, start = batch["scene"][-1], int(batch["start"][-1])
                assert all(s == scene and t >= start + 2 + 5 for s, t in cache.held)
                assert len(cache.held) <= 10 - 2

    check(batches, bound=True)
    check(batches[::-1], bound=False)   # out of order: transformed again, never wrong
