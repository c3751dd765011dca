"""Every LOPR hyperparameter, in one place: typed configs and the ``paper`` / ``cpu`` presets.

``ogmbench train --model lopr --config paper|cpu|file.json`` resolves to a :class:`LoprConfig`;
a JSON file holds its fields (nested dicts for the sub-configs). The forecaster checkpoints
record the sub-configs they were built with, so a checkpoint rebuilds its own model.

Values of the ``paper`` preset come from the paper's appendix tables ("Representation Learning
Hyperparameters", "Stochastic Prediction Hyperparameters") and section 4.2; where the paper is
silent the choice is marked "(ours)". The ``cpu`` preset is sized for a shared 2-core machine:
a 15-20 min autoencoder run and a 10-15 min predictor run (see docs/lopr.md).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields


@dataclass(frozen=True)
class AutoencoderConfig:
    """One modality's VAE-GAN (architecture only; training weights are in AutoencoderTraining).

    :param in_channels: 1 for OGM, 3 for RGB camera, n_layers (3) for map rasters.
    :param latent_channels: c of the c x 4 x 4 latent (64 OGM, 16 camera, 16 map).
    :param base_channels: channels at full resolution (ours; the paper gives none).
    :param channel_mult: channel multiplier per downsampling level (paper: 2).
    :param max_channels: cap on channels (ours).
    :param num_down: downsamplings, 128 / 2**5 = 4.
    :param blocks: residual blocks per level.
    :param disc_channels: discriminator channels of its first layer.
    :param disc_layers: stride-2 layers of each patch discriminator.
    :param disc_scales: scales of the multi-scale discriminator (input, /2, /4, ...).
    """

    in_channels: int = 1
    latent_channels: int = 64
    base_channels: int = 32
    channel_mult: int = 2
    max_channels: int = 256
    num_down: int = 5
    blocks: int = 1
    disc_channels: int = 32
    disc_layers: int = 3
    disc_scales: int = 2


@dataclass(frozen=True)
class AutoencoderTraining:
    """Losses and optimiser of the representation-learning stage.

    Loss of the encoder/decoder: ``rec_weight * L1 + fm_weight * feature matching``
    (the weight-free perceptual term that replaces LPIPS) ``+ kl_beta * KL``
    ``+ adv_weight * non-saturating adversarial`` ``+ path_reg * path-length penalty``.
    KL is summed over latent elements and divided by the number of input pixels (ours: the paper
    does not say how its beta = 50 is normalised). Discriminator: non-saturating loss plus
    ``r1_weight / 2 * ||grad_x D(x)||^2`` on real inputs, lazily every ``r1_every`` steps.
    """

    lr: float = 1e-4
    batch_size: int = 24
    max_steps: int = 80_000
    kl_beta: float = 50.0
    adv_weight: float = 1.0
    adv_start: int = 0          # steps before the adversarial term switches on (ours)
    rec_weight: float = 1.0
    fm_weight: float = 1.0
    path_reg: float = 2.0
    path_every: int = 4         # lazy regularisation, as StyleGAN2
    r1_weight: float = 10.0
    r1_every: int = 16
    val_frames: int = 256       # held-out frames scored by reconstruction IS at the end
    val_every: int = 1000
    num_workers: int = 0


@dataclass(frozen=True)
class PredictorConfig:
    """The transformer of section 3.2 (appendix table "Stochastic Prediction Hyperparameters").

    :param quadrants: k, each c x 4 x 4 latent is cut into k x k spatial quadrants -> k*k tokens
        of c * (4/k)**2 values (OGM: 4 tokens of 256).
    :param inputs: modalities of the scene encoder; ("ogm",) for lopr/lopr-det, all for lopr-all.
    :param max_frames: positions precomputed for the sinusoidal encoding (rollouts may go beyond
        training length; 30 + 5 is the evaluation's need).
    """

    d_embed: int = 256
    n_enc: int = 2
    n_dec: int = 1
    n_heads: int = 2
    d_ff: int = 128
    dropout: float = 0.01
    z_stoch: int = 64
    quadrants: int = 2
    ogm_channels: int = 64
    camera_channels: int = 16
    map_channels: int = 16
    latent_size: int = 4
    inputs: tuple[str, ...] = ("ogm",)
    max_frames: int = 64


@dataclass(frozen=True)
class PredictorTraining:
    """The three predictor stages: deterministic, low KL (beta_low), KL ramped to beta_high.

    Steps per stage replace the paper's epochs (10 deterministic, 10 low-reg) so that a run's
    length does not depend on the store's size.
    """

    lr: float = 4e-4
    batch_size: int = 256
    past: int = 5
    future: int = 15
    det_steps: int = 20_000
    low_steps: int = 20_000
    high_steps: int = 20_000
    ramp_steps: int = 5_000
    beta_low: float = 1e-4
    beta_high: float = 1e-3
    scheduled_sampling: float = 0.0  # prob. of feeding back the model's own prediction (ours)
    weight_decay: float = 0.01
    val_every: int = 2_000
    conditioned: bool = True   # also train lopr-all (camera + map) when the store has them


@dataclass(frozen=True)
class LoprConfig:
    """Everything a LOPR run needs."""

    ogm: AutoencoderConfig = AutoencoderConfig()
    camera: AutoencoderConfig = AutoencoderConfig(in_channels=3, latent_channels=16)
    map: AutoencoderConfig = AutoencoderConfig(in_channels=3, latent_channels=16)
    autoencoder: AutoencoderTraining = AutoencoderTraining()
    predictor: PredictorConfig = PredictorConfig()
    predictor_training: PredictorTraining = PredictorTraining()
    autoencoder_checkpoint: str | None = None  # default: <out>/../lopr-autoencoder/

    @classmethod
    def from_dict(cls, data: dict) -> "LoprConfig":
        """Nested dicts (a JSON config file) -> LoprConfig; unknown fields raise TypeError."""
        types = {f.name: f.type for f in fields(cls)}
        sub = {"ogm": AutoencoderConfig, "camera": AutoencoderConfig, "map": AutoencoderConfig,
               "autoencoder": AutoencoderTraining, "predictor": PredictorConfig,
               "predictor_training": PredictorTraining}
        unknown = set(data) - set(types)
        if unknown:
            raise TypeError(f"unknown LoprConfig field(s): {sorted(unknown)}")
        out = {}
        for key, value in data.items():
            if isinstance(value, dict):
                value = dict(value)
                if "inputs" in value:
                    value["inputs"] = tuple(value["inputs"])
                value = sub[key](**value)
            out[key] = value
        return cls(**out)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def replace(config, **changes):
    """dataclasses.replace that also takes nested dicts for sub-configs."""
    nested = {}
    for key, value in changes.items():
        if isinstance(value, dict):
            value = dataclasses.replace(getattr(config, key), **value)
        nested[key] = value
    return dataclasses.replace(config, **nested)


PAPER = LoprConfig()

# Sized for 2 CPU cores shared with other training jobs (measured ~8-12 s per autoencoder
# iteration of all three modalities at batch 8): narrow convolutions at 128 x 128 (8 channels),
# 120 autoencoder iterations in ~20 min; the predictor keeps the paper's shape
# (d_embed 256, 2+1 layers) with short stages.
CPU = LoprConfig(
    ogm=AutoencoderConfig(base_channels=8, max_channels=128, disc_channels=8, disc_layers=3,
                          disc_scales=2),
    # camera and map (conditioning only, never decoded at test) are encoded at 64 x 64
    camera=AutoencoderConfig(in_channels=3, latent_channels=16, base_channels=8, max_channels=64,
                             num_down=4, disc_channels=8, disc_scales=1),
    map=AutoencoderConfig(in_channels=3, latent_channels=16, base_channels=8, max_channels=64,
                          num_down=4, disc_channels=8, disc_scales=1),
    autoencoder=AutoencoderTraining(lr=5e-4, batch_size=8, max_steps=120, kl_beta=0.01,
                                    adv_weight=0.1, adv_start=60, fm_weight=1.0, path_reg=2.0,
                                    path_every=16, r1_weight=10.0, r1_every=16, val_frames=256,
                                    val_every=60),
    predictor_training=PredictorTraining(lr=4e-4, batch_size=16, det_steps=80, low_steps=25,
                                         high_steps=25, ramp_steps=15,
                                         scheduled_sampling=0.0, val_every=65),
)

PRESETS = {"paper": PAPER, "cpu": CPU}
