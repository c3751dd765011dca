"""Configs of the five learned baselines: one typed dataclass per model, ``paper`` and ``cpu`` presets.

This is the one place where sizes live. Each config holds the model's architecture fields and
the shared training fields of :class:`TrainFields` (``ogmbench train --config paper|cpu|file.json``
picks a preset or a JSON file of these fields). A model's constructor takes the architecture
fields as keywords; anything left out comes from the ``paper`` preset, so
``create_forecaster("prednet")`` builds the published size.

Sizes (see ``docs/baselines.md`` for the parameter counts and where the reference figures come
from):

- PredNet: stacks (1, 48, 96, 192), 3x3 filters (Lotter et al. 2016's KITTI model with one
  input channel, as Itkina et al. 2019 use on OGMs).
- TAAConvLSTM: the same PredNet, top cell temporal-attention augmented: attention horizon 4,
  4 heads, key/query and value channels 250/1000 of the cell's channels (the published
  ``PredNet_with_TAAConvLSTM_Kitti`` config).
- SimVP v2: hid_S 64, hid_T 512, N_S 4, N_T 8, gSTA with 21-wide large-kernel attention, MLP
  ratio 8 (OpenSTL's Moving-MNIST SimVP+gSTA config).
- PredRNN v2: 4 ST-LSTM layers of 128, 5x5 filters, patch 4, decoupling beta 0.1, reverse
  scheduled sampling 25k/50k/5k (OpenSTL's and the authors' Moving-MNIST config).
- E3D-LSTM: 4 E3D-LSTM layers of 128, 2x5x5 filters (temporal window 2), patch 4 (OpenSTL's
  Moving-MNIST config).

``cpu`` presets are sized so one training run takes about 10 minutes on one thread of this
project's 2-core machine at 128x128; they are not the published models and results from them
are labelled as such.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any


@dataclass(frozen=True)
class TrainFields:
    """Training fields shared by every baseline.

    :param max_steps: Optimizer steps.
    :param batch_size: Windows per step.
    :param lr: Adam learning rate (cosine-decayed to 1 % over ``max_steps``).
    :param weight_decay: AdamW weight decay.
    :param past: P, observed frames (5).
    :param future: F, frames trained on (15; evaluation rolls out to 30).
    :param train_stride: Frames between training window starts.
    :param loss: "bce" (binary cross-entropy on occupancy probabilities) or "mse".
    :param gradient_clip: Clip the gradient norm at this value (None: no clipping).
    :param val_windows: Windows of the val split scored every ``val_every`` steps (0: none).
    :param val_every: Steps between validations.
    :param checkpoint_every: Steps between Lightning checkpoints.
    :param num_threads: ``torch.set_num_threads`` for the run (None: leave torch's default).
    """

    max_steps: int = 20000
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 0.0
    past: int = 5
    future: int = 15
    train_stride: int = 1
    loss: str = "bce"
    gradient_clip: float | None = 1.0
    val_windows: int = 64
    val_every: int = 1000
    checkpoint_every: int = 1000
    num_threads: int | None = None

    @classmethod
    def train_field_names(cls) -> set[str]:
        return {f.name for f in fields(TrainFields)}

    def model_kwargs(self) -> dict[str, Any]:
        """The architecture fields (constructor keywords), JSON-ready (tuples as lists)."""
        train = self.train_field_names()
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in asdict(self).items() if k not in train}


@dataclass(frozen=True)
class PredNetConfig(TrainFields):
    """PredNet (Lotter et al. 2016).

    :param stack_sizes: Channels of A/Ahat per layer; the first is the input's (1: occupancy).
    :param r_stack_sizes: Channels of the representation (ConvLSTM) units per layer.
    :param a_filt_sizes: Kernel of the A (target) convolutions, one per layer above the first.
    :param ahat_filt_sizes: Kernel of the Ahat (prediction) convolutions.
    :param r_filt_sizes: Kernel of the ConvLSTM convolutions.
    """

    stack_sizes: tuple[int, ...] = (1, 48, 96, 192)
    r_stack_sizes: tuple[int, ...] = (1, 48, 96, 192)
    a_filt_sizes: tuple[int, ...] = (3, 3, 3)
    ahat_filt_sizes: tuple[int, ...] = (3, 3, 3, 3)
    r_filt_sizes: tuple[int, ...] = (3, 3, 3, 3)


@dataclass(frozen=True)
class TAAConvLSTMConfig(PredNetConfig):
    """PredNet whose top representation cell is a TAAConvLSTM (Lange et al. 2020).

    :param attention_horizon: Past hidden states of the top cell attended to.
    :param heads: Attention heads.
    :param key_ratio: Key/query channels as a fraction of the cell's channels (published 0.25).
    :param value_ratio: Attention (value) channels as a fraction of the cell's channels; the
        rest of each gate's hidden transform is an ordinary convolution.
    :param max_relative_distance: Relative spatial offsets are clipped to this many cells, so
        the learned relative-position table does not depend on the grid size.
    """

    attention_horizon: int = 4
    heads: int = 4
    key_ratio: float = 0.25
    value_ratio: float = 0.25
    max_relative_distance: int = 16


@dataclass(frozen=True)
class SimVPConfig(TrainFields):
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
class PredRNNv2Config(TrainFields):
    """PredRNN v2 (Wang et al. 2022).

    :param num_hidden: Channels of each ST-LSTM layer.
    :param filter_size: Convolution kernel.
    :param patch_size: Space-to-depth factor (frames enter as p*p channels at H/p x W/p).
    :param forget_bias: Added to the forget gates.
    :param decouple_beta: Weight of the memory decoupling loss.
    :param rss_step_1: Reverse scheduled sampling: steps before the encoder's true-frame
        probability starts rising from 0.5 (and the forecaster's falls from 0.5).
    :param rss_step_2: Steps at which both reach 1 (encoder) and 0 (forecaster).
    :param rss_alpha: Time constant of the encoder probability's exponential rise.
    """

    num_hidden: tuple[int, ...] = (128, 128, 128, 128)
    filter_size: int = 5
    patch_size: int = 4
    forget_bias: float = 1.0
    decouple_beta: float = 0.1
    rss_step_1: int = 25000
    rss_step_2: int = 50000
    rss_alpha: float = 5000.0


@dataclass(frozen=True)
class E3DLSTMConfig(TrainFields):
    """E3D-LSTM (Wang et al. 2019).

    :param num_hidden: Channels of each E3D-LSTM layer.
    :param filter_size: (window, k, k) 3-D kernel; the window is the number of recent frames
        each step sees.
    :param patch_size: Space-to-depth factor.
    :param recall_length: Past memory states the recall gate attends to (None: all).
    :param forget_bias: Added to the global memory's forget gate.
    :param ss_stop: Scheduled sampling: steps over which the true-frame probability of the
        forecast inputs falls linearly from 1 to 0.
    """

    num_hidden: tuple[int, ...] = (128, 128, 128, 128)
    filter_size: tuple[int, int, int] = (2, 5, 5)
    patch_size: int = 4
    recall_length: int | None = None
    forget_bias: float = 1.0
    ss_stop: int = 50000


CONFIG_CLASSES: dict[str, type] = {
    "prednet": PredNetConfig,
    "taaconvlstm": TAAConvLSTMConfig,
    "simvp": SimVPConfig,
    "predrnn-v2": PredRNNv2Config,
    "e3dlstm": E3DLSTMConfig,
}

# cpu presets: one thread, 128x128 grids, batch 2, sized for about 8-15 minutes of wall time per
# run on this 2-core machine while another training shares it (measured wall times in
# docs/results.md). They are far smaller than the published models and train for a few hundred
# steps: a pipeline check, not a reproduction.
_CPU_TRAIN = dict(batch_size=2, lr=2e-3, val_windows=8, checkpoint_every=100, num_threads=1,
                  train_stride=2)

PRESETS: dict[str, dict[str, Any]] = {
    "prednet": {
        "paper": PredNetConfig(),
        "cpu": PredNetConfig(stack_sizes=(1, 8, 16, 32), r_stack_sizes=(1, 8, 16, 32),
                             **{**_CPU_TRAIN, "max_steps": 500, "val_every": 250}),
    },
    "taaconvlstm": {
        "paper": TAAConvLSTMConfig(),
        "cpu": TAAConvLSTMConfig(stack_sizes=(1, 8, 16, 32), r_stack_sizes=(1, 8, 16, 32),
                                 heads=2, **{**_CPU_TRAIN, "max_steps": 100, "val_every": 50}),
    },
    "simvp": {
        "paper": SimVPConfig(lr=1e-3),
        "cpu": SimVPConfig(hid_s=8, hid_t=64, n_t=4, mlp_ratio=4.0,
                           **{**_CPU_TRAIN, "max_steps": 700, "val_every": 350}),
    },
    "predrnn-v2": {
        "paper": PredRNNv2Config(lr=1e-4),
        "cpu": PredRNNv2Config(num_hidden=(16, 16), filter_size=3, rss_step_1=150,
                               rss_step_2=600, rss_alpha=80.0,
                               **{**_CPU_TRAIN, "max_steps": 800, "val_every": 400}),
    },
    "e3dlstm": {
        "paper": E3DLSTMConfig(lr=1e-4),
        "cpu": E3DLSTMConfig(num_hidden=(16, 16), filter_size=(2, 3, 3), patch_size=8,
                             recall_length=3, ss_stop=450,
                             **{**_CPU_TRAIN, "max_steps": 600, "val_every": 300}),
    },
}


def model_config(name: str, overrides: dict[str, Any]):
    """The ``paper`` config of ``name`` with architecture ``overrides`` (constructor keywords).

    Lists become tuples; unknown or training-only keys raise ``TypeError`` (what
    ``create_forecaster`` reports as a bad config).
    """
    base = PRESETS[name]["paper"]
    allowed = set(base.model_kwargs())
    unknown = set(overrides) - allowed
    if unknown:
        raise TypeError(f"{name}: unknown config field(s) {', '.join(sorted(unknown))}; "
                        f"architecture fields: {', '.join(sorted(allowed))}")
    clean = {k: (tuple(v) if isinstance(v, list) else v) for k, v in overrides.items()}
    return replace(base, **clean)
