"""Every LOPR hyperparameter, in one place: typed configs and the ``paper`` / ``cpu`` presets.

``ogmbench train --model lopr --config paper|cpu|file.json`` resolves to a :class:`LoprConfig`;
a JSON file holds its fields (nested dicts for the sub-configs). The forecaster checkpoints
record the sub-configs they were built with, so a checkpoint rebuilds its own model.

Values of the ``paper`` preset come from the paper's appendix tables ("Representation Learning
Hyperparameters", "Stochastic Prediction Hyperparameters"), section 4.2, and, where the paper is
silent, from the authors' public code (github.com/BenQLange/lopr_corl_submission, cited as
``authors: <file>:<line>`` below and in docs/lopr.md). Choices of our own are marked "(ours)".
The ``cpu`` preset is small enough for a shared 2-core machine (see docs/lopr.md).

Derived values are defined once: an autoencoder's number of downsamplings is
``len(channel_mults) - 1``, its input size ``latent_size * 2 ** num_down``, and the predictor
takes each modality's latent shape from the autoencoder configs (:func:`latent_shapes`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ogmbench.config_loader import ConfigError, from_dict
from ogmbench.models.ego_motion import FILLS, MOTION_MODELS
from ogmbench.models.frames import FRAMES


@dataclass(frozen=True)
class AutoencoderConfig:
    """One modality's VAE-GAN (architecture only; training weights are in AutoencoderTraining).

    :param in_channels: channels of one input image: 1 for an OGM, 3 for one RGB camera,
        1 for one map layer (each layer is encoded on its own, as the authors do).
    :param latent_channels: c of the c x latent_size x latent_size latent (64 OGM, 16 camera
        and map).
    :param latent_size: spatial size of the latent (4).
    :param base_channels: channels at full resolution (authors: ``ch: 128``).
    :param channel_mults: channel multiplier per resolution level, full resolution first
        (authors: ``ch_mult: [1,1,2,2,4,4]``); ``len - 1`` downsamplings.
    :param blocks: residual blocks per level (authors: ``num_res_blocks: 2``).
    :param full_res_blocks: residual blocks at full resolution too (False: skipped, CPU cost).
    :param attn_resolutions: resolutions that get a self-attention block after each residual
        block (authors: ``[16, 8]``).
    :param mid_attention: self-attention between the two middle residual blocks (authors: yes).
    :param patch: space-to-depth factor: the image is cut into patch x patch cells stacked as
        channels before the first convolution (and the decoder's last convolution writes them
        back with a pixel shuffle). 1 (the authors') convolves at full resolution; the ``cpu``
        preset's 4 makes the full-resolution level 16x cheaper (ours).
    :param disc_channels: discriminator channels of its first layer.
    :param disc_layers: stride-2 layers of each patch discriminator.
    :param disc_scales: scales of the multi-scale discriminator (input, /2, /4, ...).
    """

    in_channels: int = 1
    latent_channels: int = 64
    latent_size: int = 4
    base_channels: int = 128
    channel_mults: tuple[int, ...] = (1, 1, 2, 2, 4, 4)
    blocks: int = 2
    full_res_blocks: bool = True
    attn_resolutions: tuple[int, ...] = (16, 8)
    mid_attention: bool = True
    patch: int = 1
    disc_channels: int = 64
    disc_layers: int = 3
    disc_scales: int = 1

    @property
    def num_down(self) -> int:
        return len(self.channel_mults) - 1

    @property
    def input_size(self) -> int:
        """Side of the square image the autoencoder takes (inputs are area-resized to it)."""
        return self.latent_size * 2 ** self.num_down * self.patch

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        return (self.latent_channels, self.latent_size, self.latent_size)


@dataclass(frozen=True)
class AutoencoderTraining:
    """Losses and optimiser of the representation-learning stage (a VAE-GAN).

    Encoder/decoder loss per image, mean over the batch (the authors' normalisation,
    authors: code/src/modules/losses/contperceptual.py:50-61)::

        NLL = sum_pixels (|x - x_hat| + fm_weight * FM) / exp(logvar) + logvar
        loss = NLL + kl_beta * sum_latent KL(q(z|x) || N(0, I))
               + adv_weight * w_adapt * L_adv(G) + path_reg * path-length penalty

    ``logvar`` is one learned scalar per modality (Laplace NLL with a learned scale); FM is
    discriminator feature matching, our weight-free stand-in for LPIPS (its ImageNet weights
    cannot be downloaded here). ``w_adapt`` (``adaptive_adv``) is the authors' adaptive weight,
    ||grad NLL|| / ||grad L_adv|| at the decoder's last layer, so the adversarial term stays in
    scale with reconstruction for the whole run. Discriminator: non-saturating loss plus
    ``r1_weight / 2 * ||grad_x D(x)||^2`` on real inputs, lazily every ``r1_every`` steps.
    """

    lr: float = 1e-4
    batch_size: int = 24
    max_steps: int = 80_000
    kl_beta: float = 50.0
    adv_weight: float = 1.0
    adaptive_adv: bool = True
    adv_start: int = 0          # iterations before the adversarial term switches on
    fm_weight: float = 1.0
    logvar_init: float = 0.0
    learn_logvar: bool = True
    path_reg: float = 2.0
    path_every: int = 4         # lazy regularisation, as StyleGAN2
    r1_weight: float = 10.0
    r1_every: int = 16
    val_frames: int = 256       # held-out frames scored by reconstruction IS
    val_every: int = 1000       # iterations between reconstruction-IS checks during training
    num_workers: int = 0


@dataclass(frozen=True)
class PredictorConfig:
    """The transformer of section 3.2 (appendix table "Stochastic Prediction Hyperparameters").

    Latent shapes are not part of it: they come from the autoencoders (:func:`latent_shapes`).

    :param quadrants: k, each c x 4 x 4 latent is cut into k x k spatial quadrants -> k*k tokens
        of c * (4/k)**2 values (OGM: 4 tokens of 256).
    :param inputs: modalities of the scene encoder; ("ogm",) for lopr/lopr-det, all for lopr-all.
    :param context_frames: if set, the most input frames the causal decoder attends over in a
        rollout; past that, each new frame is predicted from the last ``context_frames`` frames
        at the positions training used (19 = P + F - 1 of training). None (default): the whole
        sequence. Measured on val (``python scripts/experiments/context_window.py``), the `cpu`
        lopr-det scored IS_5->30 20.21 unlimited and 20.96 with 19, so the default is None.
    :param z_to_tokens: also add a projection of z_stoch to every decoder token's input, not only
        the memory token (ours; off in both presets). It starts at zero, so a predictor trained
        without it computes the same function when loaded into one with it.
    """

    d_embed: int = 256
    n_enc: int = 2
    n_dec: int = 1
    n_heads: int = 2
    d_ff: int = 128
    dropout: float = 0.01
    z_stoch: int = 64
    quadrants: int = 2
    inputs: tuple[str, ...] = ("ogm",)
    context_frames: int | None = None
    z_to_tokens: bool = False


@dataclass(frozen=True)
class PredictorTraining:
    """The three predictor stages (deterministic, low KL, KL ramped to beta_high), trained on
    the model's own free-running rollouts from ``past`` ground-truth frames.

    Steps per stage replace the paper's epochs (10 deterministic, 10 low-reg) so that a run's
    length does not depend on the store's size.

    :param teacher_forcing: probability, at step 0, of feeding the ground-truth frame instead
        of the model's own prediction (a scheduled-sampling warm-up, ours); it falls linearly to
        0 at ``teacher_forcing_steps``. The authors train fully free-running (0).
    :param mask_start, mask_end, mask_steps: drop probability of each conditioning (camera,
        map) token, annealed linearly from ``mask_start`` to ``mask_end`` over ``mask_steps``,
        then 0 (authors: code/src/models/prediction/latent_prediction.py:205-214, over 20 of
        their 40 epochs).
    :param val_windows: val windows decoded for IS during training (prior sample, best of
        ``val_samples``); the written checkpoints are the best on them.
    """

    # optimiser and windows
    lr: float = 4e-4
    batch_size: int = 256
    weight_decay: float = 0.01
    past: int = 5
    future: int = 15
    # the three KL stages
    det_steps: int = 20_000
    low_steps: int = 20_000
    high_steps: int = 20_000
    ramp_steps: int = 5_000
    beta_low: float = 1e-4
    beta_high: float = 1e-3
    # what the rollout is fed, and which conditioning tokens are dropped
    teacher_forcing: float = 0.0
    teacher_forcing_steps: int = 0
    mask_start: float = 1.0
    mask_end: float = 0.1
    mask_steps: int = 30_000
    # validation and checkpoint selection
    val_every: int = 2_000
    val_windows: int = 16
    val_samples: int = 10
    conditioned: bool = True   # also train lopr-all (camera + map) when the store has them
    unconditioned: bool = True  # train lopr (OGM only; its deterministic stage gives lopr-det)
    # z in the stochastic stages: 1 = the paper's CVAE (z from the posterior, latent MSE +
    # beta * KL); K > 1 = best of many (ours): K prior draws per window, each rolled out, the
    # loss is the closest one's latent MSE (lopr.losses.best_of_many_mse), no posterior, no KL
    train_samples: int = 1
    # with PredictorConfig.z_to_tokens: the std of each token's z input at the start of a run
    # (z_tokens weights ~ N(0, std^2 / z_stoch)) instead of 0. Best of many needs samples that
    # differ from the first step; otherwise the closest is picked by chance among equals.
    z_tokens_init_std: float = 0.0
    # every n-th train window (LoprConfig.frame = "last_past" encodes each window's frames)
    train_stride: int = 1
    # frame="last_past" with best of many (ours): the loss adds decoded_weight x the L1 between
    # the OGM decoder's frames and the true frames, on the cells each future frame sees
    # (lopr.losses.seen_l1), over `decoded_frames` random frames of the F at each step; the
    # closest sample is the one of lowest latent MSE + that term. Latent MSE regresses to the
    # mean of the futures, which decodes to a blur; L1 on the frames regresses to their median.
    decoded_weight: float = 0.0
    decoded_frames: int = 6
    # that L1 as the mean of the truth's three IS classes' mean errors (lopr.losses.seen_l1),
    # not the mean over cells, where occupied cells (about 2 % of them) weigh almost nothing
    decoded_class_balanced: bool = False
    # frame="last_past": score the val probe on the cells each future frame sees, roughly as
    # the evaluator does once it has moved the forecast into that frame (elsewhere the probe
    # puts the truth's own value into the prediction; IS's nearest-cell distances can still
    # reach those cells from seen ones)
    probe_seen_only: bool = False

    def __post_init__(self):
        if not (isinstance(self.train_samples, int) and self.train_samples >= 1):
            raise ConfigError("PredictorTraining.train_samples must be an integer >= 1, got "
                              f"{self.train_samples!r}")
        if not self.z_tokens_init_std >= 0:
            raise ConfigError("PredictorTraining.z_tokens_init_std must be >= 0, got "
                              f"{self.z_tokens_init_std!r}")
        if not (self.decoded_weight >= 0 and isinstance(self.decoded_frames, int)
                and self.decoded_frames >= 1):
            raise ConfigError("PredictorTraining: decoded_weight must be >= 0 and "
                              "decoded_frames an integer >= 1, got "
                              f"{self.decoded_weight!r}, {self.decoded_frames!r}")
        if self.decoded_weight > 0 and self.train_samples < 2:
            raise ConfigError("PredictorTraining.decoded_weight is a best-of-many term: it needs "
                              f"train_samples >= 2, got {self.train_samples}")
        if not (self.conditioned or self.unconditioned):
            raise ConfigError("PredictorTraining: conditioned and unconditioned are both off, "
                              "so no predictor would be trained")


@dataclass(frozen=True)
class LoprConfig:
    """Everything a LOPR run needs."""

    ogm: AutoencoderConfig = AutoencoderConfig()
    camera: AutoencoderConfig = AutoencoderConfig(in_channels=3, latent_channels=16)
    map: AutoencoderConfig = AutoencoderConfig(in_channels=1, latent_channels=16)
    autoencoder: AutoencoderTraining = AutoencoderTraining()
    predictor: PredictorConfig = PredictorConfig()
    predictor_training: PredictorTraining = PredictorTraining()
    autoencoder_checkpoint: str | None = None  # default: <out>/../lopr-autoencoder/
    # a previous predictor run's folder: each variant starts from its <name>.safetensors there
    # (a horizon curriculum, see CPU_HORIZON30); relative paths are taken from <out>/..
    predictor_init: str | None = None
    # the frame the predictor forecasts in (ours; docs/lopr.md, "The last past frame"):
    # "ego" (the paper's: every frame in its own ego frame) or "last_past" (every frame of a
    # window resampled into its last past ego frame; the checkpoints declare the compensated
    # protocol, ogmbench.models.frames, which moves the forecast into each future ego frame)
    frame: str = "ego"
    fill: str = "edge"                 # ogmbench.models.ego_motion.FILLS, for frame="last_past"
    ego_motion: str = "cv"             # ogmbench.models.ego_motion.MOTION_MODELS, for "last_past"
    # the stochastic forecasters' sample k moves the ego speed_scales[k % n] times as far
    speed_scales: tuple[float, ...] = (1.0,)

    def __post_init__(self):
        if self.frame not in FRAMES:
            raise ConfigError(f"LoprConfig.frame must be one of {FRAMES}, got {self.frame!r}")
        if self.fill not in FILLS or self.ego_motion not in MOTION_MODELS:
            raise ConfigError(f"LoprConfig: fill must be one of {FILLS} and ego_motion one of "
                              f"{MOTION_MODELS}, got {self.fill!r}, {self.ego_motion!r}")
        if not self.speed_scales or not all(v > 0 for v in self.speed_scales):
            raise ConfigError("LoprConfig.speed_scales must be positive numbers")
        t = self.predictor_training
        if (t.decoded_weight > 0 or t.probe_seen_only) and self.frame != "last_past":
            raise ConfigError("PredictorTraining.decoded_weight and probe_seen_only need "
                              'frame="last_past" (the cells a future frame sees), got '
                              f"{self.frame!r}")

    def forecaster_options(self, stochastic: bool = True) -> dict:
        """The protocol fields (``ogmbench.models.frames``) of the forecasters this config's
        runs write: camera and map stay each past frame's own (``map_frame="ego"``), as
        ``lopr.data.LastPastFrameWindows`` trains them; the deterministic ``lopr-det`` is
        scored at the extrapolated speed alone (one sample)."""
        if self.frame == "ego":
            return {}
        return {"frame": self.frame, "fill": self.fill, "ego_motion": self.ego_motion,
                "speed_scales": list(self.speed_scales) if stochastic else [1.0],
                "map_frame": "ego"}

    @classmethod
    def from_dict(cls, data: dict, where: str = "LoprConfig",
                  base: "LoprConfig | None" = None) -> "LoprConfig":
        """Nested dicts (a JSON config file) -> LoprConfig, merged over ``base`` (default: the
        paper's); :func:`ogmbench.config_loader.from_dict` (unknown fields: ConfigError naming them
        and ``where``)."""
        return from_dict(cls, data, where, base=base)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def latent_shapes(autoencoders: dict[str, AutoencoderConfig]) -> dict[str, tuple[int, int, int]]:
    """{modality: (c, h, w)} of the latents the predictor works on, from the autoencoders."""
    return {m: cfg.latent_shape for m, cfg in autoencoders.items()}


def replace(config, **changes):
    """dataclasses.replace that also takes nested dicts for sub-configs (merged over the
    config's own; :func:`ogmbench.config_loader.from_dict`)."""
    return from_dict(type(config), changes, "replace", base=config)


PAPER = LoprConfig()

# Sized for an otherwise idle 2-core CPU within the "Trained models that predict" budget
# (autoencoders + both predictors <= 2 h). Measured idle (load 1.9, 15 Dec 2026): 0.6 s per
# autoencoder iteration of all three modalities, 1.1 s per free-running lopr step and 2.1 s per
# lopr-all step at batch 32 -> 2,500 + 1,500 + 1,500 steps = about 25 + 28 + 53 min.
# Autoencoders: space-to-depth by 4 (patch), so the 128 x 128 OGM is convolved at 32 x 32 with
# 48 channels, and a 8 x 16 x 16 latent (2,048 values; the paper's 64 x 4 x 4 holds 1,024)
# that keeps 1-3 cell structure at this size. Camera and map are conditioning only (never
# decoded at test): 64 x 64 inputs, 4 x 16 x 16 latents. The predictor cuts every latent into
# 4 x 4 quadrants (16 tokens per image) and is half the paper's width.
_CPU_AE = dict(latent_size=16, blocks=1, full_res_blocks=True, attn_resolutions=(),
               mid_attention=False, patch=4, disc_layers=3)
CPU = LoprConfig(
    ogm=AutoencoderConfig(in_channels=1, latent_channels=8, base_channels=48,
                          channel_mults=(1, 1), disc_channels=16, disc_scales=2, **_CPU_AE),
    camera=AutoencoderConfig(in_channels=3, latent_channels=4, base_channels=16,
                             channel_mults=(1,), disc_channels=8, disc_scales=1, **_CPU_AE),
    map=AutoencoderConfig(in_channels=1, latent_channels=4, base_channels=16,
                          channel_mults=(1,), disc_channels=8, disc_scales=1, **_CPU_AE),
    autoencoder=AutoencoderTraining(lr=1e-3, batch_size=16, max_steps=2500, kl_beta=0.01,
                                    adv_weight=0.5, adv_start=1000, fm_weight=1.0,
                                    path_reg=2.0, path_every=16, r1_weight=10.0, r1_every=16,
                                    val_frames=256, val_every=250),
    predictor=PredictorConfig(d_embed=128, n_enc=2, n_dec=2, n_heads=4, d_ff=256,
                              dropout=0.0, z_stoch=64, quadrants=4),
    predictor_training=PredictorTraining(lr=5e-4, batch_size=32, det_steps=800,
                                         low_steps=350, high_steps=350, ramp_steps=150,
                                         mask_steps=700, weight_decay=0.01, val_every=250,
                                         val_windows=16, val_samples=10),
)

# The shipped recipes, one explicit preset per shipped checkpoint (docs/lopr.md, "Recipes", says
# why each value is what it is). Both forecast in the last past ego frame; their checkpoints
# declare that protocol (ogmbench.models.frames) and the autoencoders are the `cpu` stage's.

# lopr and lopr-det: the `cpu` predictor trained from scratch on 30-frame windows in the last
# past frame.
CPU_MC = LoprConfig(
    ogm=CPU.ogm, camera=CPU.camera, map=CPU.map, autoencoder=CPU.autoencoder,
    predictor=CPU.predictor,
    predictor_training=PredictorTraining(
        lr=5e-4, batch_size=32, future=30, train_stride=2, weight_decay=0.01,
        det_steps=250, low_steps=175, high_steps=175, ramp_steps=50, mask_steps=300,
        val_every=100, val_windows=16, val_samples=10),
    frame="last_past", fill="edge", ego_motion="cv",
    speed_scales=(0.5, 0.5889, 0.6778, 0.7667, 0.8556, 0.9444, 1.0333, 1.1222, 1.2111, 1.3))

# lopr-all: CPU_MC's lopr-all trained on (from <out>/../lopr-predictor-mc/) under best of many
# with the class-balanced L1 of its decoded frames.
CPU_MC_DEC_CB = LoprConfig(
    ogm=CPU.ogm, camera=CPU.camera, map=CPU.map, autoencoder=CPU.autoencoder,
    predictor=PredictorConfig(d_embed=128, n_enc=2, n_dec=2, n_heads=4, d_ff=256, dropout=0.0,
                              z_stoch=64, quadrants=4, z_to_tokens=True),
    predictor_training=PredictorTraining(
        lr=2.5e-4, batch_size=8, future=30, train_stride=2, weight_decay=0.01,
        unconditioned=False, train_samples=4, z_tokens_init_std=0.2,
        det_steps=0, low_steps=300, high_steps=0, ramp_steps=0,
        mask_start=0.0, mask_end=0.0, mask_steps=0,
        decoded_weight=4.5, decoded_frames=6, decoded_class_balanced=True,
        probe_seen_only=True, val_every=60, val_windows=16, val_samples=10),
    predictor_init="lopr-predictor-mc",
    frame="last_past", fill="edge", ego_motion="cv",
    speed_scales=CPU_MC.speed_scales)

# Stages tried on the way, not shipped (docs/lopr.md): the `cpu` predictors on 30-frame
# rollouts in the ego frame; lopr-all under best of many alone, and with the plain decoded L1.
CPU_HORIZON30 = dataclasses.replace(
    CPU, predictor_init="lopr-predictor",
    predictor_training=dataclasses.replace(
        CPU.predictor_training, future=30, lr=2.5e-4, det_steps=150, low_steps=100,
        high_steps=100, ramp_steps=50, mask_start=0.0, mask_end=0.0, mask_steps=0,
        val_every=100))
CPU_MC_BOM = dataclasses.replace(
    CPU_MC_DEC_CB, predictor_training=dataclasses.replace(
        CPU_MC_DEC_CB.predictor_training, low_steps=240, decoded_weight=0.0,
        decoded_class_balanced=False, probe_seen_only=False))
CPU_MC_DEC = dataclasses.replace(
    CPU_MC_DEC_CB, predictor_training=dataclasses.replace(
        CPU_MC_DEC_CB.predictor_training, decoded_weight=8.0, decoded_class_balanced=False))

PRESETS = {"paper": PAPER, "cpu": CPU, "cpu-horizon30": CPU_HORIZON30, "cpu-mc": CPU_MC,
           "cpu-mc-bom": CPU_MC_BOM, "cpu-mc-dec": CPU_MC_DEC, "cpu-mc-dec-cb": CPU_MC_DEC_CB}
