"""Forecaster registry, the last-frame baseline, and safe checkpoints."""
from __future__ import annotations

import pathlib

import pytest
import torch
from click.testing import CliRunner

from ogmbench.grid import GridSpec
from ogmbench.models.registry import (CheckpointError, Forecaster, UnknownForecasterError,
                                      available_forecasters, count_parameters, create_forecaster,
                                      describe_forecasters, file_sha256, load_checkpoint,
                                      load_forecaster, save_checkpoint)
from baselines.last_frame import LastFrame


class TinyConv(torch.nn.Module):
    """A forecaster with weights, not registered: checkpoints of 'another model'."""

    name = "tiny-conv"
    stochastic = False
    inputs = ("ogm",)

    def __init__(self, channels: int = 2):
        super().__init__()
        self.conv = torch.nn.Conv2d(5, channels, 3, padding=1)

    def predict(self, batch, horizon, num_samples=1):
        x = torch.sigmoid(self.conv(batch["ogm"]))[:, :1]
        return x[:, None].expand(-1, 1, horizon, -1, -1).contiguous()


def test_registry_finds_last_frame_through_entry_points():
    assert "last-frame" in available_forecasters()
    model = create_forecaster("last-frame", grid=GridSpec(32, 32, 1.0))
    assert isinstance(model, LastFrame) and isinstance(model, Forecaster)
    assert model.grid == GridSpec(32, 32, 1.0)
    assert (model.name, model.stochastic, model.inputs) == ("last-frame", False, ("ogm",))


def test_unknown_name_lists_the_installed_ones():
    with pytest.raises(UnknownForecasterError, match=r"unknown model 'nope'.*last-frame"):
        create_forecaster("nope")


def test_last_frame_repeats_the_last_past_grid():
    ogm = torch.rand(3, 5, 8, 8)
    pred = LastFrame().predict({"ogm": ogm}, horizon=7, num_samples=10)
    assert pred.shape == (3, 1, 7, 8, 8) and pred.dtype == torch.float32
    for t in range(7):
        assert torch.equal(pred[:, 0, t], ogm[:, -1])
    assert count_parameters(LastFrame()) == 0


def test_describe_lists_last_frame_with_its_facts():
    info = {i.name: i for i in describe_forecasters()}["last-frame"]
    assert (info.stochastic, info.inputs, info.parameters, info.error) == (False, ("ogm",), 0, None)


def test_models_command_prints_one_line_per_forecaster():
    from ogmbench.cli.main import main
    result = CliRunner().invoke(main, ["models"])
    assert result.exit_code == 0, result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == len(available_forecasters())
    line = next(ln for ln in lines if ln.startswith("last-frame"))
    assert "deterministic" in line and "inputs: ogm" in line and "0 params" in line


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_checkpoint_round_trip_and_hash(tmp_path, suffix):
    model = TinyConv(channels=3)
    grid = GridSpec(32, 32, 1.0)
    path = tmp_path / f"tiny{suffix}"
    digest = save_checkpoint(path, model, grid, config={"channels": 3}, extra={"epoch": 4})
    assert digest == file_sha256(path) and len(digest) == 64
    ckpt = load_checkpoint(path, model="tiny-conv", grid=grid)
    assert (ckpt.model, ckpt.grid, ckpt.config, ckpt.extra) == ("tiny-conv", grid,
                                                                {"channels": 3}, {"epoch": 4})
    assert ckpt.sha256 == digest
    fresh = TinyConv(channels=3)
    fresh.load_state_dict(ckpt.state_dict)
    for key, value in model.state_dict().items():
        assert torch.equal(fresh.state_dict()[key], value)
    assert count_parameters(model) == 5 * 3 * 9 + 3


def test_checkpoint_of_another_model_or_grid_is_refused(tmp_path):
    grid = GridSpec(32, 32, 1.0)
    other = tmp_path / "tiny.safetensors"
    save_checkpoint(other, TinyConv(), grid)
    with pytest.raises(CheckpointError, match="belongs to model 'tiny-conv', not 'last-frame'"):
        load_forecaster("last-frame", grid=grid, checkpoint=other)
    small = tmp_path / "lf64.safetensors"
    save_checkpoint(small, LastFrame(), GridSpec(64, 64, 0.5))
    with pytest.raises(CheckpointError, match="64x64 cells at 0.5 m grid; the store has a 32x32"):
        load_forecaster("last-frame", grid=grid, checkpoint=small)
    model, ckpt = load_forecaster("last-frame", grid=GridSpec(64, 64, 0.5), checkpoint=small)
    assert isinstance(model, LastFrame) and ckpt.sha256 == file_sha256(small)


def test_weights_that_do_not_fit_are_refused(tmp_path):
    path = tmp_path / "mislabelled.pt"
    save_checkpoint(path, TinyConv(), GridSpec(32, 32, 1.0))
    blob = torch.load(path, weights_only=True)
    blob["model"] = "last-frame"  # right name, wrong weights
    torch.save(blob, path)
    with pytest.raises(CheckpointError, match="weights do not fit model 'last-frame'"):
        load_forecaster("last-frame", grid=GridSpec(32, 32, 1.0), checkpoint=path)


def test_a_misfit_names_the_first_bad_key():
    from ogmbench.models.registry import state_dict_misfit

    want = {"a.weight": torch.zeros(3, 2), "b.bias": torch.zeros(4)}
    assert state_dict_misfit(want, dict(want)) == ""
    text = state_dict_misfit(want, {"a.weight": torch.zeros(2, 3), "c": torch.zeros(1)})
    assert "1 missing, first 'b.bias'" in text and "1 unexpected, first 'c'" in text
    assert "first 'a.weight': (2, 3) in the checkpoint, (3, 2) in the model" in text


class _Evil:
    """Unpickling this would run code (touch a marker file)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.marker),))


def test_loading_never_unpickles_objects(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    torch.save({"ogmbench_checkpoint": 1, "model": "last-frame",
                "grid": GridSpec(32, 32, 1.0).to_dict(), "state_dict": {},
                "payload": _Evil(marker)}, path)
    with pytest.raises(CheckpointError, match="cannot read checkpoint safely") as err:
        load_checkpoint(path)
    assert not marker.exists()
    assert "weights_only=False" not in str(err.value) and "pickled objects" in str(err.value)


def test_foreign_files_are_not_checkpoints(tmp_path):
    plain = tmp_path / "plain.pt"
    torch.save({"weight": torch.zeros(2)}, plain)
    with pytest.raises(CheckpointError, match="not an ogmbench checkpoint"):
        load_checkpoint(plain)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="cannot read checkpoint safely"):
        load_checkpoint(junk)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
