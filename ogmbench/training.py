"""What ``ogmbench train`` hands a model's trainer, and the PyTorch Lightning set-up they share.

Trainers live with their models (``lopr.train``, ``baselines.train``) and are found by name
through the ``ogmbench.trainers`` entry-point group, like forecasters. Each is a function
``train(request: TrainRequest) -> Path`` returning the checkpoint it wrote (a forecaster
checkpoint that ``ogmbench evaluate --checkpoint`` loads).

:func:`lightning_trainer` is the one place that decides devices, DDP, logging, checkpointing and
seeding, so every model trains the same way: on CPU here, and with the same command on one or
more GPUs (``--devices 4`` picks DDP; ``--num-nodes`` spans machines, launched the way Lightning
documents for the cluster at hand).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Callable

TRAINER_GROUP = "ogmbench.trainers"


from ogmbench.config import from_dict
from ogmbench.errors import TrainingError  # noqa: E402,F401  (re-exported)


@dataclass(frozen=True)
class TrainRequest:
    """One ``ogmbench train`` invocation.

    :param config: a preset name of the model ("paper", "cpu", ...) or a path to a JSON file of
        the model's config fields (unknown fields are an error).
    :param stage: model-specific training stage (LOPR: "autoencoder" or "predictor").
    :param max_steps: overrides the config's step budget (smoke tests, quick looks).
    """

    model: str
    store: str
    out: str
    config: str = "cpu"
    stage: str | None = None
    resume: bool = False
    seed: int = 0
    max_steps: int | None = None
    accelerator: str = "auto"
    devices: str = "auto"
    num_nodes: int = 1
    progress: bool = True


def available_trainers() -> list[str]:
    return sorted(ep.name for ep in entry_points(group=TRAINER_GROUP))


def trainer_for(model: str) -> Callable[[TrainRequest], Path]:
    """The installed ``train`` function for ``model``."""
    eps = {ep.name: ep for ep in entry_points(group=TRAINER_GROUP)}
    if model not in eps:
        raise TrainingError(f"no trainer for model {model!r}; trainable: "
                            f"{', '.join(sorted(eps)) or '(none installed)'}")
    return eps[model].load()


def read_config_file(choice: str, presets: dict[str, Any]) -> tuple[Path, dict]:
    """(path, fields) of a ``--config`` that is not a preset name: a JSON object in a file."""
    path = Path(choice)
    if not path.is_file():
        raise TrainingError(f"--config: {choice!r} is neither a preset ({', '.join(presets)}) "
                            "nor a file")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise TrainingError(f"{path}: not JSON ({exc})") from None
    if not isinstance(data, dict):
        raise TrainingError(f"{path}: expected a JSON object of config fields")
    return path, data


def resolve_config(config_cls: type, presets: dict[str, Any], choice: str):
    """A config dataclass instance from a preset name or a JSON file of its fields
    (:func:`ogmbench.config.from_dict`: errors name the file)."""
    if choice in presets:
        return presets[choice]
    path, data = read_config_file(choice, presets)
    return from_dict(config_cls, data, str(path))


def lightning_trainer(request: TrainRequest, out_dir: Path, max_steps: int, *,
                      val_check_interval: int | None = None, checkpoint_every: int = 500,
                      gradient_clip_val: float | None = None, log_every: int = 10):
    """A ``pytorch_lightning.Trainer`` with the project's conventions.

    CSV and TensorBoard logs under ``out_dir``; the last checkpoint and one every
    ``checkpoint_every`` steps in ``out_dir/checkpoints`` (``last.ckpt`` is what ``--resume``
    continues from); seeds set from the request; DDP when more than one device is asked for.
    """
    import pytorch_lightning as pl
    from pytorch_lightning.callbacks import ModelCheckpoint
    from pytorch_lightning.loggers import CSVLogger, TensorBoardLogger

    pl.seed_everything(request.seed, workers=True, verbose=False)
    out_dir.mkdir(parents=True, exist_ok=True)
    devices: Any = request.devices
    if isinstance(devices, str) and devices.isdigit():
        devices = int(devices)
    many = (isinstance(devices, int) and devices > 1) or request.num_nodes > 1
    return _safe_resume_trainer_class()(
        default_root_dir=str(out_dir),
        max_steps=max_steps,
        accelerator=request.accelerator,
        devices=devices,
        num_nodes=request.num_nodes,
        strategy="ddp" if many else "auto",
        logger=[CSVLogger(str(out_dir), name="logs"), TensorBoardLogger(str(out_dir), name="tb")],
        callbacks=[ModelCheckpoint(dirpath=str(out_dir / "checkpoints"), save_last=True,
                                   every_n_train_steps=checkpoint_every, save_top_k=-1),
                   train_clock()],
        val_check_interval=val_check_interval,
        check_val_every_n_epoch=None if val_check_interval else 1,
        gradient_clip_val=gradient_clip_val,
        log_every_n_steps=log_every,
        enable_progress_bar=request.progress,
        enable_model_summary=False,
        deterministic=False,
    )


def train_clock(sample_every: int = 25):
    """A Lightning callback that keeps a run's training wall time and the machine's load
    across its attempts: both travel in the run's Lightning checkpoints, so a resumed run
    reports the time of all the steps it kept (what an interrupted attempt spent after its last
    checkpoint is trained again and counted then). :func:`clock_summary` reads it."""
    import time

    from pytorch_lightning.callbacks import Callback

    class TrainClock(Callback):
        def __init__(self):
            self.earlier_s, self.started, self.load_samples = 0.0, None, []

        @property
        def state_key(self) -> str:  # the key of its state in a checkpoint's "callbacks"
            return "TrainClock"

        @property
        def wall_s(self) -> float:
            return self.earlier_s + (time.perf_counter() - self.started if self.started else 0.0)

        def on_train_start(self, trainer, pl_module):
            self.started = time.perf_counter()

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            if trainer.global_step % sample_every == 1 % sample_every:  # steps 1, 1 + n, ...
                self.load_samples.append(round(os.getloadavg()[0], 2))

        def state_dict(self):
            return {"wall_s": self.wall_s, "load_samples": list(self.load_samples)}

        def load_state_dict(self, state_dict):
            self.earlier_s = float(state_dict.get("wall_s", 0.0))
            self.load_samples = list(state_dict.get("load_samples", []))

    return TrainClock()


def clock_summary(trainer) -> dict:
    """``{"wall_s_all_attempts", "load_1min_mean", "load_1min_max", "load_samples"}`` of the
    run (see :func:`train_clock`); empty for a trainer without the clock."""
    clock = next((c for c in trainer.callbacks if hasattr(c, "load_samples")), None)
    if clock is None:
        return {}
    loads = clock.load_samples
    return {"wall_s_all_attempts": round(clock.wall_s, 1),
            "load_1min_mean": round(sum(loads) / len(loads), 2) if loads else None,
            "load_1min_max": max(loads) if loads else None, "load_samples": len(loads)}


def _safe_resume_trainer_class():
    """``pl.Trainer`` whose ``fit`` always resumes with ``weights_only=True``: Lightning's
    default (None) lets ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` turn unpickling of arbitrary
    objects back on, and a ``last.ckpt`` is a file anyone with write access to the run folder
    can replace. torch honours an explicit ``weights_only=True`` whatever that variable says."""
    import pytorch_lightning as pl

    class SafeResumeTrainer(pl.Trainer):
        def fit(self, *args, weights_only=None, **kwargs):  # noqa: ARG002 (always True)
            return super().fit(*args, weights_only=True, **kwargs)

    return SafeResumeTrainer


def window_batch_loader(dataset, batch_size: int, *, shuffle: bool, seed: int = 0,
                        num_samples: int | None = None):
    """DataLoader over whole batches that the window dataset builds itself in NumPy
    (``dataset[[i, j, ...]]``): torch's default collate contends with numba's threads on small
    machines. Shuffled loaders draw ``num_samples`` windows with replacement, seeded."""
    import torch
    from torch.utils.data import BatchSampler, DataLoader, RandomSampler, SequentialSampler

    if shuffle:
        sampler = RandomSampler(dataset, replacement=True, num_samples=num_samples,
                                generator=torch.Generator().manual_seed(seed))
    else:
        sampler = SequentialSampler(dataset)
    return DataLoader(dataset, batch_size=None,
                      sampler=BatchSampler(sampler, batch_size, drop_last=shuffle))


def resume_path(request: TrainRequest, out_dir: Path) -> str | None:
    """``out_dir/checkpoints/last.ckpt`` when resuming (an error if there is none).

    The file is first read with ``torch.load(weights_only=True)``, which unpickles nothing but
    tensors and plain containers (whatever ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD`` says), so a
    crafted or foreign file is refused with one line before Lightning sees it; Lightning then
    reads it the same way (see :func:`lightning_trainer`).
    """
    if not request.resume:
        return None
    last = out_dir / "checkpoints" / "last.ckpt"
    if not last.is_file():
        raise TrainingError(f"--resume: no {last} to resume from")
    check_resume_checkpoint(last)
    return str(last)


def check_resume_checkpoint(path: Path) -> None:
    """``TrainingError`` unless ``path`` loads as tensors and plain containers only."""
    import pickle

    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError) as exc:
        raise TrainingError(f"--resume: {path} is not a Lightning checkpoint of plain tensors "
                            f"and containers; refusing to unpickle it ({type(exc).__name__})"
                            ) from None
    if not isinstance(state, dict) or "state_dict" not in state:
        raise TrainingError(f"--resume: {path} is not a Lightning checkpoint (no state_dict)")
