"""Training of ``motionnet`` (``ogmbench train --model motionnet --config cpu|paper|file.json``).

Labels (``ogmbench.models.motion.window_motion``, from the store's boxes and poses: training only, a
model never sees them): every cell of the last past grid inside an agent's box moves rigidly
with the box to each horizon; background cells stay. A cell is *moving* when its displacement
at +1 s is faster than 0.5 m/s (the evaluator's moving-agent speed).

Each step draws ``batch_pairs`` pairs of windows of the ``train`` split, a window and the one a
frame later (what MotionNet's foreground temporal consistency compares), and minimises, on the
*non-empty* cells (occupied in the last aligned grid: above ``NONEMPTY``, the mass
that moves; or inside an agent's box)::

    L = L_motion + L_state + spatial_weight * L_s + temporal_weight * L_ft

- ``L_motion``: smooth L1 between predicted and true displacements at every horizon, a mean
  weighted by category (agent 1, background ``background_weight``) with moving cells weighted
  ``moving_weight``;
- ``L_state``: binary cross-entropy of the moving head, a mean with moving cells weighted
  ``moving_weight`` (static 1);
- ``L_s`` (spatial consistency): smooth L1 between each agent cell's displacement and its
  agent's mean, averaged over agents;
- ``L_ft`` (foreground temporal consistency): smooth L1 between an agent's mean offset per
  horizon in the two windows of a pair, averaged over the agents the pair shares.

Validation, every ``val_every`` steps and at the end: the displacement error at +1 s on the
moving cells of ``val_windows`` fixed windows of the ``val`` split (the evaluator's motion
metric, the forecast's own post-processed field); the forecaster checkpoint
``<out>/motionnet.safetensors`` keeps the best. Deviations from the paper, with reasons:
docs/motionnet.md.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from ogmbench.config_loader import ConfigError, from_dict, to_dict
from ogmbench.data.agent_boxes import MOVING_SPEED
from ogmbench.evaluation.evaluate import EvalConfig
from ogmbench.models.motion import DisplacementErrors, window_motion
from ogmbench.models.registry import save_checkpoint
from ogmbench.models.train_report import write_train_report
from ogmbench.models.training import (TrainingError, TrainRequest, clock_summary, lightning_trainer,
                                      read_config_file, resume_path)
from ogmbench.models.windows import FRAME_PERIOD_US, WindowConfig, WindowDataset
from baselines.motionnet import FILL, PAPER_CHANNELS, MotionNet, align_past

RUN_CONFIG = "run_config.json"
NONEMPTY = 0.6   # cells of the last aligned grid above this are "non-empty" for the losses
FORECASTER_FILE = "motionnet.safetensors"


@dataclass(frozen=True)
class MotionNetArch:
    """The constructor keywords of :class:`~baselines.motionnet.MotionNet` a run trains."""

    channels: tuple = (8, 16, 32, 64, 64)
    horizons: int = 6
    horizon_step_s: float = 0.5
    past: int = 5


@dataclass(frozen=True)
class MotionNetTraining:
    """Training fields of motionnet.

    :param max_steps: Optimizer steps. :param batch_pairs: Window pairs per step (2x windows).
    :param lr: Adam learning rate, halved at each of ``lr_milestones`` (fractions of the run).
    :param background_weight: Weight of background cells in ``L_motion``.
    :param moving_weight: Weight of moving cells in ``L_state`` (static cells: 1).
    :param spatial_weight, temporal_weight: Weights of ``L_s`` and ``L_ft``.
    :param mirror: Mirror half the batches left-right (y -> -y), the paper has no augmentation;
        the benchmark's train split is 27 scenes.
    :param val_windows, val_every: The fixed val windows and how often they are scored.
    :param num_threads: torch threads (0: torch's default).
    """

    max_steps: int = 2000
    batch_pairs: int = 4
    lr: float = 1.6e-3
    lr_milestones: tuple = (0.22, 0.44, 0.67, 0.89)
    background_weight: float = 0.05
    moving_weight: float = 5.0
    spatial_weight: float = 15.0
    temporal_weight: float = 2.5
    gradient_clip: float = 5.0
    mirror: bool = True
    val_windows: int = 48
    val_every: int = 250
    checkpoint_every: int = 250
    num_threads: int = 0

    def __post_init__(self) -> None:
        if self.max_steps < 1 or self.batch_pairs < 1 or not self.lr > 0:
            raise ValueError("max_steps and batch_pairs must be positive and lr > 0")
        if not all(0 < m < 1 for m in self.lr_milestones):
            raise ValueError("lr_milestones are fractions of the run, in (0, 1)")


@dataclass(frozen=True)
class MotionNetPreset:
    """One training run's config: the architecture and the training fields."""

    arch: MotionNetArch = field(default_factory=MotionNetArch)
    train: MotionNetTraining = field(default_factory=MotionNetTraining)

    def to_dict(self) -> dict:
        return to_dict(self)


PRESETS = {
    # the paper's size: a 32-channel stem, STC blocks of 64 and 128, levels of 256 and 512,
    # batch 8 (4 pairs), Adam 1.6e-3 halved four times; for GPUs
    "paper": MotionNetPreset(MotionNetArch(channels=PAPER_CHANNELS),
                             MotionNetTraining(max_steps=40000, mirror=False, val_every=2000,
                                               checkpoint_every=2000)),
    # a quarter of the paper's width at every level, sized to train alone in <= 45 min on this
    # project's 2-core CPU machine
    "cpu": MotionNetPreset(MotionNetArch(channels=(8, 16, 32, 64, 64)),
                           MotionNetTraining(max_steps=5000, val_every=250, checkpoint_every=250,
                                             num_threads=2)),
}


def horizon_frames(arch: MotionNetArch) -> list[int]:
    """Frames after the last past frame of each horizon (10 Hz)."""
    step = arch.horizon_step_s * 1e6 / FRAME_PERIOD_US
    frames = [int(round(step * (k + 1))) for k in range(arch.horizons)]
    if abs(step - round(step)) > 1e-6 or frames[0] < 1:
        raise TrainingError(f"horizon_step_s {arch.horizon_step_s} is not a whole number of "
                            "0.1 s frames")
    return frames


def labels(dataset: WindowDataset, indices: list[int], arch: MotionNetArch, fill: str,
           grid) -> dict[str, torch.Tensor]:
    """A batch of windows with their aligned past and motion labels.

    :return: ``aligned`` <B, P, H, W>, ``displacement`` <B, K, 2, H, W> metres, ``valid``
        <B, K, H, W>, ``instance`` <B, H, W> (-1 background), ``nonempty`` and ``moving``
        <B, H, W> (bool).
    """
    raw = dataset.read_batch(indices)
    aligned = align_past(raw["past"]["ogm"], raw["past"]["ego_pose"], grid, fill)
    frames = horizon_frames(arch)
    truth = [window_motion(dataset, i, frames) for i in indices]
    disp = np.stack([t.displacement for t in truth])
    valid = np.stack([t.valid for t in truth])
    instance = np.stack([t.instance for t in truth]).astype(np.int64)
    k1 = int(np.argmin(np.abs(np.asarray(frames) - 10)))       # the horizon nearest +1 s
    speed = np.hypot(disp[:, k1, 0], disp[:, k1, 1]) / (frames[k1] * 0.1)
    nonempty = (aligned[:, -1] > NONEMPTY) | (instance >= 0)
    return {"aligned": torch.from_numpy(aligned), "displacement": torch.from_numpy(disp),
            "valid": torch.from_numpy(valid), "instance": torch.from_numpy(instance),
            "nonempty": torch.from_numpy(nonempty),
            "moving": torch.from_numpy((speed > MOVING_SPEED) & valid[:, k1])}


def pair_starts(dataset: WindowDataset) -> np.ndarray:
    """Indices i whose window i + 1 is the same scene one frame later (the pairs)."""
    wins = dataset.windows()
    return np.asarray([i for i in range(len(wins) - 1)
                       if wins[i + 1][0] == wins[i][0] and wins[i + 1][1] == wins[i][1] + 1],
                      np.int64)


class PairBatches(torch.utils.data.Dataset):
    """Item s: the labelled batch of step ``first_step + s`` (pairs drawn from the seed and the
    step alone, so a resumed run sees the batches an uninterrupted one would)."""

    def __init__(self, dataset: WindowDataset, preset: MotionNetPreset, fill: str, seed: int,
                 first_step: int):
        self.dataset, self.preset, self.fill, self.seed = dataset, preset, fill, seed
        self.first_step = first_step
        self.pairs = pair_starts(dataset)
        if not len(self.pairs):
            raise TrainingError(f"{dataset.store.path}: no pair of consecutive train windows")

    def __len__(self) -> int:
        return max(0, self.preset.train.max_steps - self.first_step)

    def __getitem__(self, s: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.first_step + s])
        picks = rng.choice(self.pairs, size=self.preset.train.batch_pairs, replace=True)
        indices = [int(j) for i in picks for j in (i, i + 1)]
        batch = labels(self.dataset, indices, self.preset.arch, self.fill, self.dataset.grid)
        if self.preset.train.mirror and rng.random() < 0.5:
            batch = mirrored(batch)
        return batch


def mirrored(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The batch mirrored left-right (y -> -y: rows reversed, dy negated): the same physics."""
    out = {key: value.flip(dims=[-2]) for key, value in batch.items()}
    disp = out["displacement"].clone()
    disp[:, :, 1] = -disp[:, :, 1]
    out["displacement"] = disp
    return out


def instance_means(values: torch.Tensor, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor,
                                                                     torch.Tensor]:
    """Per-key means of cell values. :param values: <n, D>. :param keys: <n> int64.
    :return: (unique keys <u>, means <u, D>, inverse <n>)."""
    uniq, inverse = torch.unique(keys, return_inverse=True)
    sums = torch.zeros(len(uniq), values.shape[1], dtype=values.dtype,
                       device=values.device).index_add_(0, inverse, values)
    counts = torch.bincount(inverse, minlength=len(uniq)).clamp(min=1).to(values.dtype)
    return uniq, sums / counts[:, None], inverse


def motionnet_losses(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
                     t: MotionNetTraining) -> dict[str, torch.Tensor]:
    """The four loss terms and their weighted sum ``loss`` (see the module docstring)."""
    pred, truth = out["displacement"], batch["displacement"]          # <B, K, 2, H, W>
    b, k = pred.shape[:2]
    nonempty, agent = batch["nonempty"], batch["instance"] >= 0         # <B, H, W>
    # category weights (background, agent), moving cells weighted up: the few cells that move
    # would otherwise weigh nothing beside the many that do not
    weight = torch.where(agent, 1.0, t.background_weight)
    weight = torch.where(batch["moving"], t.moving_weight, weight) * nonempty   # <B, H, W>
    mask = weight[:, None] * batch["valid"]                              # <B, K, H, W>
    err = F.smooth_l1_loss(pred, truth, reduction="none").sum(dim=2)    # <B, K, H, W>
    terms = {"motion": (err * mask).sum() / mask.sum().clamp(min=1e-6)}
    moving = batch["moving"].float()
    state_w = torch.where(batch["moving"], t.moving_weight, 1.0) * nonempty
    bce = F.binary_cross_entropy_with_logits(out["moving_logit"][:, 0], moving, reduction="none")
    terms["state"] = (bce * state_w).sum() / state_w.sum().clamp(min=1e-6)
    # agent cells, keyed by (window, instance); offsets between consecutive horizons
    cells = agent & batch["valid"].all(dim=1)
    win = torch.arange(b, device=pred.device)[:, None, None].expand_as(cells)[cells]
    inst = batch["instance"][cells]
    flat = pred.permute(0, 3, 4, 1, 2)[cells].reshape(-1, k * 2)         # <n, K*2>
    zero = pred.sum() * 0.0
    if len(flat):
        keys = win * (1 << 32) + inst
        uniq, means, inverse = instance_means(flat, keys)
        per_cell = F.smooth_l1_loss(flat, means[inverse], reduction="none").mean(dim=1)
        per_agent = torch.zeros(len(uniq), device=pred.device).index_add_(0, inverse, per_cell)
        per_agent = per_agent / torch.bincount(inverse, minlength=len(uniq)).clamp(min=1)
        terms["spatial"] = per_agent.mean()
        offsets = means.reshape(-1, k, 2).diff(dim=1, prepend=torch.zeros_like(means[:, :2])[:, None])
        u_win, u_inst = uniq // (1 << 32), uniq % (1 << 32)
        first = {(int(w) // 2, int(i)): j for j, (w, i) in enumerate(zip(u_win, u_inst)) if w % 2 == 0}
        pairs = [(first[(int(w) // 2, int(i))], j) for j, (w, i) in enumerate(zip(u_win, u_inst))
                 if w % 2 == 1 and (int(w) // 2, int(i)) in first]
        if pairs:
            a, c = (torch.tensor(x, device=pred.device) for x in zip(*pairs))
            terms["temporal"] = F.smooth_l1_loss(offsets[a], offsets[c])
        else:
            terms["temporal"] = zero
    else:
        terms["spatial"] = terms["temporal"] = zero
    terms["loss"] = (terms["motion"] + terms["state"] + t.spatial_weight * terms["spatial"]
                     + t.temporal_weight * terms["temporal"])
    return terms


def val_set(store: str, preset: MotionNetPreset, fill: str, grid) -> dict | None:
    """The fixed val windows' aligned past, last grid and true motion at +1 s, or None."""
    t = preset.train
    if not t.val_windows:
        return None
    try:
        ds = WindowDataset(store, "val", WindowConfig(past=preset.arch.past, future=10,
                                                      ego_pose=True))
    except ValueError:
        return None
    if not ds.has_boxes:
        return None
    idx = np.unique(np.linspace(0, len(ds) - 1, min(t.val_windows, len(ds))).round().astype(int))
    raw = ds.read_batch(idx.tolist())
    return {"aligned": align_past(raw["past"]["ogm"], raw["past"]["ego_pose"], grid, fill),
            "truth": [window_motion(ds, int(i), [10]) for i in idx]}


def moving_error(errors: dict) -> float:
    """Mean displacement error over the slow and fast cells together."""
    cells = errors["cells"]
    n = cells["slow"] + cells["fast"]
    if not n:
        return float("nan")
    return sum(cells[g] * errors["model"][g]["mean"] for g in ("slow", "fast") if cells[g]) / n


class MotionNetModule(pl.LightningModule):
    """Lightning wrapper: the model, its losses, validation and the best-so-far checkpoint."""

    def __init__(self, preset: MotionNetPreset, grid, val: dict | None = None,
                 checkpoint_path: Path | None = None, checkpoint_extra: dict | None = None):
        super().__init__()
        self.preset, self.grid, self.val = preset, grid, val
        self.model = MotionNet(grid=grid, **to_dict(preset.arch))
        self.checkpoint_path, self.checkpoint_extra = checkpoint_path, checkpoint_extra or {}
        self.best_val: float | None = None
        self.best_step: int | None = None
        self.val_history: list[tuple[int, float]] = []

    def training_step(self, batch, batch_idx):
        terms = motionnet_losses(self.model(batch["aligned"]), batch, self.preset.train)
        for key, value in terms.items():
            self.log(f"train/{key}", value, prog_bar=key == "loss",
                     batch_size=2 * self.preset.train.batch_pairs)
        return terms["loss"]

    def on_train_batch_end(self, outputs, batch, batch_idx):
        step, t = int(self.global_step), self.preset.train
        if self.val is not None and (step % t.val_every == 0 or step >= t.max_steps):
            self.validate(step)

    @torch.no_grad()
    def validate(self, step: int) -> float:
        was_training = self.model.training
        self.model.eval()
        scorer = DisplacementErrors(1.0, EvalConfig().occupied_threshold)
        aligned = self.val["aligned"]
        for lo in range(0, len(aligned), 8):
            disp, _ = self.model.fields(aligned[lo:lo + 8], self.device)
            for j, d in enumerate(disp):
                scorer.add(self.model.at_time(d, 1.0), self.val["truth"][lo + j],
                           aligned[lo + j, -1])
        self.model.train(was_training)
        errors = scorer.summary()
        score = moving_error(errors)
        self.val_history.append((step, score))
        for logger in self.loggers:
            logger.log_metrics({"val/moving_error_1s": score,
                                "val/static_error_1s": errors["model"]["static"]["mean"] or 0.0,
                                "val/zero_motion_moving_error_1s": moving_error(
                                    {"cells": errors["cells"], "model": errors["zero_motion"]})},
                               step=step)
        if self.best_val is None or score < self.best_val:
            self.best_val, self.best_step = score, step
            self.write_forecaster_checkpoint(step)
        return score

    def write_forecaster_checkpoint(self, step: int) -> None:
        if self.checkpoint_path is None or self.global_rank != 0:
            return
        extra = {**self.checkpoint_extra, "steps": step,
                 "selected_by": "best val moving-cell displacement error at +1 s"
                 if self.best_val is not None else "final weights (no validation)"}
        if self.best_val is not None:
            extra["val_moving_error_1s_m"] = self.best_val
        save_checkpoint(self.checkpoint_path, self.model, self.grid,
                        config=to_dict(self.preset.arch), extra=extra)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["motionnet"] = {"best_val": self.best_val, "best_step": self.best_step,
                                   "val_history": self.val_history}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        state = checkpoint.get("motionnet", {})
        self.best_val, self.best_step = state.get("best_val"), state.get("best_step")
        self.val_history = [tuple(x) for x in state.get("val_history", [])]

    def configure_optimizers(self):
        t = self.preset.train
        opt = torch.optim.Adam(self.model.parameters(), lr=t.lr)
        milestones = sorted({max(1, int(round(m * t.max_steps))) for m in t.lr_milestones})
        sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones, gamma=0.5)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def resolve_preset(request: TrainRequest) -> MotionNetPreset:
    """A preset name or a JSON file of fields (over the ``cpu`` preset), ``--max-steps`` applied."""
    if request.config in PRESETS:
        preset = PRESETS[request.config]
    else:
        path, data = read_config_file(request.config, PRESETS)
        base = PRESETS[data.pop("preset", "cpu")] if data.get("preset", "cpu") in PRESETS else None
        if base is None:
            raise TrainingError(f"{path}: preset must be one of {', '.join(PRESETS)}")
        try:
            preset = from_dict(MotionNetPreset, data, str(path), base=base)
        except ConfigError as exc:
            raise TrainingError(str(exc)) from None
    if request.max_steps is not None:
        try:
            preset = replace(preset, train=replace(preset.train, max_steps=request.max_steps))
        except ValueError as exc:
            raise TrainingError(f"--max-steps: {exc}") from None
    return preset


def train(request: TrainRequest) -> Path:
    """Train motionnet on ``request.store``; return the forecaster checkpoint written."""
    preset = resolve_preset(request)
    t = preset.train
    if t.num_threads:
        torch.set_num_threads(t.num_threads)
    if not Path(request.store).exists():
        raise TrainingError(f"--store: {request.store} does not exist")
    out_dir = Path(request.out)
    ckpt_path = resume_path(request, out_dir)
    start_step = 0
    if ckpt_path:
        recorded = out_dir / RUN_CONFIG
        if recorded.is_file() and json.loads(recorded.read_text()) != preset.to_dict():
            raise TrainingError(f"--resume: the config differs from the recorded {recorded}; "
                                "resume with the same --config and --max-steps")
        start_step = int(torch.load(ckpt_path, map_location="cpu",
                                    weights_only=True)["global_step"])
    horizon_frames(preset.arch)
    try:
        train_ds = WindowDataset(request.store, "train", WindowConfig(
            past=preset.arch.past, future=max(horizon_frames(preset.arch)), ego_pose=True))
    except ValueError as exc:
        raise TrainingError(f"--store: {exc}") from None
    if not train_ds.has_boxes:
        raise TrainingError(f"--store: {request.store} has no ground-truth boxes; motionnet "
                            "learns its labels from them")
    grid = train_ds.grid
    fill = FILL
    module = MotionNetModule(preset, grid, val=val_set(request.store, preset, fill, grid),
                             checkpoint_path=out_dir / FORECASTER_FILE,
                             checkpoint_extra={"train_config": preset.to_dict(),
                                               "store": str(request.store), "seed": request.seed})
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / RUN_CONFIG).write_text(json.dumps(preset.to_dict(), indent=1))
    trainer = lightning_trainer(request, out_dir, t.max_steps, checkpoint_every=t.checkpoint_every,
                                gradient_clip_val=t.gradient_clip, log_every=min(10, t.max_steps))
    loader = torch.utils.data.DataLoader(PairBatches(train_ds, preset, fill, request.seed,
                                                     start_step), batch_size=None, shuffle=False)
    t0 = time.perf_counter()
    trainer.fit(module, train_dataloaders=loader, ckpt_path=ckpt_path)
    wall = time.perf_counter() - t0
    steps = int(trainer.global_step)
    if module.best_val is None:
        module.write_forecaster_checkpoint(steps)
    if trainer.global_rank == 0:
        write_train_report(out_dir, {
            "model": "motionnet", "config": request.config, "steps": steps,
            "steps_this_attempt": steps - start_step,
            "resumed_from_step": start_step if ckpt_path else None, "wall_s": round(wall, 1),
            "threads": torch.get_num_threads(), "train_windows": len(train_ds),
            "val_windows": 0 if module.val is None else len(module.val["aligned"]),
            "val_metric": "moving-cell displacement error at +1 s (m)",
            "best_val": module.best_val, "best_val_step": module.best_step,
            "val_history": module.val_history, "checkpoint": str(out_dir / FORECASTER_FILE),
            **clock_summary(trainer)})
    return out_dir / FORECASTER_FILE
