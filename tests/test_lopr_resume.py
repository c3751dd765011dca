"""Both LOPR stages survive an interruption: a run stopped part-way and continued with
``--resume`` reaches the same step count and follows the same schedule as an uninterrupted
run, and each stage leaves its train report (loss curves + train_summary.json)."""
from __future__ import annotations

import json

import pytest

from ogmbench.grid import GridSpec
from ogmbench.models.train_report import read_lightning_logs
from ogmbench.models.training import TrainingError, TrainRequest
from lopr.train import train
from tests.conftest import SceneSpec, write_synthetic_store

TINY_AE = {"base_channels": 4, "latent_size": 4, "patch": 1, "channel_mults": [1, 2, 2, 2], "blocks": 1,
           "full_res_blocks": False, "attn_resolutions": [], "mid_attention": False,
           "disc_channels": 4, "disc_layers": 2, "disc_scales": 1}
CONFIG = {
    "preset": "cpu", "ogm": TINY_AE,
    "autoencoder": {"batch_size": 4, "adv_start": 1, "path_every": 2, "r1_every": 2,
                    "val_frames": 8, "val_every": 2},
    "predictor": {"d_embed": 32, "d_ff": 32, "z_stoch": 8, "quadrants": 2, "n_dec": 1,
                  "n_heads": 2},
    # the schedules change inside the 12 steps: teacher forcing ends at 6, masking at 6,
    # deterministic -> low at 4, low -> high at 8; lightning logs every 10 steps
    "predictor_training": {"batch_size": 4, "det_steps": 4, "low_steps": 4, "high_steps": 4,
                           "ramp_steps": 2, "teacher_forcing": 0.5, "teacher_forcing_steps": 6,
                           "mask_steps": 6, "val_every": 6, "val_windows": 2,
                           "val_samples": 2},
}
SCHEDULED = ("train/beta", "train/teacher_forcing", "train/mask_prob")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("lopr_resume")
    write_synthetic_store(root / "s.zarr", {"a": SceneSpec(frames=40, split="train"),
                                            "b": SceneSpec(frames=30, split="val")},
                          grid=GridSpec(32, 32, 1.0))
    (root / "c.json").write_text(json.dumps(CONFIG))
    return root


def _request(root, out, stage, steps, resume=False):
    return TrainRequest(model="lopr", store=str(root / "s.zarr"), out=str(out),
                        config=str(root / "c.json"), stage=stage, max_steps=steps,
                        resume=resume, progress=False, accelerator="cpu")


def test_autoencoder_and_predictor_resume_same_steps_and_schedule(store, tmp_path):
    ae = tmp_path / "lopr-autoencoder"
    train(_request(store, ae, "autoencoder", 1))
    train(_request(store, ae, "autoencoder", 3, resume=True))
    summary = json.loads((ae / "train_summary.json").read_text())
    assert summary["optimizer_steps"] == 6            # 3 iterations x (G + D)
    assert summary["optimizer_steps_this_attempt"] == 4   # continued, not restarted
    assert summary["resumed"] is True
    assert (ae / "loss_curves.csv").is_file()

    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train(_request(store, straight, "predictor", 12))
    train(_request(store, resumed, "predictor", 5))
    train(_request(store, resumed, "predictor", 12, resume=True))
    runs = {}
    for out in (straight, resumed):
        summary = json.loads((out / "lopr" / "train_summary.json").read_text())
        assert summary["steps"] == 12
        runs[out.name] = read_lightning_logs(out / "lopr")
        for name in ("lopr-det", "lopr"):
            assert (out / f"{name}.safetensors").is_file()
        assert (out / "lopr" / "loss_curves.png").is_file()
    summary = json.loads((resumed / "lopr" / "train_summary.json").read_text())
    assert summary["resumed"] and summary["steps_this_attempt"] == 7   # continued from 5
    logged = [s for s, row in runs["straight"].items() if "train/beta" in row]
    assert logged, "no scheduled value logged"
    for step in logged:
        for key in SCHEDULED:
            assert runs["resumed"][step][key] == pytest.approx(runs["straight"][step][key])
    # the resumed attempt logged its own steps after the restart (a second log version)
    assert len(list((resumed / "lopr" / "logs").glob("version_*"))) == 2


def test_resume_without_checkpoint_is_refused(store, tmp_path):
    with pytest.raises(TrainingError, match="--resume"):
        train(_request(store, tmp_path / "none", "autoencoder", 2, resume=True))
