"""LOPR end to end on a tiny store: `ogmbench train` (both stages), `ogmbench evaluate`,
`ogmbench leaderboard`, all through the CLI."""
from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from ogmbench.cli.main import main
from ogmbench.grid import GridSpec
from tests.conftest import SceneSpec, write_synthetic_store

TINY_AE = {"base_channels": 4, "latent_size": 4, "patch": 1, "channel_mults": [1, 2, 4, 4], "blocks": 1,
           "full_res_blocks": False, "attn_resolutions": [8], "mid_attention": True,
           "disc_channels": 4, "disc_layers": 2, "disc_scales": 1}
TINY = {
    "preset": "cpu",
    "ogm": TINY_AE,
    "camera": {**TINY_AE, "in_channels": 3, "latent_channels": 16},
    "map": {**TINY_AE, "in_channels": 1, "latent_channels": 16},
    "autoencoder": {"batch_size": 4, "adv_start": 1, "path_every": 2, "r1_every": 2,
                    "val_frames": 8, "val_every": 2},
    "predictor": {"d_embed": 32, "d_ff": 32, "z_stoch": 8, "quadrants": 2, "n_dec": 1,
                  "n_heads": 2},
    "predictor_training": {"batch_size": 4, "det_steps": 2, "low_steps": 1, "high_steps": 1,
                           "ramp_steps": 1, "val_every": 2, "teacher_forcing": 0.5,
                           "teacher_forcing_steps": 2, "mask_steps": 3, "val_windows": 2,
                           "val_samples": 2},
}


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("lopr_e2e")
    scenes = {"s_train_a": SceneSpec(frames=48, split="train"),
              "s_train_b": SceneSpec(frames=48, split="train"),
              "s_val": SceneSpec(frames=40, split="val"),
              "s_test": SceneSpec(frames=40, split="test")}
    write_synthetic_store(root / "tiny.zarr", scenes, grid=GridSpec(32, 32, 1.0), camera=True,
                          map=True)
    (root / "tiny.json").write_text(json.dumps(TINY))
    return root


def _run(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


def test_train_evaluate_leaderboard(tiny_store):
    store, config = str(tiny_store / "tiny.zarr"), str(tiny_store / "tiny.json")
    runs = tiny_store / "runs"
    _run(["train", "--model", "lopr", "--stage", "autoencoder", "--store", store, "--config",
          config, "--out", str(runs / "lopr-autoencoder"), "--max-steps", "3", "--no-progress"])
    rec = json.loads((runs / "lopr-autoencoder" / "reconstruction.json").read_text())
    assert set(rec["held_out"]) == {"val", "test"}
    assert rec["modalities"] == ["ogm", "camera", "map"]
    # the reported IS is the written autoencoder's: recomputing it from the file agrees
    from lopr.checkpoints import load_autoencoders
    from lopr.data import FrameData
    from lopr.modules import reconstruction_scores
    from ogmbench.data.store import OgmStore
    vaes, _, _ = load_autoencoders(runs / "lopr-autoencoder" / "autoencoder.safetensors")
    frames = FrameData(OgmStore.open(store), "val", ("ogm",),
                       {"ogm": vaes["ogm"].cfg.input_size}, max_frames=8)
    again = reconstruction_scores(vaes["ogm"], frames)
    assert again["IS_mean"] == pytest.approx(rec["held_out"]["val"]["IS_mean"], rel=1e-5)
    assert again["frames"] == rec["held_out"]["val"]["frames"] == 8
    _run(["train", "--model", "lopr", "--stage", "predictor", "--store", store, "--config",
          config, "--out", str(runs / "lopr-predictor"), "--no-progress"])
    pred_dir = runs / "lopr-predictor"
    for name in ("lopr-det", "lopr", "lopr-all"):
        assert (pred_dir / f"{name}.safetensors").is_file()
    for name in ("lopr-det", "lopr-all"):  # lopr shares lopr-all's code path (time budget)
        ckpt = pred_dir / f"{name}.safetensors"
        out = tiny_store / "results" / f"{name}.json"
        text = _run(["evaluate", "--model", name, "--store", store, "--checkpoint", str(ckpt),
                     "--max-windows", "3", "--samples", "2", "--out", str(out),
                     "--no-progress"])
        assert "IS_5->30" in text
        res = json.loads(out.read_text())
        assert res["model"]["name"] == name
        assert res["protocol"]["K"] == (1 if name == "lopr-det" else 2)
    files = [str(tiny_store / "results" / f"{n}.json") for n in ("lopr-det", "lopr-all")]
    board_csv = tiny_store / "leaderboard.csv"
    _run(["leaderboard", *files, "--out", str(board_csv)])
    rows = board_csv.read_text().splitlines()
    for name in ("lopr-det", "lopr-all"):
        assert any(row.startswith(name + ",") or f",{name}," in row for row in rows), rows
    # latents were written beside the store, keyed by the autoencoder hash
    assert any((tiny_store / "tiny.zarr.lopr-latents").iterdir())


def test_predictor_init_continues_from_a_previous_run(tiny_store):
    """`predictor_init` (the horizon-curriculum stage): a second predictor run starts from the
    first run's checkpoints. At lr 0 its written predictors equal the ones it started from."""
    from ogmbench.models.registry import load_checkpoint
    store, runs = str(tiny_store / "tiny.zarr"), tiny_store / "runs"
    if not (runs / "lopr-predictor" / "lopr.safetensors").is_file():
        test_train_evaluate_leaderboard(tiny_store)
    second = {**TINY, "predictor_init": "lopr-predictor",
              "predictor_training": {**TINY["predictor_training"], "future": 30, "lr": 0.0,
                                     "weight_decay": 0.0, "mask_steps": 0}}
    config = tiny_store / "second.json"
    config.write_text(json.dumps(second))
    _run(["train", "--model", "lopr", "--stage", "predictor", "--store", store, "--config",
          str(config), "--out", str(runs / "lopr-predictor-h30"), "--no-progress"])
    for name in ("lopr", "lopr-all"):
        before = load_checkpoint(runs / "lopr-predictor" / f"{name}.safetensors")
        after = load_checkpoint(runs / "lopr-predictor-h30" / f"{name}.safetensors")
        keys = [k for k in before.state_dict if k.startswith("predictor.")]
        assert keys and all((before.state_dict[k] == after.state_dict[k]).all() for k in keys)
        assert after.extra["initialised_from"]["sha256"] == before.sha256
    # a folder without the checkpoints is refused with one line
    missing = {**second, "predictor_init": "nowhere"}
    config.write_text(json.dumps(missing))
    result = CliRunner().invoke(main, ["train", "--model", "lopr", "--stage", "predictor",
                                       "--store", store, "--config", str(config), "--out",
                                       str(runs / "lopr-predictor-bad"), "--no-progress"])
    assert result.exit_code != 0
    assert "predictor_init" in result.output and "nowhere" in result.output
    assert "Traceback" not in result.output


def test_calibrate_writes_the_val_best_sharpness_line_and_the_evaluator_agrees(tiny_store):
    """`ogmbench calibrate` on a LOPR checkpoint tries each constant and rising line, writes
    the lowest val IS_5->30 into the checkpoint (weights unchanged), and the evaluator, run on
    that checkpoint (and with the line forced by --model-option), reproduces the sweep's rows."""
    from ogmbench.models.registry import load_checkpoint
    store, runs = str(tiny_store / "tiny.zarr"), tiny_store / "runs"
    if not (runs / "lopr-predictor" / "lopr.safetensors").is_file():
        test_train_evaluate_leaderboard(tiny_store)
    src, out = runs / "lopr-predictor" / "lopr.safetensors", tiny_store / "lopr-cal.safetensors"
    printed = _run(["calibrate", "--model", "lopr", "--checkpoint", str(src), "--store", store,
                    "--out", str(out), "--candidates", "1", "--candidates", "8"])
    assert "<- chosen" in printed
    ckpt = load_checkpoint(out, model="lopr")
    record = ckpt.extra["calibration"]
    rows = {(r["sharpness"], r["sharpness_end"]): r for r in record["sweep"]}
    assert set(rows) == {(1.0, None), (1.0, 8.0), (8.0, None)}
    best = min(record["sweep"], key=lambda r: r["IS_5->30"])
    assert record["split"] == "val" and record["calibrated_from"]["path"] == str(src)
    assert ckpt.config.get("sharpness", 1.0) == best["sharpness"]
    assert ckpt.config.get("sharpness_end") == best["sharpness_end"]
    assert all((ckpt.state_dict[k] == v).all() for k, v in load_checkpoint(src).state_dict.items())
    for forced, row in ((), best), (("sharpness=1", "sharpness_end=8"), rows[(1.0, 8.0)]):
        res_path = tiny_store / "results" / f"lopr-cal-{len(forced)}-val.json"
        _run(["evaluate", "--model", "lopr", "--store", store, "--checkpoint", str(out),
              "--split", "val", "--stride", "5", "--no-agent-metrics", "--out", str(res_path),
              "--no-progress", *[a for f in forced for a in ("--model-option", f)]])
        res = json.loads(res_path.read_text())
        scored = res["metrics"]["best_of_k"]["IS"]
        assert scored["IS_5->30"]["mean"] == pytest.approx(row["IS_5->30"], rel=1e-9)
        assert scored["IS_5->15"]["mean"] == pytest.approx(row["IS_5->15"], rel=1e-9)
        assert res["windows"]["count"] == row["windows"]
    assert rows[(1.0, 8.0)]["IS_5->30"] != rows[(1.0, None)]["IS_5->30"]


def test_calibrate_refuses_the_test_split_and_a_folder_out(tiny_store, tmp_path):
    from ogmbench.evaluation.calibrate import CalibrationError, calibrate
    from ogmbench.evaluation.evaluate import EvalConfig
    runs = tiny_store / "runs"
    if not (runs / "lopr-predictor" / "lopr.safetensors").is_file():
        test_train_evaluate_leaderboard(tiny_store)
    with pytest.raises(CalibrationError, match="val only"):
        calibrate("lopr-det", tiny_store / "tiny.zarr", tiny_store / "x.safetensors",
                  checkpoint=runs / "lopr-predictor" / "lopr-det.safetensors",
                  config=EvalConfig(split="test"))
    result = CliRunner().invoke(main, ["calibrate", "--model", "lopr-det", "--checkpoint",
                                       str(runs / "lopr-predictor" / "lopr-det.safetensors"),
                                       "--store", str(tiny_store / "tiny.zarr"),
                                       "--out", str(tmp_path)])
    assert result.exit_code == 1 and "is a folder" in result.output
    assert "Traceback" not in result.output

def test_posterior_z_experiment_scores_each_z_and_best_of_k_is_no_worse(tiny_store):
    from posterior_z import z_scores
    runs = tiny_store / "runs"
    if not (runs / "lopr-predictor" / "lopr.safetensors").is_file():
        test_train_evaluate_leaderboard(tiny_store)
    rows = {r["z"]: r for r in z_scores(str(tiny_store / "tiny.zarr"),
                                        str(runs / "lopr-predictor" / "lopr.safetensors"),
                                        windows=2, samples=3, horizon=30)}
    assert set(rows) == {"zero", "prior_first", "prior_best_of_3", "posterior_mean"}
    assert all(r["windows"] == 2 for r in rows.values())   # the val scene's 2 windows
    # best of 3 per window can only match or beat its first draw (selection on IS_5->30)
    assert rows["prior_best_of_3"]["IS_5->30"] <= rows["prior_first"]["IS_5->30"] + 1e-9
    from ogmbench.errors import OgmbenchError
    with pytest.raises(OgmbenchError, match="OGM-only"):
        z_scores(str(tiny_store / "tiny.zarr"), str(runs / "lopr-predictor" / "lopr-all.safetensors"),
                 model="lopr-all", windows=2, samples=2)


def test_predictor_init_refuses_weights_normalised_for_other_latents(tiny_store):
    from ogmbench.models.registry import load_forecaster, save_checkpoint
    store, runs = str(tiny_store / "tiny.zarr"), tiny_store / "runs"
    if not (runs / "lopr-predictor" / "lopr.safetensors").is_file():
        test_train_evaluate_leaderboard(tiny_store)
    other = runs / "other-predictor"
    for name in ("lopr", "lopr-all"):
        model, ckpt = load_forecaster(name, checkpoint=runs / "lopr-predictor" / f"{name}.safetensors")
        model.predictor.shift_ogm += 1.0          # as if fitted to another store's latents
        save_checkpoint(other / f"{name}.safetensors", model, ckpt.grid, config=ckpt.config,
                        extra=ckpt.extra)
    config = tiny_store / "other.json"
    config.write_text(json.dumps({**TINY, "predictor_init": "other-predictor"}))
    result = CliRunner().invoke(main, ["train", "--model", "lopr", "--stage", "predictor",
                                       "--store", store, "--config", str(config), "--out",
                                       str(runs / "lopr-predictor-other"), "--no-progress"])
    assert result.exit_code != 0 and "normalises ogm latents" in result.output, result.output
    assert "Traceback" not in result.output


# --------------------------------------------------------------------------------------------
# frame = "last_past" (the cpu-mc recipe)
# --------------------------------------------------------------------------------------------

def test_last_past_frame_run_trains_writes_its_options_and_evaluates_with_ego_pose(tiny_store):
    from ogmbench.models.registry import load_checkpoint
    store, runs = str(tiny_store / "tiny.zarr"), tiny_store / "runs"
    if not (runs / "lopr-autoencoder" / "autoencoder.safetensors").is_file():
        test_train_evaluate_leaderboard(tiny_store)
    mc = {**TINY, "frame": "last_past", "fill": "edge", "ego_motion": "cv",
          "speed_scales": [0.8, 1.2],
          "predictor_training": {**TINY["predictor_training"], "train_stride": 3}}
    config = tiny_store / "mc.json"
    config.write_text(json.dumps(mc))
    out = _run(["train", "--model", "lopr", "--stage", "predictor", "--store", store, "--config",
                str(config), "--out", str(runs / "lopr-predictor-mc"), "--no-progress"])
    assert "last past frame:" in out
    for name in ("lopr-det", "lopr", "lopr-all"):
        ckpt = load_checkpoint(runs / "lopr-predictor-mc" / f"{name}.safetensors", model=name)
        speeds = [1.0] if name == "lopr-det" else [0.8, 1.2]   # lopr-det: one sample
        assert ckpt.config["frame"] == "last_past" and ckpt.config["speed_scales"] == speeds
    res_path = tiny_store / "results" / "lopr-mc.json"
    _run(["evaluate", "--model", "lopr", "--store", store, "--checkpoint",
          str(runs / "lopr-predictor-mc" / "lopr.safetensors"), "--max-windows", "2",
          "--samples", "2", "--out", str(res_path), "--no-progress"])
    res = json.loads(res_path.read_text())
    assert res["model"]["inputs"] == ["ogm", "ego_pose"]
    bad = {**mc, "frame": "world"}
    config.write_text(json.dumps(bad))
    result = CliRunner().invoke(main, ["train", "--model", "lopr", "--stage", "predictor",
                                       "--store", store, "--config", str(config), "--out",
                                       str(runs / "lopr-predictor-bad"), "--no-progress"])
    assert result.exit_code != 0 and "frame must be one of" in result.output
    assert "Traceback" not in result.output


def test_copy_last_reference_rolls_out_the_last_latent_and_scores_through_the_cli(tiny_store):
    import torch

    from copy_last import copy_last_forecaster, main as copy_last_main
    from ogmbench.data.store import OgmStore
    from ogmbench.models.registry import load_checkpoint
    store, runs = str(tiny_store / "tiny.zarr"), tiny_store / "runs"
    if not (runs / "lopr-predictor" / "lopr-det.safetensors").is_file():
        test_train_evaluate_leaderboard(tiny_store)
    ckpt = str(runs / "lopr-predictor" / "lopr-det.safetensors")
    model = copy_last_forecaster(ckpt, OgmStore.open(store).grid)
    past = torch.randn(2, 5, *model.predictor.latent_shapes["ogm"])
    roll = model.predictor.rollout({"ogm": past}, 4, torch.randn(2, model.predictor.cfg.z_stoch))
    torch.testing.assert_close(roll, past[:, -1:].expand(-1, 4, -1, -1, -1))
    out = tiny_store / "copy-last.safetensors"
    copy_last_main(["--store", store, "--checkpoint", ckpt, "--write", str(out)])
    assert load_checkpoint(out, model="lopr-det").config["frame"] == "last_past"
    res_path = tiny_store / "results" / "copy-last.json"
    _run(["evaluate", "--model", "lopr-det", "--checkpoint", str(out), "--store", store,
          "--split", "val", "--max-windows", "3", "--samples", "2", "--label", "copy-last",
          "--no-agent-metrics", "--out", str(res_path), "--no-progress"])
    res = json.loads(res_path.read_text())
    assert res["label"] == "copy-last" and res["protocol"]["K"] == 2
    assert res["model"]["forecast_protocol"]["samples_vary"] == "ego speed"


@pytest.mark.parametrize("decoded", [False, True], ids=["latent", "decoded"])
def test_best_of_many_fine_tune_trains_lopr_all_only_and_its_start_competes(tiny_store, decoded):
    """The cpu-mc-bom stage: lopr-all alone, from the last-past-frame run's checkpoint, under
    the best-of-many loss; the starting weights are scored first (step 0) and stay a candidate,
    so at lr 0 the written predictor is the one it started from and says so. ``decoded``: with
    cpu-mc-dec's decoded-frame L1 and seen-only probe."""
    from ogmbench.models.registry import load_checkpoint
    store, runs = str(tiny_store / "tiny.zarr"), tiny_store / "runs"
    if not (runs / "lopr-predictor-mc" / "lopr-all.safetensors").is_file():
        test_last_past_frame_run_trains_writes_its_options_and_evaluates_with_ego_pose(tiny_store)
    bom = {**TINY, "frame": "last_past", "fill": "edge", "ego_motion": "cv",
           "speed_scales": [0.8, 1.2], "predictor_init": "lopr-predictor-mc",
           "predictor": {**TINY["predictor"], "z_to_tokens": True},
           "predictor_training": {**TINY["predictor_training"], "train_stride": 3, "lr": 0.0,
                                  "weight_decay": 0.0, "det_steps": 0, "low_steps": 2,
                                  "high_steps": 0, "ramp_steps": 0, "mask_steps": 0,
                                  "unconditioned": False, "train_samples": 3}}
    if decoded:
        bom["predictor_training"].update(decoded_weight=2.0, decoded_frames=2,
                                         probe_seen_only=True, z_tokens_init_std=0.3)
    config = tiny_store / f"bom-{decoded}.json"
    config.write_text(json.dumps(bom))
    out_dir = runs / f"lopr-predictor-bom-{decoded}"
    _run(["train", "--model", "lopr", "--stage", "predictor", "--store", store, "--config",
          str(config), "--out", str(out_dir), "--no-progress"])
    assert not (out_dir / "lopr.safetensors").exists()
    assert not (out_dir / "lopr-det.safetensors").exists()
    before = load_checkpoint(runs / "lopr-predictor-mc" / "lopr-all.safetensors")
    after = load_checkpoint(out_dir / "lopr-all.safetensors", model="lopr-all")
    keys = [k for k in before.state_dict if k.startswith("predictor.")]
    assert keys and all((before.state_dict[k] == after.state_dict[k]).all() for k in keys)
    assert after.extra["initialised_from"]["sha256"] == before.sha256
    assert after.extra["selected_on_val"]["step"] == 0    # lr 0: no later step scores better
    assert after.extra["stage"] == "initial weights"
    summary = json.loads((out_dir / "lopr-all" / "train_summary.json").read_text())
    assert summary["steps"] == 2
    starts = {label: v["IS_best_of_2"] for label, v in summary["initial_val"].items()}
    # with a random z projection, the stage's real start is offered too; lr 0 keeps the best
    assert set(starts) == ({"predictor_init", "predictor_init + random z_tokens"} if decoded
                           else {"predictor_init"})
    assert after.extra["selected_on_val"]["score"] == min(starts.values())
    assert starts[after.extra["selected_on_val"]["label"]] == min(starts.values())   # which start


def test_z_noise_control_is_the_checkpoint_plus_the_seeded_z_projection(tiny_store):
    """`python scripts/experiments/z_noise.py`: every weight of the source is kept, z_tokens is
    the projection LoprPredictor.init_z_tokens draws from that seed, and it loads as the model."""
    import torch

    from z_noise import main as z_noise_main
    from lopr.predictor import LoprPredictor
    from ogmbench.models.registry import load_checkpoint, load_forecaster
    runs = tiny_store / "runs"
    if not (runs / "lopr-predictor-mc" / "lopr-all.safetensors").is_file():
        test_last_past_frame_run_trains_writes_its_options_and_evaluates_with_ego_pose(tiny_store)
    src, out = runs / "lopr-predictor-mc" / "lopr-all.safetensors", tiny_store / "z-noise.safetensors"
    z_noise_main(["--checkpoint", str(src), "--out", str(out), "--std", "0.5", "--seed", "3"])
    before, after = load_checkpoint(src), load_checkpoint(out, model="lopr-all")
    assert all((after.state_dict[k] == v).all() for k, v in before.state_dict.items())
    assert after.config["predictor"]["z_to_tokens"] and after.extra["z_noise_control"]["std"] == 0.5
    model, _ = load_forecaster("lopr-all", checkpoint=out)
    cfg = model.predictor.cfg
    reference = LoprPredictor(cfg, model.predictor.latent_shapes)
    reference.init_z_tokens(0.5, torch.Generator().manual_seed(3))
    torch.testing.assert_close(model.predictor.z_tokens.weight, reference.z_tokens.weight)
    assert float(model.predictor.z_tokens.weight.abs().sum()) > 0
