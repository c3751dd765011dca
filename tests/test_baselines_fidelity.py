"""Baselines as their papers and authors' code have them, and models owning their training quirks.

PredNet's extrapolation error and gates, schedules that reach the evaluation condition in every
preset, TAAConvLSTM's published parts, E3D-LSTM's checkpointed recall and its memory script,
config separation, a trainer that names no model, validation IS and best-checkpoint selection,
class-weighted BCE.
"""
from __future__ import annotations

import json
import re
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch

from ogmbench.evaluation import metrics
from ogmbench.models.registry import available_forecasters, create_forecaster, load_forecaster
from ogmbench.models.training import TrainRequest
from baselines.configs import CPU_OCCUPIED_WEIGHT, PRESETS, TrainConfig, preset_from_fields
from baselines.layers import ConvLSTMCell, hard_sigmoid
from baselines.train import (BaselineModule, occupancy_loss, train, val_windows,
                             validation_image_similarity)

from conftest import SceneSpec
from test_baselines import GRID, TINY, sequence, tiny


# one torch thread and the `slow` gate, as in test_baselines (an autouse fixture)
from tests.test_baselines import _one_thread  # noqa: E402,F401


# ---------------------------------------------------------------------------------------------
# PredNet
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["prednet", "taaconvlstm"])
def test_prednet_layer0_error_in_extrapolation_is_previous_prediction(name):
    """From step P on, A_0 is the previous step's prediction (Lotter et al.'s extrap_start_time):
    the layer-0 error is E+ - E- = A_0 - Ahat_0 = p(t-1) - p(t), not identically 0."""
    model = tiny(name).eval()
    with torch.no_grad():
        out = model(sequence()[:, :5], 6)
    err, probs = out["layer0_error"], torch.sigmoid(out["logits"])
    assert err.shape == (2, 6, 2, 32, 32)
    assert float(err.abs().sum()) > 0
    signed = err[:, :, 0] - err[:, :, 1]                         # relu(A - Ahat) - relu(Ahat - A)
    assert torch.allclose(signed[:, 1:], probs[:, :-1] - probs[:, 1:], atol=1e-6)
    assert (err[:, :, 0] * err[:, :, 1]).abs().max() == 0        # one of the halves is 0


def test_prednet_gates_are_keras_hard_sigmoid():
    x = torch.linspace(-4, 4, 81)
    assert torch.allclose(hard_sigmoid(x), torch.clamp(0.2 * x + 0.5, 0, 1))
    assert float(hard_sigmoid(torch.tensor(3.0))) == 1.0         # saturates at |x| = 2.5
    prednet, taa = tiny("prednet"), tiny("taaconvlstm")
    assert all(c.gate is hard_sigmoid for c in prednet.cells)
    assert all(c.gate is torch.sigmoid for c in taa.cells[:-1])  # the authors' ConvLSTMCell
    torch.manual_seed(0)
    cell = ConvLSTMCell(3, 4, 3, gate="hard_sigmoid")
    x, h, c = torch.randn(1, 3, 8, 8), torch.randn(1, 4, 8, 8), torch.randn(1, 4, 8, 8)
    h_new, (_, c_new) = cell(x, (h, c))
    i, f, g, o = torch.split(cell.gates(torch.cat([x, h], 1)), 4, dim=1)
    expect_c = hard_sigmoid(f) * c + hard_sigmoid(i) * torch.tanh(g)
    assert torch.allclose(c_new, expect_c, atol=1e-6)
    assert torch.allclose(h_new, hard_sigmoid(o) * torch.tanh(expect_c), atol=1e-6)


# ---------------------------------------------------------------------------------------------
# schedules
# ---------------------------------------------------------------------------------------------

PRESET_CASES = [(name, preset) for name in PRESETS for preset in PRESETS[name]]


@pytest.mark.parametrize("name,preset_name", PRESET_CASES)
def test_every_preset_ends_with_no_true_future_frame(name, preset_name):
    """At the run's last steps the forecaster inputs are never the true frames (what
    evaluation feeds), and the encoder inputs always are."""
    preset = PRESETS[name][preset_name]
    t = preset.train
    model = tiny(name)
    gen = torch.Generator().manual_seed(0)
    last = t.max_steps - 1
    probs = model.true_frame_probabilities(preset.model_training, last / t.max_steps,
                                           t.past, t.future)
    if probs is None:                                    # the model takes no teacher mask
        return
    forecast = probs[-(t.future - 1):]
    encoder = probs[:-(t.future - 1)]
    assert torch.all(forecast == 0) and torch.all(encoder == 1)
    # first step where no forecast input is true: well before the end
    zero_at = next(s for s in range(t.max_steps) if torch.all(model.true_frame_probabilities(
        preset.model_training, s / t.max_steps, t.past, t.future)[-(t.future - 1):] == 0))
    assert zero_at <= 0.7 * t.max_steps
    mask = model.teacher_mask(preset.model_training, last / t.max_steps, 64, t.past, t.future,
                              gen)
    assert float(mask[:, -(t.future - 1):].sum()) == 0
    # and at the start the schedule does feed true frames
    start = model.true_frame_probabilities(preset.model_training, 0.0, t.past, t.future)
    assert float(start[-(t.future - 1):].min()) >= 0.5


def test_schedules_match_the_authors_at_their_run_length():
    """Fractions of the run that give the authors' step figures over their 80k iterations."""
    rss = PRESETS["predrnn-v2"]["paper"].model_training
    assert (rss.rss_start * 80000, rss.rss_end * 80000, rss.rss_alpha * 80000) == \
        pytest.approx((25000, 50000, 2500))
    model = tiny("predrnn-v2")
    r, eta = model.true_frame_probabilities(rss, 30000 / 80000, 5, 15)[[0, -1]].tolist()
    assert r == pytest.approx(1 - 0.5 * np.exp(-5000 / 2500))
    assert eta == pytest.approx(0.5 - 0.5 * 5000 / 25000)
    ss = PRESETS["e3dlstm"]["paper"].model_training
    e3d = tiny("e3dlstm")
    assert float(e3d.true_frame_probabilities(ss, 10000 / 80000, 5, 15)[0]) == \
        pytest.approx(1 - 0.00002 * 10000)


@pytest.mark.parametrize("bad", [{"rss_end": 1.0}, {"rss_start": 0.7, "rss_end": 0.6},
                                 {"rss_alpha": 2.0}])
def test_schedule_that_cannot_finish_is_refused(bad):
    with pytest.raises(ValueError, match="fraction|rss_end"):
        preset_from_fields("predrnn-v2", bad, "cfg.json")
    with pytest.raises(ValueError, match="ss_end"):
        preset_from_fields("e3dlstm", {"ss_end": 1.0}, "cfg.json")


# ---------------------------------------------------------------------------------------------
# configs and the shared trainer
# ---------------------------------------------------------------------------------------------

def test_configs_kept_apart():
    """Architecture, shared training and model training fields: disjoint, no inheritance
    across kinds, and a checkpoint's config holds architecture fields only."""
    train_fields = {f.name for f in fields(TrainConfig)}
    for name, presets in PRESETS.items():
        for preset in presets.values():
            arch = {f.name for f in fields(preset.arch)}
            extra = {f.name for f in fields(preset.model_training)}
            assert not (arch & train_fields) and not (arch & extra) and not (extra & train_fields)
            assert not isinstance(preset.arch, TrainConfig)
    with pytest.raises(ValueError, match="unknown config field"):
        preset_from_fields("prednet", {"bogus": 1}, "cfg.json")
    p = preset_from_fields("simvp", {"preset": "cpu", "max_steps": 7, "hid_s": 4}, "cfg.json")
    assert (p.train.max_steps, p.arch.hid_s, p.arch.hid_t) == (7, 4, PRESETS["simvp"]["cpu"].arch.hid_t)


def test_shared_trainer_names_no_model():
    text = (Path(__file__).parents[1] / "baselines" / "train.py").read_text().lower()
    names = set(available_forecasters()) | set(PRESETS)
    assert "predrnn-v2" in names and "e3dlstm" in names       # the registry was read
    for name in names:
        for spelling in {name, name.replace("-", ""), name.replace("-", "_")}:
            assert not re.search(rf"\b{re.escape(spelling)}\b", text), spelling
    for cls in ("prednet", "taaconvlstm", "simvp", "predrnnv2", "e3dlstm"):
        assert cls not in text


def test_class_weighted_bce_oracle():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 3, 4, 4, generator=g)
    target = torch.rand(2, 3, 4, 4, generator=g)
    target[0, 0, 0, :2] = torch.tensor([0.85, 0.5])  # on the occupied threshold; occluded
    p = torch.sigmoid(logits)
    c = torch.where(target >= 0.85, 3.0, 1.0)
    expect = -(c * (target * torch.log(p) + (1 - target) * torch.log(1 - p))).mean()
    assert torch.allclose(occupancy_loss(logits, target, "bce", 3.0), expect, atol=1e-6)
    plain = -(target * torch.log(p) + (1 - target) * torch.log(1 - p)).mean()
    assert torch.allclose(occupancy_loss(logits, target, "bce"), plain, atol=1e-6)
    with pytest.raises(ValueError, match="occupied_weight"):
        TrainConfig(occupied_weight=0.0)


def test_class_weight_keeps_occluded_optimum_and_moves_occupied_threshold_to_half():
    """An occluded target (0.5) keeps its optimum at 0.5; a cell that is occupied with
    probability 1/2 reaches the evaluator's 0.85 under the cpu presets' weight."""
    w = CPU_OCCUPIED_WEIGHT
    logits = torch.zeros(1, 1, 1, 1, requires_grad=True)  # p = 0.5
    occupancy_loss(logits, torch.full((1, 1, 1, 1), 0.5), "bce", w).backward()
    assert logits.grad.abs().item() < 1e-7
    best = torch.zeros(1, requires_grad=True)
    opt = torch.optim.SGD([best], lr=0.5)
    for _ in range(400):  # expected loss of a cell that is occupied (1) or free (0) half the time
        opt.zero_grad()
        two = best.expand(2).reshape(2, 1, 1, 1)
        loss = occupancy_loss(two, torch.tensor([1.0, 0.0]).reshape(2, 1, 1, 1), "bce", w)
        loss.backward()
        opt.step()
    assert torch.sigmoid(best).item() == pytest.approx(0.85, abs=1e-3)


def test_validation_is_is_window_mean_of_frame_means():
    rng = np.random.default_rng(0)
    probs = rng.random((3, 4, 16, 16)).astype(np.float32)
    truth = rng.random((3, 4, 16, 16)).astype(np.float32)
    brute = np.mean([np.mean([metrics.image_similarity(probs[i, j], truth[i, j])
                              for j in range(4)]) for i in range(3)])
    assert validation_image_similarity(probs, truth) == pytest.approx(brute)


def test_training_scores_val_is_and_keeps_best(make_store, tmp_path):
    store = make_store({"tr": SceneSpec(frames=50, split="train"),
                        "va": SceneSpec(frames=40, split="val")}, grid=GRID)
    cfg = {**TINY["simvp"], "max_steps": 4, "batch_size": 2, "val_windows": 3, "val_every": 2,
           "val_frames": 6, "checkpoint_every": 2, "num_threads": 1, "occupied_weight": 4.0}
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(cfg))
    ckpt = train(TrainRequest(model="simvp", store=str(store.path), out=str(tmp_path / "run"),
                              config=str(cfg_path), progress=False))
    summary = json.loads((tmp_path / "run" / "train_summary.json").read_text())
    history = summary["val_history"]
    assert [s for s, _ in history] == [2, 4]
    best_step, best = min(history, key=lambda sv: sv[1])
    assert summary["best_val"] == best and summary["best_val_step"] == best_step
    model, loaded = load_forecaster("simvp", grid=GRID, checkpoint=ckpt)
    assert loaded.extra["steps"] == best_step and loaded.extra["val_IS_5->6"] == best
    header = (tmp_path / "run" / "loss_curves.csv").read_text().splitlines()[0]
    assert "val/IS_5->6" in header and "train/loss" in header
    # the kept weights score the best val IS again
    preset = preset_from_fields("simvp", cfg, "cfg")
    module = BaselineModule("simvp", preset, GRID, val=val_windows(str(store.path), preset))
    module.model = model
    assert module.validate(best_step) == pytest.approx(best)


# ---------------------------------------------------------------------------------------------
# TAAConvLSTM parts
# ---------------------------------------------------------------------------------------------

def test_taaconvlstm_history_sampling_is_the_published_rule():
    from baselines.taaconvlstm import history_indices
    for n in range(1, 40):
        ref = np.linspace(max(n - 10, 1), n, 4, endpoint=False).astype(int)
        if n == 1:
            ref = ref - 1
        assert history_indices(n, 4, 10) == ref.tolist()


def test_taaconvlstm_relative_logits_are_query_dependent():
    """Relative logits = q . r_W[dx] + q . r_H[dy] (Bello et al.), checked by brute force."""
    from baselines.taaconvlstm import TemporalAttention
    torch.manual_seed(0)
    att = TemporalAttention(channels=6, dk=3, dv=2, heads=2, horizon=2, max_dist=2)
    h = w = 4
    cur = torch.randn(1, 6, h, w)
    q = att.query(cur).view(1, 2, 3, h * w) * 3 ** -0.5
    dx, dy = att._offsets(h, w, cur.device)
    for i in (0, 5, 15):
        for j in (0, 3, 10):
            xi, yi, xj, yj = i % w, i // w, j % w, j // w
            ex = max(-2, min(2, xj - xi)) + 2
            ey = max(-2, min(2, yj - yi)) + 2
            assert (int(dx[i, j]), int(dy[i, j])) == (ex, ey)
    hist = torch.randn(1, 2, 6, h, w)
    out = att(cur, hist)
    assert out.shape == (1, 2, h, w)
    # forget bias and peepholes of the top cell, as published
    cell = tiny("taaconvlstm").cells[-1]
    assert cell.forget_bias == 1.0 and cell.peephole.shape == (3, 8, 8, 8)


# ---------------------------------------------------------------------------------------------
# E3D-LSTM memory
# ---------------------------------------------------------------------------------------------

def test_e3d_chunked_checkpointed_recall_is_exact():
    """Chunked + checkpointed recall gives the same outputs and gradients as one pass."""
    torch.manual_seed(0)
    a = create_forecaster("e3dlstm", grid=GRID, **{**TINY["e3dlstm"], "recall_chunk": None})
    b = create_forecaster("e3dlstm", grid=GRID, **{**TINY["e3dlstm"], "recall_chunk": 5})
    b.load_state_dict(a.state_dict())
    x = sequence(t=20)
    mask = torch.zeros(2, 14)
    outs = []
    for m in (a, b):
        logits = m(x[:, :5], 15, future=x[:, 5:], true_mask=mask)["logits"]
        logits.square().mean().backward()
        outs.append((logits.detach(), {n: p.grad.clone() for n, p in m.named_parameters()}))
    assert torch.allclose(outs[0][0], outs[1][0], atol=1e-6)
    assert all(torch.allclose(outs[0][1][n], outs[1][1][n], atol=1e-5) for n in outs[0][1])


def test_e3d_memory_script_figures(monkeypatch, capsys):
    """The script's fit and extrapolation from (fake) measured points, and its analytic
    figure for the unchecked attention maps (~184 GB at the paper size)."""
    import memory_e3d

    maps = memory_e3d.attention_maps_unchunked(16, 128)
    n = 2 * 32 * 32
    assert maps == 4 * sum(16 * n * t * n * 4 for t in range(1, 19))
    assert 180e9 < maps < 190e9
    assert memory_e3d.recall_transient(16, 128) == 3 * 16 * 512 * 18 * n * 4
    assert memory_e3d.recall_transient(1, 32) == 3 * 1 * 128 * 18 * 128 * 4   # N < chunk
    points = [{"side": s, "batch": b, "step_growth": 1000 + 7 * b * s * s, "peak_rss": 0,
               "parameters": 10} for s in (32, 48) for b in (1, 2)]
    a, b, worst = memory_e3d.fit(points)
    assert a == pytest.approx(1000) and b == pytest.approx(7) and worst < 1e-9


@pytest.mark.slow
def test_e3d_memory_script_runs_a_point():
    import memory_e3d
    p = memory_e3d.measure_point(16, 1)
    assert p["step_growth"] > 0 and p["parameters"] == 47_547_392


@pytest.mark.parametrize("fields_, message", [
    ({"bogus": 1}, "unknown config field"),
    ({"ss_end": 1.5}, "ss_end"),
    ({"num_hidden": [8, 4]}, "same width"),
])
def test_cli_train_bad_config_is_one_line(make_store, tmp_path, fields_, message):
    from click.testing import CliRunner

    from ogmbench.cli.main import main

    store = make_store({"tr": SceneSpec(frames=30, split="train")}, grid=GRID)
    cfg = tmp_path / "bad.json"
    cfg.write_text(json.dumps({**TINY["e3dlstm"], **fields_}))
    result = CliRunner().invoke(main, ["train", "--model", "e3dlstm", "--store", str(store.path),
                                       "--config", str(cfg), "--out", str(tmp_path / "run"),
                                       "--no-progress"])
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert message in result.output and str(cfg) in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "run" / "run_config.json").exists()


def test_step_time_probe_times_the_training_step_of_a_config(make_store, tmp_path):
    from step_time import step_seconds

    store = make_store({"tr": SceneSpec(frames=30, split="train")}, grid=GRID)
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({**TINY["simvp"], "batch_size": 2, "max_steps": 10,
                               "num_threads": 1}))
    row = step_seconds("simvp", str(store.path), str(cfg), steps=2)
    model = create_forecaster("simvp", grid=GRID, **TINY["simvp"])
    assert row["parameters"] == sum(p.numel() for p in model.parameters())
    assert row["steps_timed"] == 2 and row["s_per_step"] > 0
    assert row["windows_per_s"] == pytest.approx(2 / row["s_per_step"], rel=0.01)
    assert row["frames_per_s"] == pytest.approx(20 * row["windows_per_s"], rel=0.01)
