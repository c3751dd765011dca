"""Configs of the five learned baselines: architecture, shared training, per-model training.

Three kinds of typed frozen dataclass, kept apart (none inherits from another kind):

- an **architecture config** per model (``PredNetConfig``, ...): the constructor keywords, what
  a checkpoint records to rebuild the model;
- :class:`TrainConfig`: the training fields every baseline shares (steps, batch, optimizer,
  loss, validation);
- a **model training config** per model (``PredRNNv2Training``, ...): the training quirks the
  model's own hooks read (sampling schedules, extra loss weights). Schedules are fractions of
  ``max_steps``, so every preset reaches the evaluation condition (no true future frame fed)
  before its run ends, whatever its length.

A preset is data: one :class:`Preset` (the three configs) per model and name in ``PRESETS``.
``ogmbench train --config paper|cpu|file.json`` picks a preset or a JSON object of fields from
the three configs (flat; ``"preset"`` names the preset it starts from, default ``paper``).
A model's constructor takes architecture keywords; anything left out comes from the ``paper``
preset, so ``create_forecaster("prednet")`` builds the published size.

Sizes (see ``docs/baselines.md`` for the parameter counts and where the reference figures come
from):

- PredNet: stacks (1, 48, 96, 192), 3x3 filters, hard-sigmoid gates (Lotter et al. 2016's KITTI
  model with one input channel, as Itkina et al. 2019 use on OGMs).
- TAAConvLSTM: the same PredNet (sigmoid gates, as the authors' code), top cell temporal-
  attention augmented: attention horizon 4 states sampled from the last 10, 4 heads of 48
  key/query and 48 value channels each (250/1000 of the cell's 192), output projection,
  relative-position embeddings, forget bias 1 (the published ``PredNet_with_TAAConvLSTM_Kitti``).
- SimVP v2: hid_S 64, hid_T 512, N_S 4, N_T 8, gSTA with 21-wide large-kernel attention, MLP
  ratio 8 (OpenSTL's Moving-MNIST SimVP+gSTA config).
- PredRNN v2: 4 ST-LSTM layers of 128, 5x5 filters, patch 4, decoupling beta 0.1, reverse
  scheduled sampling at 25k/50k of 80k steps, alpha 2.5k (the authors' Moving-MNIST script).
- E3D-LSTM: 4 E3D-LSTM layers of 128, 2x5x5 filters (temporal window 2), patch 4, scheduled
  sampling reaching 0 at 50k of 80k steps (OpenSTL's and the authors' Moving-MNIST config).

``cpu`` presets are sized so one training run takes minutes on one thread of this project's
2-core machine at 128x128; they are not the published models and results from them are
labelled as such.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

from ogmbench.config_loader import from_dict, to_dict
from ogmbench.models.frames import PROTOCOLS


# ---------------------------------------------------------------------------------------------
# shared training fields
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainConfig:
    """Training fields shared by every baseline.

    :param max_steps: Optimizer steps.
    :param batch_size: Windows per step.
    :param lr: AdamW learning rate (cosine-decayed to 1 % over ``max_steps``).
    :param weight_decay: AdamW weight decay.
    :param past: P, observed frames (5).
    :param future: F, frames trained on (15; evaluation rolls out to 30).
    :param train_stride: Frames between training window starts.
    :param loss: "bce" (binary cross-entropy on occupancy probabilities) or "mse".
    :param occupied_weight: BCE class weight of cells whose target is occupied (p >= 0.85); > 1
        counters the rarity of occupied cells, which plain BCE (1.0) answers with a blur.
    :param gradient_clip: Clip the gradient norm at this value (None: no clipping).
    :param val_windows: Fixed val-split windows (evenly spaced) scored every ``val_every`` steps
        and at the end (0: no validation).
    :param val_frames: Future frames of each val window that the val IS averages (15: IS_5->15).
    :param val_every: Steps between validations.
    :param checkpoint_every: Steps between Lightning checkpoints.
    :param num_threads: ``torch.set_num_threads`` for the run (None: leave torch's default).
    :param protocol: ``ogmbench.models.frames.PROTOCOLS``: ``"paper"`` (every frame in its own
        ego frame) or ``"compensated"`` (trained in each window's last past ego frame, the
        future frames resampled by their true poses and the loss on the cells they see; the
        checkpoint declares the protocol, so evaluation moves the forecast the same way).
    """

    max_steps: int = 20000
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 0.0
    past: int = 5
    future: int = 15
    train_stride: int = 1
    loss: str = "bce"
    occupied_weight: float = 1.0
    gradient_clip: float | None = 1.0
    val_windows: int = 16
    val_frames: int = 15
    val_every: int = 1000
    checkpoint_every: int = 1000
    num_threads: int | None = None
    protocol: str = "paper"

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got "
                             f"{self.protocol!r}")
        if self.max_steps < 1 or self.batch_size < 1 or self.val_every < 1:
            raise ValueError("max_steps, batch_size and val_every must be positive")
        if self.loss not in ("bce", "mse"):
            raise ValueError(f"loss must be 'bce' or 'mse', got {self.loss!r}")
        if not self.occupied_weight > 0:
            raise ValueError(f"occupied_weight must be > 0, got {self.occupied_weight}")
        if not 1 <= self.val_frames <= self.future:
            raise ValueError(f"val_frames must lie in 1..future={self.future}")


# ---------------------------------------------------------------------------------------------
# architecture configs
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PredNetConfig:
    """PredNet (Lotter et al. 2016).

    :param stack_sizes: Channels of A/Ahat per layer; the first is the input's (1: occupancy).
    :param r_stack_sizes: Channels of the representation (ConvLSTM) units per layer.
    :param a_filt_sizes: Kernel of the A (target) convolutions, one per layer above the first.
    :param ahat_filt_sizes: Kernel of the Ahat (prediction) convolutions.
    :param r_filt_sizes: Kernel of the ConvLSTM convolutions.
    :param gate_activation: "hard_sigmoid" (Keras's clip(0.2 x + 0.5, 0, 1), Lotter et al.'s
        gates) or "sigmoid".
    """

    stack_sizes: tuple[int, ...] = (1, 48, 96, 192)
    r_stack_sizes: tuple[int, ...] = (1, 48, 96, 192)
    a_filt_sizes: tuple[int, ...] = (3, 3, 3)
    ahat_filt_sizes: tuple[int, ...] = (3, 3, 3, 3)
    r_filt_sizes: tuple[int, ...] = (3, 3, 3, 3)
    gate_activation: str = "hard_sigmoid"


@dataclass(frozen=True)
class TAAConvLSTMConfig(PredNetConfig):
    """PredNet whose top representation cell is a TAAConvLSTM (Lange et al. 2020).

    :param gate_activation: "sigmoid" (the authors' cells use ``torch.sigmoid``).
    :param attention_horizon: Past hidden states of the top cell attended to.
    :param history_window: The states are spread over the last this many steps.
    :param heads: Attention heads; each has ``key_ratio * C`` key/query and ``value_ratio * C``
        value channels, and a 1x1 projection maps the heads' concatenation to ``value_ratio * C``.
    :param key_ratio: Key/query channels per head as a fraction of the cell's channels.
    :param value_ratio: Value (attention output) channels as a fraction of the cell's channels;
        the rest of each gate's hidden transform is an ordinary convolution.
    :param max_relative_distance: Relative-position embeddings cover offsets up to this many
        cells (15: the published 2 * 16 - 1 table of the 16x16 top layer at 128x128); longer
        offsets share the last entry, so the model runs at any grid size.
    :param forget_bias: Added to the top cell's forget gate.
    :param peephole: Per-cell peephole weights on the top cell's gates (as published).
    """

    gate_activation: str = "sigmoid"
    attention_horizon: int = 4
    history_window: int = 10
    heads: int = 4
    key_ratio: float = 0.25
    value_ratio: float = 0.25
    max_relative_distance: int = 15
    forget_bias: float = 1.0
    peephole: bool = True


@dataclass(frozen=True)
class SimVPConfig:
    """SimVP v2 (Tan et al. 2022): encoder, gSTA translator, decoder.

    :param hid_s: Channels of the spatial encoder/decoder.
    :param hid_t: Channels of the translator.
    :param n_s: Encoder (and decoder) layers; every second one changes resolution by 2.
    :param n_t: gSTA blocks in the translator.
    :param spatio_kernel: Kernel of the encoder/decoder convolutions.
    :param lka_kernel: Receptive field of the large-kernel attention (21 in the paper).
    :param mlp_ratio: Hidden-channel ratio of each block's MLP.
    :param drop_path: Stochastic-depth rate in the translator.
    :param chunk: Frames predicted per pass (None: P); longer horizons iterate, feeding back
        the last ``P`` predicted frames.
    """

    hid_s: int = 64
    hid_t: int = 512
    n_s: int = 4
    n_t: int = 8
    spatio_kernel: int = 3
    lka_kernel: int = 21
    mlp_ratio: float = 8.0
    drop_path: float = 0.0
    chunk: int | None = None


@dataclass(frozen=True)
class PredRNNv2Config:
    """PredRNN v2 (Wang et al. 2022).

    :param num_hidden: Channels of each ST-LSTM layer.
    :param filter_size: Convolution kernel.
    :param patch_size: Space-to-depth factor (frames enter as p*p channels at H/p x W/p).
    :param forget_bias: Added to the forget gates.
    """

    num_hidden: tuple[int, ...] = (128, 128, 128, 128)
    filter_size: int = 5
    patch_size: int = 4
    forget_bias: float = 1.0


@dataclass(frozen=True)
class E3DLSTMConfig:
    """E3D-LSTM (Wang et al. 2019).

    :param num_hidden: Channels of each E3D-LSTM layer.
    :param filter_size: (window, k, k) 3-D kernel; the window is the number of recent frames
        each step sees.
    :param patch_size: Space-to-depth factor.
    :param recall_length: Past memory states the recall gate attends to (None: all).
    :param forget_bias: Added to the global memory's forget gate.
    :param recall_chunk: Queries per chunk of the recall attention; each chunk is recomputed in
        the backward pass instead of kept (gradient checkpointing), so the attention maps never
        all live at once (None: one chunk, not checkpointed). No effect on the result.
    """

    num_hidden: tuple[int, ...] = (128, 128, 128, 128)
    filter_size: tuple[int, int, int] = (2, 5, 5)
    patch_size: int = 4
    recall_length: int | None = None
    forget_bias: float = 1.0
    recall_chunk: int | None = 512


# ---------------------------------------------------------------------------------------------
# model training configs (read by the models' training hooks)
# ---------------------------------------------------------------------------------------------

def _check_fraction(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} is a fraction of the run and must lie in [0, 1], got {value}")


@dataclass(frozen=True)
class NoTraining:
    """A model without training quirks of its own."""


@dataclass(frozen=True)
class PredRNNv2Training:
    """PredRNN v2's reverse scheduled sampling and decoupling loss.

    Fractions of ``max_steps`` (the authors' Moving-MNIST script: 25k, 50k and alpha 2.5k of
    80k iterations).

    :param decouple_beta: Weight of the memory decoupling loss.
    :param rss_start: Until here both true-frame probabilities are 0.5.
    :param rss_end: Here the encoder's reaches 1 and the forecaster's 0 (and stay so).
    :param rss_alpha: Time constant of the encoder probability's exponential rise.
    """

    decouple_beta: float = 0.1
    rss_start: float = 25000 / 80000
    rss_end: float = 50000 / 80000
    rss_alpha: float = 2500 / 80000

    def __post_init__(self) -> None:
        for name in ("rss_start", "rss_end", "rss_alpha"):
            _check_fraction(name, getattr(self, name))
        if not self.rss_start < self.rss_end < 1.0 or self.rss_alpha <= 0:
            raise ValueError("need 0 <= rss_start < rss_end < 1 and rss_alpha > 0, so the run "
                             "ends with no true future frame fed")


@dataclass(frozen=True)
class E3DLSTMTraining:
    """E3D-LSTM's scheduled sampling of the forecast inputs.

    :param ss_end: Fraction of ``max_steps`` over which the true-frame probability falls
        linearly from 1 to 0 (the authors: 1 - 0.00002 per step, 0 at 50k of 80k steps).
    """

    ss_end: float = 50000 / 80000

    def __post_init__(self) -> None:
        _check_fraction("ss_end", self.ss_end)
        if not 0 < self.ss_end < 1.0:
            raise ValueError("need 0 < ss_end < 1, so the run ends with no true frame fed")


# ---------------------------------------------------------------------------------------------
# presets
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Preset:
    """One named configuration of one model: architecture, shared training, model training."""

    arch: Any
    train: TrainConfig
    model_training: Any = field(default_factory=NoTraining)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {"arch": to_dict(self.arch), "train": to_dict(self.train),
                "model_training": to_dict(self.model_training)}


# cpu presets: sized from idle-machine step times (``python scripts/step_time.py``, both cores,
# batch 8; table in docs/baselines.md) so each run trains in <= 45 min on this project's 2-core
# machine. Far smaller than the published models.
#
# Occupied targets weigh 0.85 / 0.15: with that class weight the loss's optimum for a cell that
# is occupied with probability q and free otherwise is p = w q / (w q + 1 - q), which reaches
# the evaluator's occupied threshold 0.85 exactly at q = 1/2, so a cell is forecast occupied
# when it is more likely occupied than free (plain BCE needs q >= 0.85 and blurs into free).
CPU_OCCUPIED_WEIGHT = 0.85 / 0.15
_CPU = dict(batch_size=8, lr=2e-3, val_windows=16, num_threads=2, train_stride=1,
            occupied_weight=CPU_OCCUPIED_WEIGHT)
# R_0 has 8 channels, not the input's 1: a 1-channel layer-0 representation (tanh-bounded,
# read out by one 3x3 conv) left the output stuck at p ~ 0.5, never occupied, for a whole
# 470-step run (docs/baselines.md, "PredNet's layer-0 representation").
_CPU_PREDNET = dict(stack_sizes=(1, 16, 32, 64), r_stack_sizes=(8, 16, 32, 64))


def _cpu_train(max_steps: int) -> TrainConfig:
    """Five validations per run; a resumable checkpoint every ~3-4 minutes."""
    return TrainConfig(max_steps=max_steps, val_every=max_steps // 5,
                       checkpoint_every=max(1, max_steps // 12), **_CPU)


PRESETS: dict[str, dict[str, Preset]] = {
    "prednet": {
        "paper": Preset(PredNetConfig(), TrainConfig()),
        "cpu": Preset(PredNetConfig(**_CPU_PREDNET), _cpu_train(470)),
    },
    "taaconvlstm": {
        "paper": Preset(TAAConvLSTMConfig(), TrainConfig()),
        "cpu": Preset(TAAConvLSTMConfig(**_CPU_PREDNET, heads=2), _cpu_train(300)),
    },
    "simvp": {
        "paper": Preset(SimVPConfig(), TrainConfig(lr=1e-3)),
        "cpu": Preset(SimVPConfig(hid_s=16, hid_t=128, n_t=4, mlp_ratio=4.0),
                      _cpu_train(530)),
    },
    "predrnn-v2": {
        "paper": Preset(PredRNNv2Config(), TrainConfig(lr=1e-4), PredRNNv2Training()),
        "cpu": Preset(PredRNNv2Config(num_hidden=(32, 32, 32), filter_size=3),
                      _cpu_train(620), PredRNNv2Training()),
    },
    "e3dlstm": {
        "paper": Preset(E3DLSTMConfig(), TrainConfig(lr=1e-4), E3DLSTMTraining()),
        "cpu": Preset(E3DLSTMConfig(num_hidden=(32, 32), filter_size=(2, 3, 3), patch_size=8,
                                    recall_length=3),
                      _cpu_train(620), E3DLSTMTraining()),
    },
}


# The compensated protocol's presets: the same models and steps, trained in the last past frame.
for _presets in PRESETS.values():
    _cpu_preset = _presets["cpu"]
    _presets["cpu-compensated"] = Preset(_cpu_preset.arch,
                                         replace(_cpu_preset.train, protocol="compensated"),
                                         _cpu_preset.model_training)


def model_config(name: str, overrides: dict[str, Any]):
    """The ``paper`` architecture config of ``name`` with ``overrides`` (constructor keywords).

    :func:`ogmbench.config_loader.from_dict`: lists become tuples; unknown keys raise ``ConfigError``,
    a ``TypeError`` (what ``create_forecaster`` reports as a bad config).
    """
    base = PRESETS[name]["paper"].arch
    return from_dict(type(base), overrides, name, base=base)


def preset_from_fields(name: str, data: dict[str, Any], source: str) -> Preset:
    """A :class:`Preset` from a flat JSON object of config fields (``source`` names it in errors).

    ``data["preset"]`` (default ``"paper"``) is the starting point; every other key must be a
    field of exactly one of the three configs.

    :raises ValueError: unknown preset or field, or a value a config rejects (``ConfigError``
        from :func:`ogmbench.config_loader.from_dict` for the latter two).
    """
    data = dict(data)
    base_name = data.pop("preset", "paper")
    if base_name not in PRESETS[name]:
        raise ValueError(f"{source}: preset {base_name!r} unknown; presets of {name}: "
                         f"{', '.join(PRESETS[name])}")
    base = PRESETS[name][base_name]
    parts = {"arch": base.arch, "train": base.train, "model_training": base.model_training}
    owned = {part: {f.name for f in fields(cfg)} for part, cfg in parts.items()}
    unknown = set(data) - set().union(*owned.values())
    if unknown:
        raise ValueError(f"{source}: unknown config field(s) {', '.join(sorted(unknown))}")
    return Preset(**{part: from_dict(type(cfg), {k: v for k, v in data.items() if k in owned[part]},
                                     source, base=cfg)
                     for part, cfg in parts.items()})
