"""LOPR training: ``ogmbench train --model lopr --stage autoencoder|predictor``.

Stage ``autoencoder`` trains one VAE-GAN per modality the store has (OGM; camera and map when
built with them) and writes ``<out>/autoencoder.safetensors`` plus ``<out>/reconstruction.json``
(reconstruction IS on held-out val/test frames). Stage ``predictor`` encodes the store once
into latents (``lopr.latents``), then trains the transformer through three stages
(deterministic, KL beta_low, KL ramped to beta_high) and writes forecaster checkpoints
``<out>/lopr-det.safetensors`` (after the deterministic stage), ``<out>/lopr.safetensors`` and,
when the store has camera and map, ``<out>/lopr-all.safetensors`` (a second predictor
conditioned on them). The predictor stage finds the autoencoder at
``LoprConfig.autoencoder_checkpoint`` or, by default, ``<out>/../lopr-autoencoder/``.

Both stages run through ``ogmbench.training.lightning_trainer``: CSV + TensorBoard logs,
checkpoints every ``checkpoint_every`` steps and ``last.ckpt`` for ``--resume``, seeds, and DDP
with ``--devices N`` on GPUs (the same command).
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from lopr import losses
from lopr.autoencoder import VAE, MultiScaleDiscriminator
from lopr.config import PRESETS, LoprConfig
from lopr.forecaster import Lopr, LoprAll, LoprDeterministic
from lopr.latents import encode_store, latents_path, load_latents
from lopr.predictor import LoprPredictor
from ogmbench import metrics
from ogmbench.forecaster import file_sha256, save_checkpoint
from ogmbench.store import OgmStore
from ogmbench.training import (TrainingError, TrainRequest, lightning_trainer,
                               read_config_file, resume_path, window_batch_loader)
from ogmbench.windows import WindowConfig, window_starts

AE_FILE = "autoencoder.safetensors"
MODALITIES = ("ogm", "camera", "map")


def load_config(choice: str) -> LoprConfig:
    """A preset name, or a JSON file of LoprConfig fields (nested dicts); an optional
    ``"preset"`` key names the preset the file's fields override."""
    if choice in PRESETS:
        return PRESETS[choice]
    path, data = read_config_file(choice, PRESETS)
    base = PRESETS.get(data.pop("preset", "paper"))
    if base is None:
        raise TrainingError(f"{path}: unknown preset; known: {', '.join(PRESETS)}")
    try:
        merged = base.to_dict()
        for key, value in data.items():
            if isinstance(value, dict) and isinstance(merged.get(key), dict):
                unknown = set(value) - set(merged[key])
                if unknown:
                    raise TypeError(f"unknown {key} field(s) {sorted(unknown)}")
                merged[key] = {**merged[key], **value}
            else:
                merged[key] = value
        return LoprConfig.from_dict(merged)
    except TypeError as exc:
        raise TrainingError(f"{path}: {exc}") from None


def train(request: TrainRequest) -> Path:
    cfg = load_config(request.config)
    if not Path(request.store).exists():
        raise TrainingError(f"--store {request.store}: not found")
    if request.stage == "autoencoder":
        return train_autoencoder(request, cfg)
    if request.stage == "predictor":
        return train_predictor(request, cfg)
    raise TrainingError("lopr has two stages: --stage autoencoder, then --stage predictor "
                        f"(got {request.stage!r})")


def _loader(dataset, batch_size: int, shuffle: bool, seed: int = 0, num_samples: int = 10**8):
    """Whole batches built by the dataset (see ogmbench.training.window_batch_loader)."""
    return window_batch_loader(dataset, batch_size, shuffle=shuffle, seed=seed,
                               num_samples=num_samples)


# ============================================================================================
# Stage 1: autoencoders
# ============================================================================================

class FrameData(torch.utils.data.Dataset):
    """Every frame of a split's scenes, held in memory as uint8, as model inputs in [0, 1].

    ``ds[[i, j, ...]]`` -> {"ogm": (B, 1, H, W), "camera": (B, 3, H, W), "map": (B, L, H, W)}.
    """

    def __init__(self, store: OgmStore, split: str, modalities, max_frames: int | None = None):
        self.modalities = [m for m in modalities
                           if all(getattr(store.scene(s), m) is not None
                                  for s in store.scene_names(split))]
        names = store.scene_names(split)
        if not names:
            raise TrainingError(f"{store.path}: no complete scene of split {split!r}")
        data = {m: [] for m in self.modalities}
        for s in names:
            scene = store.scene(s)
            for m in self.modalities:
                arr = np.asarray(getattr(scene, m)[:])
                data[m].append(arr[:, 0] if m == "camera" else arr)   # first camera
        self.data = {m: np.concatenate(v) for m, v in data.items()}
        n = len(self.data["ogm"])
        self.index = (np.linspace(0, n - 1, max_frames).round().astype(int)
                      if max_frames and max_frames < n else np.arange(n))

    def __len__(self):
        return len(self.index)

    def __getitem__(self, idx):
        rows = self.index[np.asarray(idx)]
        out = {}
        for m, arr in self.data.items():
            x = torch.from_numpy(arr[rows]).float() / 255.0
            out[m] = x[:, None] if m == "ogm" else x
        return out


class AutoencoderModule(pl.LightningModule):
    """VAE-GANs of every modality, trained with manual optimisation (G step, then D step)."""

    def __init__(self, cfg: LoprConfig, modalities):
        super().__init__()
        self.cfg, self.tcfg = cfg, cfg.autoencoder
        self.modalities = list(modalities)
        self.vaes = torch.nn.ModuleDict({m: VAE(getattr(cfg, m)) for m in self.modalities})
        self.discs = torch.nn.ModuleDict({m: MultiScaleDiscriminator(getattr(cfg, m))
                                          for m in self.modalities})
        for m in self.modalities:
            self.register_buffer(f"mean_path_{m}", torch.zeros(()))
        self.automatic_optimization = False
        self.heldout: FrameData | None = None

    def fit_size(self, m: str, x):
        """Inputs resized (area) to the autoencoder's size, 4 * 2**num_down (the cpu preset
        encodes camera and map at 64 x 64)."""
        size = 4 * 2 ** getattr(self.cfg, m).num_down
        return x if x.shape[-2:] == (size, size) else F.interpolate(x, size=(size, size),
                                                                     mode="area")

    def configure_optimizers(self):
        lr = self.tcfg.lr
        return (torch.optim.Adam(self.vaes.parameters(), lr=lr, betas=(0.5, 0.9)),
                torch.optim.Adam(self.discs.parameters(), lr=lr, betas=(0.5, 0.9)))

    def training_step(self, batch, _):
        t = self.tcfg
        it = self.global_step // 2  # two optimizer steps per iteration
        opt_g, opt_d = self.optimizers()
        g_total, recs = 0.0, {}
        batch = {m: self.fit_size(m, x) for m, x in batch.items()}
        for m in self.modalities:
            x = batch[m]
            logits, mean, logvar = self.vaes[m](x)
            rec = torch.sigmoid(logits)
            recs[m] = rec
            l1 = (rec - x).abs().mean()
            kl = losses.vae_kl(mean, logvar, pixels=x[0].numel())
            fake_out = self.discs[m](rec)
            with torch.no_grad():
                real_out = self.discs[m](x)
            fm = losses.feature_matching(real_out, fake_out)
            loss = t.rec_weight * l1 + t.kl_beta * kl + t.fm_weight * fm
            if it >= t.adv_start and t.adv_weight > 0:
                adv = losses.generator_adversarial(fake_out)
                loss = loss + t.adv_weight * adv
                self.log(f"{m}/g_adv", adv)
            if t.path_reg > 0 and it % t.path_every == 0:
                pen, _ = losses.path_length_penalty(self.vaes[m].decoder,
                                                    mean[: max(1, len(mean) // 2)],
                                                    getattr(self, f"mean_path_{m}"))
                loss = loss + t.path_reg * t.path_every * pen
                self.log(f"{m}/path", pen)
            self.log_dict({f"{m}/l1": l1, f"{m}/kl": kl, f"{m}/fm": fm}, prog_bar=m == "ogm")
            g_total = g_total + loss
        opt_g.zero_grad(set_to_none=True)
        self.manual_backward(g_total)
        opt_g.step()

        d_total = 0.0
        r1_step = t.r1_weight > 0 and it % t.r1_every == 0
        for m in self.modalities:
            real = batch[m].detach().requires_grad_(r1_step)
            real_out = self.discs[m](real)
            fake_out = self.discs[m](recs[m].detach())
            d_loss = losses.discriminator_adversarial(real_out, fake_out)
            if r1_step:
                r1 = losses.r1_penalty(sum(o[0].sum() for o in real_out), real)
                d_loss = d_loss + 0.5 * t.r1_weight * t.r1_every * r1
                self.log(f"{m}/r1", r1)
            self.log(f"{m}/d_loss", d_loss)
            d_total = d_total + d_loss
        opt_d.zero_grad(set_to_none=True)
        self.manual_backward(d_total)
        opt_d.step()

        if self.heldout is not None and it > 0 and it % t.val_every == 0:
            score = reconstruction_scores(self.vaes["ogm"], self.heldout, limit=64)
            self.log("val/rec_IS", score["IS_mean"])
            self.log("val/rec_l1", score["l1_mean"])


@torch.no_grad()
def reconstruction_scores(vae: VAE, frames: FrameData, limit: int | None = None,
                          batch: int = 32) -> dict:
    """Reconstruction (posterior mean -> decoder) IS and L1 of OGM frames, mean over frames."""
    was_training = vae.training
    vae.eval()
    n = len(frames) if limit is None else min(limit, len(frames))
    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    is_all, l1_all = [], []
    for i in range(0, n, batch):
        x = frames[idx[i:i + batch]]["ogm"]
        rec = vae.decode(vae.encode(x)[0])
        is_all.append(metrics.image_similarity(rec[:, 0].numpy().astype(np.float32),
                                               x[:, 0].numpy().astype(np.float32)))
        l1_all.append((rec - x).abs().flatten(1).mean(1).numpy())
    vae.train(was_training)
    is_all, l1_all = np.concatenate(is_all), np.concatenate(l1_all)
    return {"IS_mean": float(is_all.mean()),
            "IS_se": float(is_all.std(ddof=1) / np.sqrt(len(is_all))) if n > 1 else None,
            "l1_mean": float(l1_all.mean()), "frames": int(n)}


def save_autoencoders(path: Path, vaes: dict, cfg: LoprConfig, extra: dict | None = None) -> str:
    from safetensors.torch import save_file
    state = {f"{m}.{k}": v.detach().cpu().contiguous()
             for m, vae in vaes.items() for k, v in vae.state_dict().items()}
    meta = {"configs": {m: dataclasses.asdict(getattr(cfg, m)) for m in vaes}, **(extra or {})}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(path), metadata={"lopr_autoencoder": json.dumps(meta)})
    return file_sha256(path)


def load_autoencoders(path: str | Path) -> tuple[dict[str, VAE], dict, str]:
    """Autoencoders written by :func:`save_autoencoders` (safetensors: no pickles).

    :return: ({modality: VAE in eval mode}, {modality: AutoencoderConfig dict}, sha256)."""
    from safetensors import safe_open
    from lopr.config import AutoencoderConfig
    path = Path(path)
    if not path.is_file():
        raise TrainingError(f"{path}: no autoencoder checkpoint (run --stage autoencoder first)")
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads((f.metadata() or {})["lopr_autoencoder"])
        state = {k: f.get_tensor(k) for k in f.keys()}
    vaes = {}
    for m, c in meta["configs"].items():
        vae = VAE(AutoencoderConfig(**c))
        vae.load_state_dict({k[len(m) + 1:]: v for k, v in state.items() if k.startswith(m + ".")})
        vaes[m] = vae.eval()
    return vaes, meta["configs"], file_sha256(path)


def train_autoencoder(request: TrainRequest, cfg: LoprConfig) -> Path:
    out = Path(request.out)
    store = OgmStore.open(request.store)
    t = cfg.autoencoder
    torch.set_num_threads(min(torch.get_num_threads(), 2))
    data = FrameData(store, "train", MODALITIES)
    heldout_split = "val" if store.scene_names("val") else "test"
    heldout = FrameData(store, heldout_split, ("ogm",), max_frames=t.val_frames)
    steps = request.max_steps or t.max_steps
    module = AutoencoderModule(cfg, data.modalities)
    module.heldout = heldout
    trainer = lightning_trainer(request, out, max_steps=2 * steps,
                                checkpoint_every=max(2, 2 * min(500, steps)), log_every=10)
    started = time.time()
    trainer.fit(module, train_dataloaders=_loader(data, t.batch_size, True, request.seed),
                ckpt_path=resume_path(request, out))
    wall = time.time() - started
    if trainer.global_rank != 0:
        return out / AE_FILE
    vaes = {m: module.vaes[m].cpu().eval() for m in module.modalities}
    sha = save_autoencoders(out / AE_FILE, vaes, cfg, {"steps": steps, "store": str(store.path)})
    report = {"autoencoder": str(out / AE_FILE), "sha256": sha, "steps": steps,
              "train_frames": len(data), "modalities": module.modalities,
              "train_wall_s": wall, "held_out": {}}
    for split in ("val", "test"):
        if store.scene_names(split):
            frames = FrameData(store, split, ("ogm",), max_frames=t.val_frames)
            report["held_out"][split] = reconstruction_scores(vaes["ogm"], frames)
    (out / "reconstruction.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report["held_out"]))
    return out / AE_FILE


# ============================================================================================
# Stage 2: predictor
# ============================================================================================

class LatentWindows(torch.utils.data.Dataset):
    """P + F windows of latents (gap-free, like ogmbench.windows), normalised by ``stats``.

    ``ds[[i, ...]]`` -> {"past": {m: (B, P, c, 4, 4)}, "future": (B, F, c, 4, 4)}; camera and
    map are past frames only.
    """

    def __init__(self, latents: dict, past: int, future: int, modalities, stats: dict):
        wcfg = WindowConfig(past=past, future=future)
        self.latents, self.past, self.future = latents, past, future
        self.modalities, self.stats = list(modalities), stats
        self.index = [(s, int(st)) for s, lat in sorted(latents.items())
                      for st in window_starts(lat["timestamp_us"], wcfg)]
        if not self.index:
            raise TrainingError(f"no window of {past}+{future} frames in the latents")

    def __len__(self):
        return len(self.index)

    def _norm(self, m, x):
        shift, scale = self.stats[m]
        return torch.from_numpy((x - shift[:, None, None]) / scale[:, None, None]).float()

    def __getitem__(self, idx):
        p, f = self.past, self.future
        wins = [self.index[i] for i in np.asarray(idx).reshape(-1)]
        past = {m: self._norm(m, np.stack([self.latents[s][m][st:st + p] for s, st in wins]))
                for m in self.modalities}
        fut = self._norm("ogm", np.stack([self.latents[s]["ogm"][st + p:st + p + f]
                                          for s, st in wins]))
        return {"past": past, "future": fut}


def latent_stats(latents: dict, modalities) -> dict:
    """Per-channel (mean, std) of the training latents, <np.float32: c> each."""
    out = {}
    for m in modalities:
        x = np.concatenate([lat[m] for lat in latents.values()])          # (N, c, 4, 4)
        out[m] = (x.mean(axis=(0, 2, 3)).astype(np.float32),
                  (x.std(axis=(0, 2, 3)) + 1e-4).astype(np.float32))
    return out


def beta_schedule(step: int, t) -> tuple[str, float]:
    """(stage, KL weight) at an optimizer step: deterministic, low, then ramp to high."""
    if step < t.det_steps:
        return "deterministic", 0.0
    if step < t.det_steps + t.low_steps:
        return "low", t.beta_low
    frac = min(1.0, (step - t.det_steps - t.low_steps) / max(1, t.ramp_steps))
    return "high", t.beta_low + frac * (t.beta_high - t.beta_low)


class PredictorModule(pl.LightningModule):
    def __init__(self, cfg: LoprConfig, pcfg, stats: dict, on_deterministic_done=None):
        super().__init__()
        self.cfg, self.tcfg = cfg, cfg.predictor_training
        self.predictor = LoprPredictor(pcfg)
        for m, (shift, scale) in stats.items():
            getattr(self.predictor, f"shift_{m}").copy_(torch.from_numpy(shift))
            getattr(self.predictor, f"scale_{m}").copy_(torch.from_numpy(scale))
        self.on_deterministic_done = on_deterministic_done

    def configure_optimizers(self):
        return torch.optim.AdamW(self.predictor.parameters(), lr=self.tcfg.lr,
                                 weight_decay=self.tcfg.weight_decay)

    def training_step(self, batch, _):
        past, future = batch["past"], batch["future"]
        stage, beta = beta_schedule(self.global_step, self.tcfg)
        b = len(future)
        if stage == "deterministic":
            z = torch.zeros(b, self.predictor.cfg.z_stoch, device=future.device)
            kl = torch.zeros((), device=future.device)
        else:  # z_stoch from the posterior over all frames (reparameterised)
            mean, logvar = self.predictor.posterior_params(torch.cat([past["ogm"], future], 1))
            z = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar)
            kl = losses.posterior_kl(mean, logvar)
        inputs = future
        if self.tcfg.scheduled_sampling > 0:  # feed back own predictions for some frames
            with torch.no_grad():
                first = self.predictor(past, future, z)
            swap = torch.rand(b, future.shape[1], 1, 1, 1, device=future.device) \
                < self.tcfg.scheduled_sampling
            inputs = torch.where(swap, first, future)
        pred = self.predictor(past, inputs, z)
        mse = losses.latent_mse(pred, future)
        loss = mse + beta * kl
        self.log_dict({"train/mse": mse, "train/kl": kl, "train/beta": beta}, prog_bar=True)
        return loss

    def on_train_batch_end(self, *args):
        if self.global_step == self.tcfg.det_steps and self.on_deterministic_done:
            self.on_deterministic_done(self)

    def validation_step(self, batch, _):
        past, future = batch["past"], batch["future"]
        z = torch.zeros(len(future), self.predictor.cfg.z_stoch, device=future.device)
        roll = self.predictor.rollout(past, future.shape[1], z)
        self.log("val/rollout_mse", losses.latent_mse(roll, future), batch_size=len(future))
        self.log("val/teacher_mse", losses.latent_mse(self.predictor(past, future, z), future),
                 batch_size=len(future))


def _forecaster_checkpoint(path: Path, cls, predictor: LoprPredictor, vaes: dict,
                           ae_configs: dict, grid, extra: dict) -> Path:
    config = {f"{m}_autoencoder": ae_configs[m] for m in cls.inputs}
    config["predictor"] = dataclasses.asdict(predictor.cfg)
    model = cls(grid=grid, **config)
    for m in cls.inputs:
        model.autoencoders[m].load_state_dict(vaes[m].state_dict())
    model.predictor.load_state_dict(predictor.state_dict())
    save_checkpoint(path, model, grid, config=json.loads(json.dumps(config)), extra=extra)
    return path


def train_predictor(request: TrainRequest, cfg: LoprConfig) -> Path:
    out = Path(request.out)
    store = OgmStore.open(request.store)
    t = cfg.predictor_training
    torch.set_num_threads(min(torch.get_num_threads(), 2))
    ae_path = Path(cfg.autoencoder_checkpoint or out.parent / "lopr-autoencoder" / AE_FILE)
    vaes, ae_configs, ae_sha = load_autoencoders(ae_path)
    root = encode_store(store, vaes, ae_sha)
    train_names, val_names = store.scene_names("train"), store.scene_names("val")
    if not train_names:
        raise TrainingError(f"{store.path}: no train scenes")
    latents = load_latents(root, train_names)
    val_latents = load_latents(root, val_names) if val_names else {}
    have = [m for m in MODALITIES if m in vaes and all(m in v for v in latents.values())]
    variants = [("lopr", Lopr, ("ogm",))]
    if t.conditioned and set(have) >= {"camera", "map"}:
        variants.append(("lopr-all", LoprAll, ("ogm", "camera", "map")))
    steps = request.max_steps or (t.det_steps + t.low_steps + t.high_steps)
    extra = {"autoencoder": str(ae_path), "autoencoder_sha256": ae_sha,
             "latents": str(latents_path(store.path, ae_sha)), "steps": steps,
             "config": request.config}
    timings, result = {}, None
    for name, cls, inputs in variants:
        run_dir = out / name
        final = out / f"{name}.safetensors"
        pcfg = dataclasses.replace(cfg.predictor, inputs=inputs)
        stats = latent_stats(latents, inputs)
        data = LatentWindows(latents, t.past, t.future, inputs, stats)
        val = (LatentWindows(val_latents, t.past, t.future, inputs, stats)
               if val_latents else None)

        def det_done(module, _cls=cls, _name=name):
            if _name == "lopr":
                _forecaster_checkpoint(out / "lopr-det.safetensors", LoprDeterministic,
                                       module.predictor, vaes, ae_configs, store.grid,
                                       {**extra, "stage": "deterministic",
                                        "step": module.global_step})

        module = PredictorModule(cfg, pcfg, stats, on_deterministic_done=det_done)
        val_every = min(t.val_every, steps)
        trainer = lightning_trainer(request, run_dir, max_steps=steps,
                                    val_check_interval=val_every if val else None,
                                    checkpoint_every=max(1, min(500, steps)),
                                    gradient_clip_val=1.0)
        started = time.time()
        val_loader = _loader(val, 64, False) if val else None
        if val is not None:  # a fixed, evenly spread subset keeps validation cheap
            val.index = val.index[::max(1, len(val.index) // 256)]
        trainer.fit(module, train_dataloaders=_loader(data, t.batch_size, True, request.seed),
                    val_dataloaders=val_loader, ckpt_path=resume_path(request, run_dir)
                    if (run_dir / "checkpoints" / "last.ckpt").is_file() else None)
        timings[name] = time.time() - started
        if trainer.global_rank != 0:
            continue
        module.predictor.cpu().eval()
        if name == "lopr" and not (out / "lopr-det.safetensors").is_file():
            det_done(module)  # fewer steps than the deterministic stage (smoke runs)
        _forecaster_checkpoint(final, cls, module.predictor, vaes, ae_configs, store.grid,
                               {**extra, "stage": beta_schedule(steps - 1, t)[0],
                                "train_windows": len(data), "train_wall_s": timings[name]})
        result = result or final
    (out / "predictor_runs.json").write_text(json.dumps(
        {"checkpoints": [str(out / f"{n}.safetensors") for n, _, _ in variants]
         + [str(out / "lopr-det.safetensors")], "train_wall_s": timings, **extra}, indent=1))
    return result or out / "lopr.safetensors"
