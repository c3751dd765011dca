"""One grid-space trainer for the learned baselines (``ogmbench train --model NAME``).

It names no model: a model is its registered forecaster class (a
:class:`baselines.layers.GridForecaster`) plus its presets in ``baselines.configs.PRESETS``,
and every model-specific part of training is a hook on the model:

- ``teacher_mask(training, progress, ...)``: scheduled sampling of the inputs, drawn per step
  from the model's schedule at ``progress`` = step / max_steps;
- ``extra_losses(training, outputs)``: loss terms besides the frame loss;

``training`` being the model's own training config (``Preset.model_training``). This file must
name no model (a test greps it for every registered name).

What all share: windows of P = 5 past and F = 15 future frames from the store's ``train`` split
(batches built whole by ``WindowDataset``, loaded with a ``BatchSampler`` as the evaluator does),
AdamW with cosine decay, the loss on the F predicted frames' occupancy probabilities
(binary cross-entropy, optionally class-weighted with ``occupied_weight`` on cells whose target is occupied; or
MSE), gradient clipping, and the project's Lightning set-up (``ogmbench.models.training``): CSV +
TensorBoard logs, checkpoints, ``--resume``, DDP with ``--devices N``.

Validation: every ``val_every`` steps and at the end, the model rolls out (no teacher forcing)
on ``val_windows`` fixed, evenly spaced windows of the ``val`` split; the decoded occupancy
probabilities of their first ``val_frames`` future frames are scored with
``ogmbench.evaluation.metrics.image_similarity`` (the evaluator's thresholds), averaged per window over the
frames and then over windows (``val/IS_5->15``, lower is better), logged with the rollout loss.
The forecaster checkpoint ``<out>/<model>.safetensors`` (what ``ogmbench evaluate
--checkpoint`` loads, and what ``train`` returns) holds the weights of the best validation so
far; without validation, the final weights. ``--resume`` continues from
``<out>/checkpoints/last.ckpt`` with the recorded config (``<out>/run_config.json``): the same
schedule, step count, sampling draws, data order and best-so-far. At the end,
``ogmbench.models.train_report.write_train_report`` writes loss curves and ``train_summary.json``.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import fields, replace
from pathlib import Path

import cv2
import numpy as np
import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from ogmbench.config_loader import to_dict
from ogmbench.evaluation import metrics
from ogmbench.evaluation.evaluate import EvalConfig
from ogmbench.models.frames import (PROTOCOLS, LastPastFrameBatches, ProtocolForecaster,
                                   future_from_last_past)
from ogmbench.models.registry import ForecasterError, create_forecaster, save_checkpoint
from ogmbench.models.train_report import write_train_report
from ogmbench.models.training import (TrainingError, TrainRequest, clock_summary, lightning_trainer,
                                      read_config_file, resume_path)
from ogmbench.models.windows import WindowConfig, WindowDataset
from baselines.configs import PRESETS, Preset, TrainConfig, preset_from_fields

RUN_CONFIG = "run_config.json"
OCCUPIED_THRESHOLD = EvalConfig().occupied_threshold


def occupancy_loss(logits: torch.Tensor, target: torch.Tensor, kind: str,
                   occupied_weight: float = 1.0, seen: torch.Tensor | None = None
                   ) -> torch.Tensor:
    """Loss on the predicted frames. :param logits, target: <B, F, H, W> (target: probabilities).

    ``bce``: mean over cells of -c (y log p + (1 - y) log(1 - p)), where the class weight c is
    ``occupied_weight`` for cells whose target is occupied (y >= the evaluator's 0.85) and 1 for
    the rest (1: plain BCE). Weighting by the target's class leaves an occluded target's
    optimum at its own value (0.5 stays occluded), which a weight on ``y log p`` would not.
    ``mse``: mean squared error of the probabilities.

    :param seen: <bool: B, F, H, W> the cells with a target (the last past frame's cells a future
        frame sees); the mean is over those only. None: every cell.
    """
    if kind == "bce":
        weight = None
        if occupied_weight != 1.0:
            weight = torch.where(target >= OCCUPIED_THRESHOLD, occupied_weight, 1.0)
        per_cell = F.binary_cross_entropy_with_logits(logits, target, weight=weight,
                                                      reduction="none")
    elif kind == "mse":
        per_cell = (torch.sigmoid(logits) - target) ** 2
    else:
        raise TrainingError(f"loss must be 'bce' or 'mse', got {kind!r}")
    if seen is None:
        return per_cell.mean()
    seen = seen.to(per_cell.dtype)
    return (per_cell * seen).sum() / seen.sum().clamp(min=1.0)


def validation_image_similarity(probs: np.ndarray, truth: np.ndarray) -> float:
    """Mean over windows of each window's mean IS over frames, the evaluator's options.

    :param probs, truth: <np.float32: N, F, H, W> occupancy probabilities.
    """
    n, f = probs.shape[:2]
    scores = metrics.image_similarity(probs.reshape(n * f, *probs.shape[2:]),
                                      truth.reshape(n * f, *truth.shape[2:]),
                                      **EvalConfig().metric_options())
    return float(np.asarray(scores, dtype=np.float64).reshape(n, f).mean(axis=1).mean())


def val_windows(store: str, preset: Preset) -> dict[str, torch.Tensor] | None:
    """The fixed validation set: ``val_windows`` windows evenly spaced over the ``val`` split,
    ``past`` + ``val_frames`` frames each (``past``/``future`` <float32: N, P|F, H, W>, the
    future in its own ego frames, as the evaluator scores it; with the past ``ego_pose``
    <float32: N, P, 3> and ``timestamp_us`` <int64: N, P> for the compensated protocol), or
    None when validation is off or the store has no usable val split."""
    t = preset.train
    if not t.val_windows:
        return None
    try:
        ds = WindowDataset(store, "val", WindowConfig(past=t.past, future=t.val_frames,
                                                      ego_pose=True))
    except ValueError:  # StoreError / WindowError: no val scenes or none long enough
        return None
    idx = np.unique(np.linspace(0, len(ds) - 1, min(t.val_windows, len(ds))).round().astype(int))
    raw = ds[idx.tolist()]
    return {"past": torch.from_numpy(raw["past"]["ogm"]).float(),
            "future": torch.from_numpy(raw["future"]["ogm"]).float(),
            "ego_pose": torch.from_numpy(raw["past"]["ego_pose"]),
            "timestamp_us": torch.from_numpy(raw["past"]["timestamp_us"])}


def checkpoint_config(preset: Preset) -> dict:
    """What a forecaster checkpoint of ``preset`` records to rebuild the model: the
    architecture's keywords and the protocol's fields (``ogmbench.models.frames``)."""
    return {**preset.to_dict()["arch"], **PROTOCOLS[preset.train.protocol].to_config()}


class BaselineModule(pl.LightningModule):
    """Lightning wrapper: the forecaster, the shared loss, the model's hooks, validation."""

    def __init__(self, model_name: str, preset: Preset, grid, seed: int = 0,
                 val: dict[str, torch.Tensor] | None = None, checkpoint_path: Path | None = None,
                 checkpoint_extra: dict | None = None):
        super().__init__()
        self.model_name, self.preset, self.grid = model_name, preset, grid
        self.model = create_forecaster(model_name, grid=grid, **preset.to_dict()["arch"])
        self._gen = torch.Generator().manual_seed(seed)
        self.val = val
        self.checkpoint_path, self.checkpoint_extra = checkpoint_path, checkpoint_extra or {}
        self.best_val: float | None = None
        self.best_step: int | None = None
        self.val_history: list[tuple[int, float]] = []

    @property
    def val_metric(self) -> str:
        t = self.preset.train
        return f"IS_{t.past}->{t.val_frames}"

    def losses(self, batch: dict, step: int) -> dict[str, torch.Tensor]:
        t, extra_cfg = self.preset.train, self.preset.model_training
        past = torch.as_tensor(batch["past"]["ogm"]).float()
        future = torch.as_tensor(batch["future"]["ogm"]).float()
        seen = batch["future"].get("seen")  # the compensated protocol's cells with a target
        seen = None if seen is None else torch.as_tensor(seen).to(future.device)
        mask = self.model.teacher_mask(extra_cfg, step / t.max_steps, past.shape[0], t.past,
                                       future.shape[1], self._gen)
        out = self.model(past, future.shape[1], future=None if mask is None else future,
                         true_mask=None if mask is None else mask.to(past.device))
        terms = {"frames": occupancy_loss(out["logits"], future, t.loss, t.occupied_weight,
                                          seen)}
        terms.update(self.model.extra_losses(extra_cfg, out))
        terms["loss"] = sum(terms.values())
        return terms

    def training_step(self, batch, batch_idx):
        terms = self.losses(batch, int(self.global_step))
        for key, value in terms.items():
            self.log(f"train/{key}", value, prog_bar=key == "loss",
                     batch_size=self.preset.train.batch_size)
        return terms["loss"]

    def on_train_batch_end(self, outputs, batch, batch_idx):
        step, t = int(self.global_step), self.preset.train
        if self.val is not None and (step % t.val_every == 0 or step >= t.max_steps):
            self.validate(step)

    @torch.no_grad()
    def validate(self, step: int) -> float:
        """Score the fixed val windows at ``step``; keep the weights if best so far."""
        t = self.preset.train
        was_training = self.model.training
        self.model.eval()
        past = self.val["past"]
        framed = ProtocolForecaster(self.model, PROTOCOLS[t.protocol], self.grid)
        if t.protocol != "paper":  # the past in the last past frame, as evaluation gives it
            past = framed.model_batch({"ogm": past, "ego_pose": self.val["ego_pose"]})["ogm"]
        logits = torch.cat([self.model(p.to(self.device), t.val_frames)["logits"].cpu()
                            for p in past.split(t.batch_size)])
        self.model.train(was_training)
        truth = self.val["future"]
        probs = torch.sigmoid(logits)
        if t.protocol != "paper":  # moved into the future ego frames at the extrapolated speed
            probs = torch.from_numpy(future_from_last_past(
                probs[:, None].numpy(), self.val["ego_pose"].numpy(),
                self.val["timestamp_us"].numpy(), self.grid,
                dataclasses.replace(framed.protocol, speed_scales=(1.0,)))[:, 0])
        loss = float(occupancy_loss(torch.logit(probs.clamp(1e-6, 1 - 1e-6)), truth, t.loss,
                                    t.occupied_weight))
        score = validation_image_similarity(probs.numpy(), truth.numpy())
        self.val_history.append((step, score))
        for logger in self.loggers:
            logger.log_metrics({f"val/{self.val_metric}": score, "val/loss": loss}, step=step)
        if self.best_val is None or score < self.best_val:
            self.best_val, self.best_step = score, step
            self.write_forecaster_checkpoint(step)
        return score

    def write_forecaster_checkpoint(self, step: int) -> None:
        if self.checkpoint_path is None or self.global_rank != 0:
            return
        extra = {**self.checkpoint_extra, "steps": step,
                 "selected_by": f"best val {self.val_metric}" if self.best_val is not None
                 else "final weights (no validation)"}
        if self.best_val is not None:
            extra["val_" + self.val_metric] = self.best_val
        save_checkpoint(self.checkpoint_path, self.model, self.grid,
                        config=checkpoint_config(self.preset), extra=extra)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # what a resumed run needs to continue exactly: sampling draws and the best so far
        checkpoint["baselines"] = {"mask_generator": self._gen.get_state(),
                                   "best_val": self.best_val, "best_step": self.best_step,
                                   "val_history": self.val_history}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        state = checkpoint.get("baselines", {})
        if "mask_generator" in state:
            self._gen.set_state(state["mask_generator"])
        self.best_val, self.best_step = state.get("best_val"), state.get("best_step")
        self.val_history = [tuple(x) for x in state.get("val_history", [])]

    def configure_optimizers(self):
        t = self.preset.train
        opt = torch.optim.AdamW(self.model.parameters(), lr=t.lr, weight_decay=t.weight_decay)
        total = t.max_steps
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def manual_step(module: BaselineModule, optimizer: torch.optim.Optimizer, batch: dict,
                step: int) -> torch.Tensor:
    """One optimizer step outside Lightning, as ``ogmbench train`` takes it (the shared loss
    at schedule step ``step``, backward, the preset's gradient clipping, ``optimizer``): for
    probes that time or watch training (``scripts/step_time.py``, ``scripts/experiments/``).
    :return: the loss."""
    loss = module.losses(batch, step)["loss"]
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    clip = module.preset.train.gradient_clip
    if clip:
        torch.nn.utils.clip_grad_norm_(module.model.parameters(), clip)
    optimizer.step()
    return loss


class SkipBatches(torch.utils.data.Sampler):
    """A batch sampler without its first ``skip`` batches (a resumed run's data order goes on
    where the interrupted one stopped)."""

    def __init__(self, batches, skip: int):
        self.batches, self.skip = batches, skip

    def __iter__(self):
        it = iter(self.batches)
        for _ in range(self.skip):
            next(it, None)
        yield from it

    def __len__(self) -> int:
        return max(0, len(self.batches) - self.skip)


def train_loader(dataset, preset: Preset, seed: int, skip: int = 0):
    """Shuffled batches for every step of the run (drawn with replacement, seeded), less the
    first ``skip`` (already trained on)."""
    from torch.utils.data import BatchSampler, DataLoader, RandomSampler

    t = preset.train
    sampler = RandomSampler(dataset, replacement=True, num_samples=t.batch_size * t.max_steps,
                            generator=torch.Generator().manual_seed(seed))
    batches = SkipBatches(BatchSampler(sampler, t.batch_size, drop_last=True), skip)
    return DataLoader(dataset, batch_size=None, sampler=batches)


def resolve_preset(request: TrainRequest) -> Preset:
    """The run's config: a preset name or a JSON file of fields, ``--max-steps`` applied."""
    name = request.model
    if request.config in PRESETS[name]:
        preset = PRESETS[name][request.config]
    else:
        path, data = read_config_file(request.config, PRESETS[name])
        try:
            preset = preset_from_fields(name, data, str(path))
        except ValueError as exc:
            raise TrainingError(str(exc)) from None
    if request.max_steps is not None:
        try:
            preset = replace(preset, train=replace(preset.train, max_steps=request.max_steps))
        except ValueError as exc:
            raise TrainingError(f"--max-steps: {exc}") from None
    return preset


def _check_resume(out_dir: Path, preset: Preset) -> int:
    """The step ``last.ckpt`` stopped at, after checking the recorded config is this one."""
    recorded = out_dir / RUN_CONFIG
    if recorded.is_file():
        now = preset.to_dict()
        recorded_parts = json.loads(recorded.read_text())
        # a field added since the run started reads as its default (TrainConfig.protocol)
        defaults = {"train": to_dict(TrainConfig(**{f: v for f, v in recorded_parts.get(
            "train", {}).items() if f in {x.name for x in fields(TrainConfig)}}))}
        old = {part: {**defaults.get(part, {}), **values}
               for part, values in recorded_parts.items()}
        if old != now:
            diff = sorted(f"{part}.{k}" for part in set(old) | set(now)
                          for k in set(old.get(part, {})) | set(now.get(part, {}))
                          if old.get(part, {}).get(k) != now.get(part, {}).get(k))
            raise TrainingError(f"--resume: the config differs from the recorded "
                                f"{recorded} ({', '.join(diff) or 'fields'}); resume with the "
                                "same --config and --max-steps")
    ckpt = torch.load(out_dir / "checkpoints" / "last.ckpt", map_location="cpu",
                      weights_only=True)
    return int(ckpt["global_step"])


def train(request: TrainRequest) -> Path:
    """Train ``request.model`` on ``request.store``; return the forecaster checkpoint written."""
    name = request.model
    if name not in PRESETS:
        raise TrainingError(f"baselines.train: unknown baseline {name!r}; "
                            f"known: {', '.join(PRESETS)}")
    preset = resolve_preset(request)
    t = preset.train
    if t.num_threads:
        torch.set_num_threads(t.num_threads)
    if not Path(request.store).exists():
        raise TrainingError(f"--store: {request.store} does not exist")
    out_dir = Path(request.out)
    ckpt_path = resume_path(request, out_dir)
    start_step = _check_resume(out_dir, preset) if ckpt_path else 0

    compensated = t.protocol != "paper"
    try:
        train_ds = WindowDataset(request.store, "train",
                                 WindowConfig(past=t.past, future=t.future, stride=t.train_stride,
                                              ego_pose=compensated))
    except ValueError as exc:  # StoreError / WindowError: no usable train split
        raise TrainingError(f"--store: {exc}") from None
    grid = train_ds.grid
    if compensated:  # every frame in its window's last past ego frame, the loss on seen cells
        train_ds = LastPastFrameBatches(train_ds, PROTOCOLS[t.protocol].fill)
        # OpenCV's own threads for these small warps contend with torch's: one measured step
        # took 4.13 s with them and 3.27-3.53 s without (3.41-3.51 s in the ego frame)
        cv2.setNumThreads(1)
    forecaster_ckpt = out_dir / f"{name}.safetensors"
    try:
        module = BaselineModule(name, preset, grid, seed=request.seed,
                                val=val_windows(request.store, preset),
                                checkpoint_path=forecaster_ckpt,
                                checkpoint_extra={"train_config": preset.to_dict(),
                                                  "store": str(request.store),
                                                  "seed": request.seed})
    except ForecasterError as exc:  # an architecture the model's constructor refuses
        raise TrainingError(f"--config {request.config}: {exc}") from None
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / RUN_CONFIG).write_text(json.dumps(preset.to_dict(), indent=1))
    trainer = lightning_trainer(request, out_dir, t.max_steps, val_check_interval=None,
                                checkpoint_every=t.checkpoint_every,
                                gradient_clip_val=t.gradient_clip,
                                log_every=min(10, t.max_steps))
    t0 = time.perf_counter()
    trainer.fit(module, train_dataloaders=train_loader(train_ds, preset, request.seed, start_step),
                ckpt_path=ckpt_path)
    wall = time.perf_counter() - t0
    steps = int(trainer.global_step)
    if module.best_val is None:  # no validation: the final weights are the checkpoint
        module.write_forecaster_checkpoint(steps)
    if trainer.global_rank == 0:
        trained = steps - start_step
        write_train_report(out_dir, {
            "model": name, "config": request.config, "steps": steps,
            "steps_this_attempt": trained, "resumed_from_step": start_step if ckpt_path else None,
            "wall_s": round(wall, 1),
            "frames_per_s": round(trained * t.batch_size * (t.past + t.future) / wall, 2)
            if wall > 0 else None,
            "threads": torch.get_num_threads(), "train_windows": len(train_ds),
            "val_windows": 0 if module.val is None else len(module.val["past"]),
            "val_metric": module.val_metric if module.val is not None else None,
            "best_val": module.best_val, "best_val_step": module.best_step,
            "val_history": module.val_history, "checkpoint": str(forecaster_ckpt),
            "checkpoint_selected_by": "best val" if module.best_val is not None else "final",
            **clock_summary(trainer)})
    return forecaster_ckpt
