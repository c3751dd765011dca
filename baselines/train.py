"""One grid-space trainer for the five learned baselines (``ogmbench train --model NAME``).

All five train the same way: windows of P = 5 past and F = 15 future frames from the store's
``train`` split (batches built whole by ``WindowDataset``, loaded with a ``BatchSampler`` as the
evaluator does), AdamW with cosine decay, the loss on the F predicted frames' occupancy
probabilities (binary cross-entropy by default, or MSE), gradient clipping, optional validation
loss on the ``val`` split, and the project's Lightning set-up (``ogmbench.training``): CSV +
TensorBoard logs, checkpoints, ``--resume``, DDP with ``--devices N``.

Model-specific training, where the model defines it:

- PredRNN v2: reverse scheduled sampling (encoder inputs: true frame with probability rising from
  0.5 to 1 between ``rss_step_1`` and ``rss_step_2``; forecaster inputs: true frame with
  probability falling from 0.5 to 0), plus ``decouple_beta`` x the memory decoupling loss (mean
  absolute cosine similarity, per channel over positions, of adapter(dC) and adapter(dM)).
- E3D-LSTM: scheduled sampling of the forecaster inputs (true-frame probability falling linearly
  from 1 to 0 over ``ss_stop`` steps).
- PredNet, TAAConvLSTM, SimVP v2: none (PredNet-type models train in extrapolation mode, SimVP
  iterates its chunks), as their papers do.

Losses live here, not in the models' ``forward``. At the end the trained weights are written as
a forecaster checkpoint ``<out>/<model>.safetensors`` that ``ogmbench evaluate --checkpoint``
loads; the function returns its path.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from baselines.configs import CONFIG_CLASSES, PRESETS
from ogmbench.forecaster import create_forecaster, save_checkpoint
from ogmbench.training import (TrainingError, TrainRequest, lightning_trainer, resolve_config,
                               window_batch_loader)
from ogmbench.windows import WindowConfig, WindowDataset

import pytorch_lightning as pl


def rss_probabilities(step: int, cfg) -> tuple[float, float]:
    """PredRNN v2's reverse scheduled sampling at ``step``: (encoder true-frame probability,
    forecaster true-frame probability)."""
    if step < cfg.rss_step_1:
        return 0.5, 0.5
    if step < cfg.rss_step_2:
        r = 1.0 - 0.5 * math.exp(-(step - cfg.rss_step_1) / cfg.rss_alpha)
        eta = 0.5 - 0.5 * (step - cfg.rss_step_1) / (cfg.rss_step_2 - cfg.rss_step_1)
        return r, eta
    return 1.0, 0.0


def sampling_mask(model_name: str, cfg, step: int, b: int, generator: torch.Generator
                  ) -> torch.Tensor | None:
    """The teacher-forcing mask a model's ``forward`` takes while training, or None.

    PredRNN v2: <B, P+F-2> over input steps 1..P+F-2; E3D-LSTM: <B, F-1> over the forecast
    inputs. 1 = feed the true frame.
    """
    p, f = cfg.past, cfg.future
    if model_name == "predrnn-v2":
        r, eta = rss_probabilities(step, cfg)
        probs = torch.tensor([r] * (p - 1) + [eta] * (f - 1))
    elif model_name == "e3dlstm":
        probs = torch.full((f - 1,), max(0.0, 1.0 - step / max(cfg.ss_stop, 1)))
    else:
        return None
    return (torch.rand(b, len(probs), generator=generator) < probs).float()


def occupancy_loss(logits: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """Loss on the predicted frames. :param logits, target: <B, F, H, W> (target: probabilities)."""
    if kind == "bce":
        return F.binary_cross_entropy_with_logits(logits, target)
    if kind == "mse":
        return F.mse_loss(torch.sigmoid(logits), target)
    raise TrainingError(f"loss must be 'bce' or 'mse', got {kind!r}")


def decoupling_loss(pairs: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """PredRNN v2's memory decoupling loss: mean |cos| between adapter(dC) and adapter(dM),
    per channel over positions, averaged over layers and steps."""
    terms = []
    for dc, dm in pairs:
        a = F.normalize(dc.flatten(2), dim=2)
        b = F.normalize(dm.flatten(2), dim=2)
        terms.append((a * b).sum(2).abs().mean())
    return torch.stack(terms).mean()


class BaselineModule(pl.LightningModule):
    """Lightning wrapper: the forecaster, its losses and its optimizer."""

    def __init__(self, model_name: str, cfg, grid, seed: int = 0):
        super().__init__()
        self.model_name, self.cfg = model_name, cfg
        self.model = create_forecaster(model_name, grid=grid, **cfg.model_kwargs())
        self._gen = torch.Generator().manual_seed(seed)

    def losses(self, batch: dict, step: int) -> dict[str, torch.Tensor]:
        past = batch["past"]["ogm"].float()
        future = batch["future"]["ogm"].float()
        mask = sampling_mask(self.model_name, self.cfg, step, past.shape[0], self._gen)
        teacher = future if mask is not None else None
        out = self.model(past, future.shape[1], future=teacher,
                         true_mask=None if mask is None else mask.to(past.device))
        terms = {"frames": occupancy_loss(out["logits"], future, self.cfg.loss)}
        if self.model_name == "predrnn-v2":
            terms["decouple"] = decoupling_loss(out["decouple"])
            terms["loss"] = terms["frames"] + self.cfg.decouple_beta * terms["decouple"]
        else:
            terms["loss"] = terms["frames"]
        return terms

    def training_step(self, batch, batch_idx):
        terms = self.losses(batch, int(self.global_step))
        for key, value in terms.items():
            self.log(f"train/{key}", value, prog_bar=key == "loss", batch_size=self.cfg.batch_size)
        return terms["loss"]

    def validation_step(self, batch, batch_idx):
        past = batch["past"]["ogm"].float()
        future = batch["future"]["ogm"].float()
        logits = self.model(past, future.shape[1])["logits"]      # no teacher forcing
        loss = occupancy_loss(logits, future, self.cfg.loss)
        self.log("val/loss", loss, prog_bar=True, batch_size=past.shape[0])

    def configure_optimizers(self):
        opt = torch.optim.AdamW(self.model.parameters(), lr=self.cfg.lr,
                                weight_decay=self.cfg.weight_decay)
        total = max(self.cfg.max_steps, 1)
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def _loader(dataset, batch_size: int, *, shuffle: bool, num_samples: int | None = None,
            seed: int = 0):
    return window_batch_loader(dataset, batch_size, shuffle=shuffle, seed=seed,
                               num_samples=num_samples)


def train(request: TrainRequest) -> Path:
    """Train ``request.model`` on ``request.store``; return the forecaster checkpoint written."""
    name = request.model
    if name not in CONFIG_CLASSES:
        raise TrainingError(f"baselines.train: unknown baseline {name!r}; "
                            f"known: {', '.join(CONFIG_CLASSES)}")
    cfg = resolve_config(CONFIG_CLASSES[name], PRESETS[name], request.config)
    if request.max_steps is not None:
        from dataclasses import replace
        cfg = replace(cfg, max_steps=request.max_steps)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    if not Path(request.store).exists():
        raise TrainingError(f"--store: {request.store} does not exist")
    out_dir = Path(request.out)
    wcfg = WindowConfig(past=cfg.past, future=cfg.future, stride=cfg.train_stride)
    train_ds = WindowDataset(request.store, "train", wcfg)
    grid = train_ds.grid
    val_loader = None
    if cfg.val_windows:
        try:
            val_ds = WindowDataset(request.store, "val", WindowConfig(past=cfg.past,
                                   future=cfg.future, stride=4), max_windows=cfg.val_windows)
            val_loader = _loader(val_ds, cfg.batch_size, shuffle=False)
        except Exception:  # a store without a val split trains without validation
            val_loader = None
    module = BaselineModule(name, cfg, grid, seed=request.seed)
    # enough samples for every step (Lightning stops at max_steps); epochs never end early
    loader = _loader(train_ds, cfg.batch_size, shuffle=True,
                     num_samples=cfg.batch_size * cfg.max_steps, seed=request.seed)
    trainer = lightning_trainer(request, out_dir, cfg.max_steps,
                                val_check_interval=cfg.val_every if val_loader else None,
                                checkpoint_every=cfg.checkpoint_every,
                                gradient_clip_val=cfg.gradient_clip, log_every=10)
    t0 = time.perf_counter()
    trainer.fit(module, train_dataloaders=loader, val_dataloaders=val_loader,
                ckpt_path=_resume(request, out_dir))
    wall = time.perf_counter() - t0
    ckpt = out_dir / f"{name}.safetensors"
    if trainer.global_rank == 0:
        config = cfg.model_kwargs()
        save_checkpoint(ckpt, module.model, grid, config=config,
                        extra={"train_config": json.loads(json.dumps(_plain(cfg))),
                               "steps": int(trainer.global_step), "train_wall_s": round(wall, 1),
                               "store": str(request.store), "seed": request.seed})
        (out_dir / "train_summary.json").write_text(json.dumps(
            {"model": name, "config": request.config, "steps": int(trainer.global_step),
             "wall_s": round(wall, 1), "threads": torch.get_num_threads(),
             "train_windows": len(train_ds), "checkpoint": str(ckpt)}, indent=2))
    return ckpt


def _resume(request: TrainRequest, out_dir: Path) -> str | None:
    from ogmbench.training import resume_path
    return resume_path(request, out_dir)


def _plain(cfg) -> dict:
    from dataclasses import asdict
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()}
