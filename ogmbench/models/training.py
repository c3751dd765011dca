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

import contextlib
import functools
import json
import os
import re
import zipfile
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Callable

TRAINER_GROUP = "ogmbench.trainers"
STORE_RECORD = "store.json"   # in a run folder: the identity of the store it trains on


from ogmbench.config_loader import from_dict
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


def train(request: TrainRequest) -> Path:
    """Run ``request`` with its model's trainer (:func:`trainer_for`) while holding the store's
    shared lock (``ogmbench.data.store.StoreLock``): a build cannot start on the store during the
    training, and a build in progress is refused at once, naming its PID.

    :return: the forecaster checkpoint the trainer wrote.
    """
    from ogmbench.data.store import StoreLock

    trainer = trainer_for(request.model)
    with StoreLock(request.store, shared=True):
        return trainer(request)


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
    (:func:`ogmbench.config_loader.from_dict`: errors name the file)."""
    if choice in presets:
        return presets[choice]
    path, data = read_config_file(choice, presets)
    return from_dict(config_cls, data, str(path))


def lightning_trainer(request: TrainRequest, out_dir: Path, max_steps: int, *,
                      val_check_interval: int | None = None, checkpoint_every: int = 500,
                      checkpoint_unit: int = 1, gradient_clip_val: float | None = None,
                      log_every: int = 10):
    """A ``pytorch_lightning.Trainer`` with the project's conventions.

    CSV and TensorBoard logs under ``out_dir``; the last checkpoint and one every
    ``checkpoint_every`` steps in ``out_dir/checkpoints`` (``last.ckpt`` is what ``--resume``
    continues from); seeds set from the request; DDP when more than one device is asked for.

    Checkpoints: the interval is cut to a quarter of the run (:func:`checkpoint_interval`; in
    whole ``checkpoint_unit`` steps, e.g. 2 for a trainer that takes two optimizer steps per
    iteration), so a short run stopped early still has one to resume from; ``last.ckpt`` is
    always the newest (no ``last-v1.ckpt``, also in a moved or copied run folder) and is
    written at the run's last step; every checkpoint file is written whole or not at all
    (:func:`atomic_checkpoint_io`). The store's identity is recorded in ``out_dir/store.json``
    and a resume on another store is refused (:func:`check_run_store`).
    """
    import pytorch_lightning as pl
    from pytorch_lightning.loggers import CSVLogger, TensorBoardLogger

    identity = check_run_store(request, out_dir)
    pl.seed_everything(request.seed, workers=True, verbose=False)
    out_dir.mkdir(parents=True, exist_ok=True)
    if identity is not None:
        from ogmbench.outputs import write_atomic

        write_atomic(out_dir / STORE_RECORD, json.dumps(identity, indent=1) + "\n")
    every = checkpoint_interval(checkpoint_every, max_steps, checkpoint_unit)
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
        callbacks=[run_checkpoint(dirpath=str(out_dir / "checkpoints"), save_last=True,
                                  every_n_train_steps=every, save_top_k=-1,
                                  enable_version_counter=False),
                   train_clock()],
        plugins=[atomic_checkpoint_io()],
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

    Before anything in the folder changes, the store is checked against the one the run
    recorded (:func:`check_run_store`). Temp files that a checkpoint write stopped half-way left
    in the checkpoint folder (``.*.tmp``, see :func:`atomic_torch_save`) are then removed. The
    file is read with ``torch.load(weights_only=True)``, which unpickles nothing but tensors and
    plain containers (whatever ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD`` says), so a crafted or
    foreign file is refused with one line before Lightning sees it, and so is a truncated one
    (:func:`check_resume_checkpoint`); Lightning then reads it the same way (see
    :func:`lightning_trainer`).
    """
    if not request.resume:
        return None
    last = out_dir / "checkpoints" / "last.ckpt"
    if not last.is_file():
        raise TrainingError(f"--resume: no {last} to resume from")
    check_run_store(request, out_dir)
    remove_stale_temp_files(last.parent)
    check_resume_checkpoint(last)
    return str(last)


def remove_stale_temp_files(folder: Path) -> list[Path]:
    """Remove the temp files (``.<name>.*.tmp``) that interrupted checkpoint writes left in
    ``folder``; :return: those removed. Only for a run that is not writing there now."""
    removed = []
    for tmp in sorted(folder.glob(".*.tmp")):
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
            removed.append(tmp)
    return removed


# --------------------------------------------------------------------------------------------
# which store a run folder trains on
# --------------------------------------------------------------------------------------------

_IDENTITY_FIELDS = ("store_id", "created", "grid", "build_sha256")


def _current_store_identity(request: TrainRequest) -> dict | None:
    """``ogmbench.data.store.store_identity`` of ``request.store`` as JSON would give it back; None
    when there is no such path (the trainers report a missing store themselves)."""
    if not Path(request.store).exists():
        return None
    from ogmbench.data.store import OgmStore, store_identity

    return json.loads(json.dumps(store_identity(OgmStore.open(request.store))))


def check_run_store(request: TrainRequest, out_dir: Path) -> dict | None:
    """The identity of ``request.store`` (None when it does not exist); ``TrainingError`` when
    a resume that has a ``last.ckpt`` to continue from is given another store than the one
    ``out_dir/store.json`` records. A folder without the record (runs before it existed)
    resumes unchecked; :func:`lightning_trainer` writes the record at the start of each attempt.

    Stores are the same when their id, creation time, grid and build options are (a store moved
    to another path is the same store); for stores without an id (made before ids existed) the
    resolved path must match too.
    """
    current = _current_store_identity(request)
    record = out_dir / STORE_RECORD
    if (current is None or not request.resume or not record.is_file()
            or not (out_dir / "checkpoints" / "last.ckpt").is_file()):
        return current
    try:
        recorded = json.loads(record.read_text())
        if not isinstance(recorded, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as exc:
        raise TrainingError(f"--resume: {record} (the store this run trains on) is unreadable "
                            f"({exc}); resume is refused rather than guess") from None
    fields = list(_IDENTITY_FIELDS)
    if recorded.get("store_id") is None or current.get("store_id") is None:
        fields.insert(0, "path")
    differ = [k for k in fields if recorded.get(k) != current.get(k)]
    if differ:
        shown = [f"{k} {_short(recorded.get(k))} -> {_short(current.get(k))}"
                 if k in ("grid", "created") else k for k in differ]
        raise TrainingError(f"--resume: {out_dir} trains on store {recorded.get('path')}, "
                            f"not on --store {current.get('path')} (differ: {', '.join(shown)}); "
                            "resume with the recorded --store, or train the other store in "
                            "another --out")
    return current


def _short(value) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


# --------------------------------------------------------------------------------------------
# checkpoints
# --------------------------------------------------------------------------------------------

def checkpoint_interval(every: int, max_steps: int, unit: int = 1) -> int:
    """Steps between checkpoints: ``every``, but at most a quarter of the run, in whole
    ``unit`` steps and at least one unit, so that a run of two units or more has a checkpoint
    before its end (a quarter of the way when the run is short)."""
    unit = max(1, int(unit))
    every = max(unit, int(every) // unit * unit)
    early = max(unit, (int(max_steps) // 4) // unit * unit)
    return min(every, early)


def run_checkpoint(**kwargs):
    """A ``ModelCheckpoint`` (the keyword arguments are its own) that also writes
    ``last.ckpt`` at the run's last step when the interval did not end there (Lightning's
    writes it at the end only when no checkpoint was written before)."""
    return _run_checkpoint_class()(**kwargs)


@functools.cache
def _run_checkpoint_class():
    from pytorch_lightning.callbacks import ModelCheckpoint

    class RunCheckpoint(ModelCheckpoint):
        def on_train_end(self, trainer, pl_module):
            if (self.save_last and trainer.global_step > 0 and not trainer.fast_dev_run
                    and getattr(self, "_last_global_step_saved", None) != trainer.global_step):
                self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
                return
            super().on_train_end(trainer, pl_module)

    return RunCheckpoint


def atomic_checkpoint_io():
    """Lightning's ``TorchCheckpointIO`` with local checkpoints written by
    :func:`atomic_torch_save` (Lightning's own writes through a temp file of fsspec's, which
    on another file system is a copy that a kill can leave half-done)."""
    return _atomic_checkpoint_io_class()()


@functools.cache
def _atomic_checkpoint_io_class():
    from lightning_fabric.plugins.io.torch_io import TorchCheckpointIO

    class AtomicCheckpointIO(TorchCheckpointIO):
        def save_checkpoint(self, checkpoint, path, storage_options=None):
            if storage_options is not None or "://" in os.fspath(path):
                return super().save_checkpoint(checkpoint, path, storage_options)
            atomic_torch_save(checkpoint, Path(path))
            return None

    return AtomicCheckpointIO


def atomic_torch_save(obj, path: Path) -> None:
    """``torch.save(obj)`` to ``path`` whole or not at all (``ogmbench.outputs.replacing``: a
    temp file beside it, fsynced, renamed over it). A process killed before the rename leaves
    the old ``path`` intact and, at worst, the temp file, which :func:`resume_path` removes."""
    import torch

    from ogmbench.outputs import replacing

    with replacing(path, pause="checkpoint-before-rename") as f:
        torch.save(obj, f)


def _zip_is_whole(path: Path) -> bool:
    """Whether a (torch zip-format) file has its end-of-archive record: a cut-short write
    lacks it."""
    try:
        return path.stat().st_size > 0 and zipfile.is_zipfile(path)
    except OSError:
        return False


def _truncated(path: Path) -> bool:
    """A checkpoint that was cut short: empty, or a zip (torch's format) without its end."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError:
        return False
    return not head or (head == b"PK\x03\x04" and not _zip_is_whole(path))


def newest_complete_step_checkpoint(folder: Path) -> tuple[int, Path] | None:
    """(step, path) of the newest ``*step=N*.ckpt`` in ``folder`` that is whole, or None."""
    found = []
    for path in folder.glob("*.ckpt"):
        match = re.search(r"step=(\d+)", path.name)
        if match and _zip_is_whole(path):
            found.append((int(match.group(1)), path))
    return max(found) if found else None


def _truncated_message(path: Path) -> str:
    size = path.stat().st_size
    text = (f"--resume: {path} is truncated ({size} bytes): it was being written when the run "
            "stopped; ")
    newest = newest_complete_step_checkpoint(path.parent)
    if newest is None:
        return text + (f"{path.parent} holds no complete step checkpoint: start the run again "
                       "without --resume")
    step, step_path = newest
    return text + (f"the newest complete checkpoint is {step_path} (step {step}): copy it to "
                   f"{path} and resume again")


def check_resume_checkpoint(path: Path) -> None:
    """``TrainingError`` unless ``path`` loads as tensors and plain containers only; a file
    cut short (empty, or a zip without its end) is reported as truncated, with the newest
    complete step checkpoint of its folder to fall back on."""
    import pickle

    import torch

    path = Path(path)
    if _truncated(path):
        raise TrainingError(_truncated_message(path))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except EOFError:  # an old-format (plain pickle) file cut short
        raise TrainingError(_truncated_message(path)) from None
    except (pickle.UnpicklingError, RuntimeError, OSError) as exc:
        raise TrainingError(f"--resume: {path} is not a Lightning checkpoint of plain tensors "
                            f"and containers; refusing to unpickle it ({type(exc).__name__})"
                            ) from None
    if not isinstance(state, dict) or "state_dict" not in state:
        raise TrainingError(f"--resume: {path} is not a Lightning checkpoint (no state_dict)")
