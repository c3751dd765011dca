"""Checkpoints shipped with a model's package (``<package>/weights/manifest.json``).

The mechanism is tested with a throw-away plug-in package written into a temporary folder; the
checkpoints that ogmbench itself ships are checked against their manifest (sha256, loading, a
2-window evaluation through the CLI).
"""
from __future__ import annotations

import json
import sys
from importlib.metadata import EntryPoint

import pytest
import torch
from click.testing import CliRunner

from ogmbench.cli.main import main
from ogmbench.grid import GridSpec
from ogmbench.models import registry as registry
from ogmbench.models.registry import (CheckpointError, available_forecasters, file_sha256,
                                      load_forecaster, resolve_checkpoint, save_checkpoint,
                                      shipped_checkpoint)
from tests.conftest import SceneSpec, write_synthetic_store

GRID = GridSpec(32, 32, 1.0)

PLUGIN = '''
import torch

class Blur(torch.nn.Module):
    """A one-weight forecaster: the last frame times a learned scale."""
    name = "blur-test"
    stochastic = False
    inputs = ("ogm",)

    def __init__(self, grid=None):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.ones(()))

    def predict(self, batch, horizon, num_samples=1):
        last = (batch["ogm"][:, -1] * self.scale).clamp(0, 1)
        return last[:, None, None].expand(-1, 1, horizon, -1, -1).contiguous()
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """A package ``blurpkg`` with a model ``blur-test`` and, if asked, a shipped checkpoint."""
    pkg = tmp_path / "blurpkg"
    (pkg / "weights").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "model.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    eps = dict(registry._entry_points())
    eps["blur-test"] = EntryPoint("blur-test", "blurpkg.model:Blur", registry.ENTRY_POINT_GROUP)
    monkeypatch.setattr(registry, "_entry_points", lambda: eps)

    def ship(scale: float) -> str:
        model = registry.create_forecaster("blur-test")
        with torch.no_grad():
            model.scale.fill_(scale)
        sha = save_checkpoint(pkg / "weights" / "blur-test.safetensors", model, GRID)
        (pkg / "weights" / "manifest.json").write_text(json.dumps({"checkpoints": {
            "blur-test": {"file": "blur-test.safetensors", "sha256": sha, "steps": 7}}}))
        return sha

    yield ship
    sys.modules.pop("blurpkg.model", None)
    sys.modules.pop("blurpkg", None)


@pytest.fixture
def store(tmp_path):
    return write_synthetic_store(tmp_path / "s.zarr", {"a": SceneSpec(frames=40, split="test")},
                                 grid=GRID)


def test_a_learned_model_without_weights_is_refused_not_scored(plugin, store, tmp_path):
    assert shipped_checkpoint("blur-test") is None
    with pytest.raises(CheckpointError, match="no checkpoint is shipped"):
        resolve_checkpoint("blur-test", None)
    r = CliRunner().invoke(main, ["evaluate", "--model", "blur-test", "--store", str(store.path),
                                  "--out", str(tmp_path / "r.json"), "--no-progress"])
    assert r.exit_code != 0 and not (tmp_path / "r.json").exists()
    assert "Error: blur-test: a learned model and no checkpoint is shipped" in r.output
    assert "Traceback" not in r.output
    # a training-free model needs no weights
    assert resolve_checkpoint("last-frame", None) == (None, None)


def test_evaluate_uses_the_shipped_checkpoint_and_says_which(plugin, store, tmp_path):
    sha = plugin(0.5)
    shipped = shipped_checkpoint("blur-test")
    assert shipped.sha256 == sha == file_sha256(shipped.path)
    r = CliRunner().invoke(main, ["evaluate", "--model", "blur-test", "--store", str(store.path),
                                  "--max-windows", "2", "--out", str(tmp_path / "r.json"),
                                  "--no-progress"])
    assert r.exit_code == 0, r.output
    assert f"shipped checkpoint blur-test.safetensors (sha256 {sha[:12]} as loaded, 7 training" in r.output
    results = json.loads((tmp_path / "r.json").read_text())
    assert json.dumps(results).count(sha) >= 1          # the results record the weights used
    model, ckpt = load_forecaster("blur-test", grid=GRID, checkpoint=shipped.path)
    assert float(model.scale.detach()) == 0.5 and ckpt.sha256 == sha
    # a given checkpoint wins over the shipped one
    other = tmp_path / "other.safetensors"
    m = registry.create_forecaster("blur-test")
    save_checkpoint(other, m, GRID)
    assert resolve_checkpoint("blur-test", other) == (other, None)


def test_models_lists_shipped_checkpoints(plugin):
    r = CliRunner().invoke(main, ["models"])
    line = next(x for x in r.output.splitlines() if x.startswith("blur-test"))
    assert "no shipped checkpoint" in line
    plugin(1.0)
    r = CliRunner().invoke(main, ["models"])
    line = next(x for x in r.output.splitlines() if x.startswith("blur-test"))
    assert "shipped: blur-test.safetensors" in line
    assert "shipped 1 tensor values; 1 params at the default config" in line  # its one scale
    last = next(x for x in r.output.splitlines() if x.startswith("last-frame"))
    assert "no weights" in last


SHIPPED = [n for n in available_forecasters() if shipped_checkpoint(n) is not None]
# checkpoints shipped for another protocol than the default's (``--protocol``)
VARIANTS = [(n, p) for n in SHIPPED for p in ("paper", "compensated")
            if shipped_checkpoint(n, p) is not None
            and shipped_checkpoint(n, p).path != shipped_checkpoint(n).path]


def test_shipped_checkpoints_stay_within_80_mb_in_all():
    files = [shipped_checkpoint(n).path for n in SHIPPED] + \
        [shipped_checkpoint(n, p).path for n, p in VARIANTS]
    assert sum(f.stat().st_size for f in files) <= 80 * 2 ** 20


@pytest.mark.skipif(not VARIANTS, reason="no checkpoint of a second protocol is shipped")
@pytest.mark.parametrize("name,protocol", VARIANTS)
def test_each_protocol_variant_matches_its_manifest_and_declares_its_protocol(name, protocol):
    from ogmbench.models.frames import describe_protocol
    shipped = shipped_checkpoint(name, protocol)
    assert file_sha256(shipped.path) == shipped.sha256 and shipped.record["protocol"] == protocol
    model, _ = load_forecaster(name, checkpoint=shipped.path)
    assert describe_protocol(model)["name"] == protocol


@pytest.mark.skipif(not SHIPPED, reason="this installation ships no trained checkpoint yet")
@pytest.mark.parametrize("name", SHIPPED)
def test_each_shipped_checkpoint_matches_its_manifest_and_evaluates(name, tmp_path):
    shipped = shipped_checkpoint(name)
    assert file_sha256(shipped.path) == shipped.sha256
    assert shipped.path.stat().st_size <= 15 * 2 ** 20
    for key in ("command", "store_recipe", "steps", "train_wall_s", "machine", "protocol"):
        assert key in shipped.record, key
    _, ckpt = load_forecaster(name, checkpoint=shipped.path)
    from ogmbench.models.frames import describe_protocol   # the manifest says what the file declares
    model, _ = load_forecaster(name, checkpoint=shipped.path)
    assert describe_protocol(model)["name"] == shipped.record["protocol"]
    # camera and map too: lopr-all reads them (one camera, three map layers, as the benchmark store)
    store = write_synthetic_store(tmp_path / "s.zarr", {"a": SceneSpec(frames=40, split="test")},
                                  grid=ckpt.grid, camera=True, map=True)
    r = CliRunner().invoke(main, ["evaluate", "--model", name, "--store", str(store.path),
                                  "--max-windows", "2", "--samples", "2",
                                  "--out", str(tmp_path / "r.json"), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "shipped checkpoint" in r.output
    # `ogmbench models` shows what the shipped model reads, as the evaluator records it
    model, _ = load_forecaster(name, checkpoint=shipped.path)
    assert registry._shipped_facts(name)["shipped_inputs"] == tuple(model.inputs)
    assert json.loads((tmp_path / "r.json").read_text())["model"]["inputs"] == list(model.inputs)


def test_ship_checkpoint_copies_into_the_package_and_records_the_run(plugin, tmp_path):
    from ship_checkpoint import ship

    model = registry.create_forecaster("blur-test")
    with torch.no_grad():
        model.scale.fill_(0.5)
    trained = tmp_path / "run" / "blur-test.safetensors"
    trained.parent.mkdir()
    save_checkpoint(trained, model, GRID, extra={"selected_by": "best val IS_5->15"})
    (tmp_path / "run" / "train_summary.json").write_text(json.dumps(
        {"steps": 12, "wall_s": 3.0, "wall_s_all_attempts": 5.5, "load_1min_mean": 1.9,
         "machine": {"cpu_count": 2}}))
    record = ship("blur-test", trained, tmp_path / "run", "ogmbench train --model blur-test",
                  {"name": "bench", "seed": 26})
    shipped = shipped_checkpoint("blur-test")
    assert shipped.path.parent == tmp_path / "blurpkg" / "weights"
    assert file_sha256(shipped.path) == shipped.sha256 == file_sha256(trained)
    assert shipped.record == record
    assert (record["steps"], record["train_wall_s"]) == (12, 5.5)
    assert "load_1min_mean" not in record          # the manifest keeps no load figures
    assert record["selected"] == "best val IS_5->15" and record["store_recipe"]["seed"] == 26
    loaded, _ = load_forecaster("blur-test", checkpoint=shipped.path)
    assert float(loaded.scale) == 0.5


def test_a_new_default_of_another_protocol_keeps_the_old_one_under_its_protocol(plugin, store,
                                                                                 tmp_path):
    from ship_checkpoint import ship

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "train_summary.json").write_text(json.dumps({"steps": 3, "wall_s": 1.0}))
    paper, compensated = tmp_path / "run" / "paper.safetensors", tmp_path / "run" / "c.safetensors"
    save_checkpoint(paper, registry.create_forecaster("blur-test"), GRID)
    save_checkpoint(compensated, registry.create_forecaster("blur-test"), GRID,
                    config={"frame": "last_past"})
    ship("blur-test", paper, tmp_path / "run", "paper run", {"name": "bench"})
    ship("blur-test", compensated, tmp_path / "run", "compensated run", {"name": "bench"})
    assert shipped_checkpoint("blur-test").record["protocol"] == "compensated"
    kept = shipped_checkpoint("blur-test", "paper")
    assert kept.record["command"] == "paper run" and file_sha256(kept.path) == file_sha256(paper)
    assert shipped_checkpoint("blur-test", "compensated").sha256 == file_sha256(compensated)
    r = CliRunner().invoke(main, ["evaluate", "--model", "blur-test", "--protocol", "paper",
                                  "--store", str(store.path), "--max-windows", "2",
                                  "--out", str(tmp_path / "r.json"), "--no-progress"])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["model"]["checkpoint_sha256"] == file_sha256(paper)
    assert res["model"]["forecast_protocol"]["name"] == "paper"


def test_ship_checkpoint_of_two_stages_records_each_and_sums_their_wall(plugin, tmp_path):
    from ship_checkpoint import ship

    trained = tmp_path / "pred" / "blur-test.safetensors"
    for name, summary in {"ae": {"stage": "autoencoder", "iterations": 40, "wall_s": 7.0,
                                 "resumed": True},
                          "pred": {"stage": "predictor", "steps": 12, "wall_s": 3.0,
                                   "resumed": False, "machine": {"cpu_count": 2}}}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "train_summary.json").write_text(json.dumps(summary))
    calibration = {"split": "val", "stride": 5, "samples": 10, "criterion": "IS_5->30",
                   "chosen": 3.0, "sweep": [{"sharpness": 3.0, "IS_5->30": 17.5}],
                   "store": "/somewhere/bench.zarr"}
    save_checkpoint(trained, registry.create_forecaster("blur-test"), GRID,
                    extra={"calibration": calibration})
    record = ship("blur-test", trained, [tmp_path / "ae", tmp_path / "pred"], "two stages",
                  {"name": "bench"})
    # the chosen setting and how it was chosen; the sweep stays in the checkpoint's metadata
    assert record["calibration"] == {k: v for k, v in calibration.items()
                                     if k not in ("store", "sweep")}
    assert record["steps"] == 12 and record["machine"] == {"cpu_count": 2}
    assert [(s["stage"], s["steps"], s["wall_s"], s["wall_covers"]) for s in record["stages"]] \
        == [("autoencoder", 40, 7.0, "the last attempt only"), ("predictor", 12, 3.0, "all attempts")]
    assert record["train_wall_s"] == 10.0
    assert shipped_checkpoint("blur-test").record == record


def test_a_replaced_shipped_checkpoint_is_refused(plugin, store, tmp_path):
    """The manifest's sha256 is checked before a shipped checkpoint is used."""
    plugin(0.5)
    shipped = shipped_checkpoint("blur-test")
    other = registry.create_forecaster("blur-test")
    save_checkpoint(shipped.path, other, GRID)  # same model, other bytes: not what was shipped
    with pytest.raises(CheckpointError, match="is not the .* its manifest lists"):
        resolve_checkpoint("blur-test", None)
    r = CliRunner().invoke(main, ["evaluate", "--model", "blur-test", "--store", str(store.path),
                                  "--out", str(tmp_path / "r.json"), "--no-progress"])
    assert r.exit_code != 0 and not (tmp_path / "r.json").exists()
    assert "its manifest lists; reinstall ogmbench" in r.output and "Traceback" not in r.output
