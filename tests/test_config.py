"""The one config loader (ogmbench.config_loader.from_dict), through every config class that uses it."""
import dataclasses
import json
from dataclasses import dataclass

import pytest

from ogmbench.config_loader import ConfigError, from_dict, to_dict
from ogmbench.models.training import TrainingError, resolve_config
from baselines.configs import PRESETS as BASELINE_PRESETS
from baselines.configs import model_config, preset_from_fields
from lopr.config import CPU, PAPER, LoprConfig
from lopr.train import load_config


@dataclass(frozen=True)
class Inner:
    sizes: tuple[int, ...] = (1, 2)
    name: str = "a"

    def __post_init__(self):
        if not self.sizes:
            raise ValueError("sizes must not be empty")


@dataclass(frozen=True)
class Outer:
    inner: Inner = Inner(name="outer default")
    grid: tuple[tuple[int, int], ...] = ()
    steps: int = 3


def test_lists_become_tuples_and_nested_dicts_merge_over_the_base():
    cfg = from_dict(Outer, {"inner": {"sizes": [4]}, "grid": [[1, 2], [3, 4]]}, "x.json")
    assert cfg == Outer(inner=Inner(sizes=(4,), name="outer default"), grid=((1, 2), (3, 4)))
    base = Outer(steps=9)
    assert from_dict(Outer, {"inner": {"name": "b"}}, "x.json", base=base) == \
        Outer(inner=Inner(name="b"), steps=9)
    assert from_dict(Outer, to_dict(cfg), "x.json") == cfg
    assert from_dict(Outer, cfg) is cfg


@pytest.mark.parametrize("data, message", [
    ({"stpes": 1}, r"^x\.json: unknown config field\(s\) stpes; Outer fields: inner, grid, steps$"),
    ({"inner": {"nmae": 1}}, r"^x\.json: unknown config field\(s\) inner\.nmae; Inner fields"),
    ({"inner": {"sizes": []}}, r"^x\.json: sizes must not be empty$"),
    ({"inner": 5}, r"^x\.json: inner must be an object of Inner fields, got int$"),
])
def test_errors_name_the_field_and_the_file(data, message):
    with pytest.raises(ConfigError, match=message) as info:
        from_dict(Outer, data, "x.json")
    # a user error (one line in the CLI), and a TypeError as a bad constructor keyword is
    assert isinstance(info.value, TrainingError) and isinstance(info.value, TypeError)


def test_lopr_file_merges_over_its_preset_and_names_a_bad_field(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"preset": "cpu", "camera": {"latent_size": 8},
                                "predictor": {"d_embed": 64}}))
    cfg = load_config(str(path))
    assert cfg.camera == dataclasses.replace(CPU.camera, latent_size=8)
    assert cfg.predictor.d_embed == 64 and cfg.ogm == CPU.ogm
    assert LoprConfig.from_dict(to_dict(PAPER)) == PAPER
    path.write_text(json.dumps({"camera": {"latnet_size": 8}}))
    with pytest.raises(TrainingError, match=rf"^{path}: unknown config field\(s\) camera\.latnet_size"):
        load_config(str(path))


def test_baseline_presets_and_architecture_overrides_use_the_loader():
    p = preset_from_fields("simvp", {"preset": "cpu", "max_steps": 7, "hid_s": 4}, "cfg.json")
    assert (p.train.max_steps, p.arch.hid_s) == (7, 4)
    assert p.arch.hid_t == BASELINE_PRESETS["simvp"]["cpu"].arch.hid_t
    arch = model_config("predrnn-v2", {"num_hidden": [8, 8]})
    assert arch.num_hidden == (8, 8)
    with pytest.raises(ConfigError, match="^predrnn-v2: unknown config field"):
        model_config("predrnn-v2", {"bogus": 1})


def test_resolve_config_reads_a_file(tmp_path):
    path = tmp_path / "o.json"
    path.write_text(json.dumps({"steps": 5, "inner": {"sizes": [7]}}))
    assert resolve_config(Outer, {"default": Outer()}, str(path)) == \
        Outer(inner=Inner(sizes=(7,), name="outer default"), steps=5)
    assert resolve_config(Outer, {"default": Outer(steps=1)}, "default").steps == 1
