"""LOPR's files: the autoencoders of the first stage (one safetensors file, configs as
metadata) and the forecaster checkpoints the predictor stage writes (through
``ogmbench.models.registry.save_checkpoint``). No pickles."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from ogmbench.config_loader import from_dict
from ogmbench.models.frames import split_config
from ogmbench.models.registry import file_sha256, save_checkpoint
from ogmbench.models.training import TrainingError
from lopr.autoencoder import VAE
from lopr.config import AutoencoderConfig, LoprConfig
from lopr.predictor import LoprPredictor

AE_FILE = "autoencoder.safetensors"


def save_autoencoders(path: Path, vaes: dict, cfg: LoprConfig, extra: dict | None = None) -> str:
    """{modality: VAE} -> one safetensors file; :return: its sha256."""
    from safetensors.torch import save_file
    state = {f"{m}.{k}": v.detach().cpu().contiguous()
             for m, vae in vaes.items() for k, v in vae.state_dict().items()}
    meta = {"configs": {m: dataclasses.asdict(getattr(cfg, m)) for m in vaes}, **(extra or {})}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(path), metadata={"lopr_autoencoder": json.dumps(meta)})
    return file_sha256(path)


def load_autoencoders(path: str | Path) -> tuple[dict[str, VAE], dict, str]:
    """Autoencoders written by :func:`save_autoencoders`.

    :return: ({modality: VAE in eval mode}, {modality: AutoencoderConfig dict}, sha256)."""
    from safetensors import safe_open
    path = Path(path)
    if not path.is_file():
        raise TrainingError(f"{path}: no autoencoder checkpoint (run --stage autoencoder first)")
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads((f.metadata() or {})["lopr_autoencoder"])
        state = {k: f.get_tensor(k) for k in f.keys()}
    vaes = {}
    for m, c in meta["configs"].items():
        vae = VAE(from_dict(AutoencoderConfig, c, f"{path}: {m} autoencoder"))
        vae.load_state_dict({k[len(m) + 1:]: v for k, v in state.items() if k.startswith(m + ".")})
        vaes[m] = vae.eval()
    return vaes, meta["configs"], file_sha256(path)


def write_forecaster(path: Path, cls, predictor: LoprPredictor, vaes: dict, ae_configs: dict,
                     grid, extra: dict, options: dict | None = None) -> Path:
    """A forecaster checkpoint of class ``cls`` (its autoencoders + ``predictor``);
    ``options``: further config keys, the protocol fields (``LoprConfig.forecaster_options``)."""
    config = {f"{m}_autoencoder": ae_configs[m] for m in cls.inputs}
    config["predictor"] = dataclasses.asdict(predictor.cfg)
    config.update(options or {})
    model = cls(grid=grid, **split_config(config)[0])  # the protocol fields are not LOPR's
    for m in cls.inputs:
        model.autoencoders[m].load_state_dict(vaes[m].state_dict())
    model.predictor.load_state_dict(predictor.state_dict())
    save_checkpoint(path, model, grid, config=json.loads(json.dumps(config)), extra=extra)
    return path
