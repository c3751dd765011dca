"""Learned baselines: shapes, causality, known slips, parameter counts, training, evaluation.

Tiny configs on 32x32 synthetic stores keep this file fast; E3D-LSTM's training tests are
marked slow (out of the default suite).
"""
from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner

from ogmbench.grid import GridSpec
from ogmbench.models.registry import count_parameters, create_forecaster
from ogmbench.models.training import TrainingError, TrainRequest
from ogmbench.models.windows import WindowConfig, WindowDataset
from baselines.configs import PRESETS, E3DLSTMConfig, Preset, TrainConfig
from baselines.layers import ConvLSTMCell
from baselines.train import BaselineModule, train

from conftest import SceneSpec

GRID = GridSpec(32, 32, 1.0)
NAMES = ["prednet", "taaconvlstm", "simvp", "predrnn-v2", "e3dlstm"]

TINY = {
    "prednet": dict(stack_sizes=[1, 4, 8], r_stack_sizes=[1, 4, 8], a_filt_sizes=[3, 3],
                    ahat_filt_sizes=[3, 3, 3], r_filt_sizes=[3, 3, 3]),
    "taaconvlstm": dict(stack_sizes=[1, 4, 8], r_stack_sizes=[1, 4, 8], a_filt_sizes=[3, 3],
                        ahat_filt_sizes=[3, 3, 3], r_filt_sizes=[3, 3, 3], heads=2,
                        key_ratio=0.5, value_ratio=0.5),
    "simvp": dict(hid_s=8, hid_t=16, n_s=2, n_t=2, mlp_ratio=2.0),
    "predrnn-v2": dict(num_hidden=[8, 8], filter_size=3),
    "e3dlstm": dict(num_hidden=[4, 4], filter_size=[2, 3, 3], patch_size=4, recall_length=3),
}
SLOW_TRAIN = {"e3dlstm"}


def tiny(name: str):
    torch.manual_seed(0)
    return create_forecaster(name, grid=GRID, **TINY[name])


def sequence(b: int = 2, t: int = 20, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, t, *GRID.shape, generator=g)


def tiny_cfg(name: str, **train_fields) -> Preset:
    """The tiny architecture with the given training fields and the model's paper schedule."""
    paper = PRESETS[name]["paper"]
    arch = {k: (tuple(v) if isinstance(v, list) else v) for k, v in TINY[name].items()}
    return Preset(type(paper.arch)(**arch), TrainConfig(**train_fields), paper.model_training)


def window_batch(store, indices) -> dict:
    """A training batch as the DataLoader gives it (tensors), from store windows 5 + 15."""
    raw = WindowDataset(store, "train", WindowConfig(past=5, future=15))[indices]
    return {"past": {"ogm": torch.from_numpy(raw["past"]["ogm"])},
            "future": {"ogm": torch.from_numpy(raw["future"]["ogm"])}}


def train_param(name: str):
    return pytest.param(name, marks=pytest.mark.slow) if name in SLOW_TRAIN else name


@pytest.fixture(autouse=True)
def _one_thread():
    """One torch thread (two contend badly on this 2-core machine). E3D-LSTM's training tests
    are marked slow (deselected unless ``pytest -m slow``, see pyproject.toml)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# ---------------------------------------------------------------------------------------------
# shapes and causality
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_predict_shape_and_range(name):
    model = tiny(name).eval()
    out = model.predict({"ogm": sequence()[:, :5]}, horizon=7, num_samples=10)
    assert out.shape == (2, 1, 7, 32, 32) and out.dtype == torch.float32
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    assert model.stochastic is False and model.inputs == ("ogm",)


@pytest.mark.parametrize("name", NAMES)
def test_rollout_ignores_future_frames(name):
    """Handing the true future to forward (without a teacher mask) must not change a rollout,
    while changing a past frame must (so the comparison is sensitive)."""
    model = tiny(name).eval()
    x = sequence(t=20)
    x2 = x.clone()
    x2[:, 5:] = 1.0 - x2[:, 5:]
    with torch.no_grad():
        base = model(x[:, :5], 15)["logits"]
        with_future = model(x[:, :5], 15, future=x[:, 5:])["logits"]
        other_future = model(x[:, :5], 15, future=x2[:, 5:])["logits"]
        p2 = x[:, :5].clone()
        p2[:, 3] = 1.0 - p2[:, 3]
        other_past = model(p2, 15)["logits"]
    assert base.shape == (2, 15, 32, 32)
    assert torch.equal(base, with_future) and torch.equal(base, other_future)
    assert not torch.allclose(base, other_past)


@pytest.mark.parametrize("name", ["predrnn-v2", "e3dlstm"])
def test_teacher_forcing_is_causal(name):
    """With every input the true frame, the logits of frame P+j use frames < P+j only."""
    model = tiny(name).eval()
    x = sequence(t=20)
    k = 6                                           # perturb future frame P+k
    x2 = x.clone()
    x2[:, 5 + k] = 1.0 - x2[:, 5 + k]
    steps = 18 if name == "predrnn-v2" else 14      # mask lengths: P+F-2 / F-1
    mask = torch.ones(2, steps)
    with torch.no_grad():
        a = model(x[:, :5], 15, future=x[:, 5:], true_mask=mask)["logits"]
        b = model(x2[:, :5], 15, future=x2[:, 5:], true_mask=mask)["logits"]
    assert torch.equal(a[:, :k + 1], b[:, :k + 1])
    assert not torch.allclose(a[:, k + 1:], b[:, k + 1:])


@pytest.mark.parametrize("name", NAMES)
def test_predict_uses_past_only_through_the_evaluator_batch(name):
    """predict on a batch must equal forward on its frames: nothing else reaches the model."""
    model = tiny(name).eval()
    x = sequence()[:, :5]
    with torch.no_grad():
        expect = torch.sigmoid(model(x, 9)["logits"])
    got = model.predict({"ogm": x, "timestamp_us": torch.zeros(2, 5, dtype=torch.int64)}, 9, 1)
    assert torch.equal(got[:, 0], expect)


# ---------------------------------------------------------------------------------------------
# known slips
# ---------------------------------------------------------------------------------------------

def test_convlstm_output_uses_updated_cell():
    torch.manual_seed(0)
    cell = ConvLSTMCell(3, 4, 3)
    x = torch.randn(1, 3, 8, 8)
    state = (torch.randn(1, 4, 8, 8), torch.randn(1, 4, 8, 8))
    h_new, (_, c_new) = cell(x, state)
    o = torch.split(cell.gates(torch.cat([x, state[0]], 1)), 4, dim=1)[3]
    assert torch.allclose(h_new, torch.sigmoid(o) * torch.tanh(c_new))
    assert not torch.allclose(h_new, torch.sigmoid(o) * torch.tanh(state[1]))


def test_e3d_cell_updates_global_memory():
    model = tiny("e3dlstm")
    cell = model.cells[0]
    x = torch.randn(1, 16, 2, 8, 8)
    h, c, m = (torch.randn(1, 4, 2, 8, 8) for _ in range(3))
    _, _, m_new = cell(x, h, c, m, None)
    assert not torch.allclose(m_new, m)
    # the paper's update: M_t = i' * g' + f' * M (with the returned memory)
    _, _, _, _, ip_x, gp_x, fp_x = torch.split(cell.conv_x(x), 4, 1)
    ip_m, gp_m, fp_m = torch.split(cell.conv_m(m), 4, 1)
    expect = (torch.sigmoid(ip_x + ip_m) * torch.tanh(gp_x + gp_m)
              + torch.sigmoid(fp_x + fp_m + cell.forget_bias) * m)
    assert torch.allclose(m_new, expect, atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_every_parameter_gets_a_gradient(name, make_store):
    """No dead, never-called convolutions: one training loss reaches every parameter."""
    store = make_store({"a": SceneSpec(frames=40, split="train")}, grid=GRID)
    module = BaselineModule(name, tiny_cfg(name, batch_size=2, max_steps=10), GRID)
    batch = window_batch(store, [0, 3])
    module.losses(batch, step=5)["loss"].backward()
    missing = [n for n, p in module.model.named_parameters()
               if p.grad is None or float(p.grad.abs().sum()) == 0.0]
    assert not missing


def test_taaconvlstm_any_grid_size_on_cpu():
    model = tiny("taaconvlstm").eval()          # built for 32x32
    for side in (16, 48, 64):
        out = model.predict({"ogm": torch.rand(1, 5, side, side)}, 3, 1)
        assert out.shape == (1, 1, 3, side, side)


def test_simvp_iterates_fixed_chunks():
    """SimVP predicts P frames per pass: a 7-frame rollout is the first pass + the second
    pass fed with the first pass's output, cut to 7."""
    model = tiny("simvp").eval()
    x = sequence()[:, :5]
    with torch.no_grad():
        first = model.step(x)
        second = model.step(torch.sigmoid(first))
        out = model(x, 7)["logits"]
    assert torch.allclose(out, torch.cat([first, second], 1)[:, :7])


# ---------------------------------------------------------------------------------------------
# parameter counts against the published implementations
# ---------------------------------------------------------------------------------------------

def _close(ours: int, reference: float, tol: float = 0.02) -> bool:
    return abs(ours - reference) / reference <= tol


def test_parameter_counts_match_published():
    """Reference figures: OpenSTL model zoo, Moving MNIST 10->10, 64x64x1
    (docs/en/model_zoos/video_benchmarks.md): PredNet 12.5M, PredRNN.V2 23.9M, E3D-LSTM 51.0M,
    SimVP+gSTA 46.8M. Built here with those configs."""
    from baselines.e3dlstm import E3DLSTM
    from baselines.predrnn_v2 import PredRNNv2
    from baselines.prednet import PredNet
    from baselines.simvp import SimVP

    prednet = count_parameters(PredNet(stack_sizes=(1, 32, 64, 128, 256),
                                       r_stack_sizes=(1, 32, 64, 128, 256), a_filt_sizes=(3,) * 4,
                                       ahat_filt_sizes=(3,) * 5, r_filt_sizes=(3,) * 5))
    assert _close(prednet, 12.5e6)
    assert _close(count_parameters(PredRNNv2()), 23.9e6)        # paper preset = MMNIST config
    assert _close(count_parameters(SimVP(chunk=10)), 46.8e6)    # T = 10 frames per pass
    # E3D-LSTM: ours follows the paper's M update (3 gates on M, no 4th "m_m" convolution) and
    # uses a grid-independent GroupNorm(1, C); the published count has both extras.
    cfg = E3DLSTMConfig()
    nh, (kt, k, _) = cfg.num_hidden[0], cfg.filter_size
    m_m_convs = len(cfg.num_hidden) * nh * nh * kt * k * k
    ln_affine_vs_groupnorm = len(cfg.num_hidden) * (2 * nh * kt * 16 * 16 - 2 * nh)
    ours = count_parameters(E3DLSTM())
    assert _close(ours + m_m_convs + ln_affine_vs_groupnorm, 51.0e6)


def authors_taaconvlstm_parameters(stacks=(1, 48, 96, 192), k=3, side=128, ratio=250,
                                   heads=4, horizon=4) -> int:
    """Parameters of sisl/AttentionAugmentedConvLSTM's PredNet_with_TAAConvLSTM_Kitti, counted
    from its layer definitions (model/model.py, ConvLSTMCell.py, TAAConvLSTMCell.py,
    TAAConv2d.py, SpatialAttention.py, SpatioTemporalAttention.py) with 1 input channel."""
    n = len(stacks)
    total = 0
    for l, s in enumerate(stacks):
        if l < n - 1:   # ConvLSTMCell: W_i, W_f, W_o, W_c on [R, E, up(R_{l+1})], with bias
            cin = 3 * s + stacks[l + 1]
            total += 4 * (cin * s * k * k + s)
        total += s * s * k * k + s                              # conv_ahat
        if l < n - 1:
            total += 2 * s * stacks[l + 1] * k * k + stacks[l + 1]   # conv_a
    c, top = stacks[-1], side >> (n - 1)
    dk = dv = ratio * c // 1000
    total += 4 * (2 * c * c * k * k + c)                        # W_x* on E (2C), with bias
    taa_conv2d = (c * (c - dv) * k * k                           # conv, no bias
                  + 2 * (c * heads * dk + heads * dk)            # q_conv, k_conv
                  + c * heads * dv + heads * dv                  # v_conv
                  + heads * dv * dv + dv                         # attn_out
                  + 2 * (2 * top - 1) * dk                       # key_rel_w, key_rel_h
                  + horizon)                                     # temporal_weights
    total += 4 * taa_conv2d                                      # W_h*
    total += 3 * c * top * top                                   # peepholes W_ci, W_cf, W_co
    return total


def test_taaconvlstm_parameter_count_matches_authors():
    reference = authors_taaconvlstm_parameters()
    assert reference == 7_219_146
    ours = count_parameters(create_forecaster("taaconvlstm"))
    assert _close(ours, reference)          # in fact equal: see docs/baselines.md
    assert ours == reference


# ---------------------------------------------------------------------------------------------
# training and evaluation
# ---------------------------------------------------------------------------------------------

@pytest.fixture
def tiny_store(make_store):
    return make_store({"tr": SceneSpec(frames=50, split="train"),
                       "va": SceneSpec(frames=40, split="val"),
                       "te": SceneSpec(frames=40, split="test")}, grid=GRID)


@pytest.mark.parametrize("name", [train_param(n) for n in NAMES])
def test_few_steps_lower_the_loss(name, tiny_store):
    torch.manual_seed(0)
    module = BaselineModule(name, tiny_cfg(name, lr=3e-3, batch_size=4, max_steps=12), GRID)
    batch = window_batch(tiny_store, list(range(0, 16, 4)))
    opt = torch.optim.Adam(module.model.parameters(), lr=3e-3)

    def rollout_loss():
        module.eval()
        with torch.no_grad():
            logits = module.model(batch["past"]["ogm"], 15)["logits"]
        module.train()
        return float(torch.nn.functional.binary_cross_entropy_with_logits(
            logits, batch["future"]["ogm"]))

    before = rollout_loss()
    for step in range(12):
        opt.zero_grad()
        module.losses(batch, step)["loss"].backward()
        opt.step()
    after = rollout_loss()
    assert after < 0.95 * before, (before, after)


@pytest.mark.parametrize("name", [train_param(n) for n in NAMES])
def test_train_checkpoint_evaluates(name, tiny_store, tmp_path):
    """``ogmbench train`` entry -> checkpoint -> ``ogmbench evaluate`` -> results JSON."""
    from ogmbench.cli.main import main

    cfg = {**TINY[name], "max_steps": 2, "batch_size": 2, "val_windows": 2, "val_every": 2,
           "checkpoint_every": 2, "num_threads": 1}
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(cfg))
    ckpt = train(TrainRequest(model=name, store=str(tiny_store.path), out=str(tmp_path / "run"),
                              config=str(cfg_path), progress=False))
    assert ckpt.is_file() and (tmp_path / "run" / "checkpoints" / "last.ckpt").is_file()
    out = tmp_path / "res.json"
    result = CliRunner().invoke(main, ["evaluate", "--model", name, "--store",
                                       str(tiny_store.path), "--checkpoint", str(ckpt),
                                       "--max-windows", "3", "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    res = json.loads(out.read_text())["model"]
    assert res["name"] == name and res["checkpoint"] == str(ckpt)
    assert res["parameters"] == count_parameters(create_forecaster(name, grid=GRID, **TINY[name]))


def test_resume_continues_same_schedule_and_steps(tiny_store, tmp_path):
    """An interrupted run resumed from its step-2 checkpoint ends with the same weights as
    the uninterrupted 4-step run: same step count, schedule, sampling draws and data order."""
    import shutil

    from safetensors.torch import load_file

    cfg = {**TINY["predrnn-v2"], "max_steps": 4, "batch_size": 2, "val_windows": 0,
           "checkpoint_every": 2, "num_threads": 1}
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(cfg))
    common = dict(model="predrnn-v2", store=str(tiny_store.path), config=str(cfg_path),
                  progress=False)
    full = train(TrainRequest(**common, out=str(tmp_path / "full")))
    # the "interrupted" run: the same directory as it was after step 2
    part = tmp_path / "part"
    shutil.copytree(tmp_path / "full", part)
    (part / full.name).unlink()
    step2 = next((part / "checkpoints").glob("*step=2.ckpt"))
    shutil.copy(step2, part / "checkpoints" / "last.ckpt")
    resumed = train(TrainRequest(**common, out=str(part), resume=True))
    summary = json.loads((part / "train_summary.json").read_text())
    assert summary["steps"] == 4 and summary["resumed_from_step"] == 2
    assert summary["steps_this_attempt"] == 2
    # the wall time counts the first attempt's steps too (kept in the step-2 checkpoint)
    before = torch.load(step2, map_location="cpu", weights_only=True)["callbacks"]["TrainClock"]
    assert before["wall_s"] > 0 and len(before["load_samples"]) >= 1
    assert summary["wall_s_all_attempts"] == pytest.approx(before["wall_s"] + summary["wall_s"],
                                                           abs=max(1.0, summary["wall_s"]))
    assert summary["wall_s_all_attempts"] > before["wall_s"]
    a, b = load_file(str(full)), load_file(str(resumed))
    assert a.keys() == b.keys()
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    # a resume asking for another schedule is refused with one line
    with pytest.raises(TrainingError, match="differs from the recorded"):
        train(TrainRequest(**common, out=str(part), resume=True, max_steps=6))


def test_a_run_recorded_before_the_protocol_field_resumes_and_a_changed_one_is_named(tmp_path):
    """A run_config.json without ``train.protocol`` (written before it existed) reads as the
    paper protocol; another protocol is refused naming the field."""
    from baselines.configs import PRESETS
    from baselines.train import RUN_CONFIG, _check_resume

    preset = PRESETS["simvp"]["cpu"]
    recorded = preset.to_dict()
    del recorded["train"]["protocol"]
    (tmp_path / RUN_CONFIG).write_text(json.dumps(recorded))
    (tmp_path / "checkpoints").mkdir()
    torch.save({"global_step": 7}, tmp_path / "checkpoints" / "last.ckpt")
    assert _check_resume(tmp_path, preset) == 7
    with pytest.raises(TrainingError, match="train.protocol"):
        _check_resume(tmp_path, PRESETS["simvp"]["cpu-compensated"])
