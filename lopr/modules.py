"""LOPR's Lightning modules and the schedules they follow, all by optimizer step so that a
resumed run continues the same schedule.

- :class:`AutoencoderModule`: the VAE-GANs of every modality (manual optimisation: a G step,
  then a D step per iteration); reconstruction IS on held-out frames every ``val_every``.
- :class:`PredictorModule`: the transformer, trained on its own free-running rollouts from P
  ground-truth frames (gradients through the rollout, loss on every predicted frame), with
  the stage schedule (deterministic with z ~ N(0, I), low KL, KL ramp), the optional
  teacher-forcing warm-up and the annealed masking of conditioning tokens. Validation scores
  prior-sample rollouts in latent space and decoded IS (z = 0, one prior sample, best of K) on
  a few val windows, and keeps the best weights on those (:class:`BestWeights`).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from ogmbench.evaluation import metrics
from ogmbench.evaluation.evaluate import EvalConfig
from lopr import losses
from lopr.autoencoder import VAE, MultiScaleDiscriminator
from lopr.config import LoprConfig, PredictorTraining
from lopr.predictor import LoprPredictor


# ============================================================================================
# Schedules (functions of the optimizer step)
# ============================================================================================

def beta_schedule(step: int, t: PredictorTraining) -> tuple[str, float]:
    """(stage, KL weight) at an optimizer step: deterministic, low, then ramp to high."""
    if step < t.det_steps:
        return "deterministic", 0.0
    if step < t.det_steps + t.low_steps:
        return "low", t.beta_low
    frac = min(1.0, (step - t.det_steps - t.low_steps) / max(1, t.ramp_steps))
    return "high", t.beta_low + frac * (t.beta_high - t.beta_low)


def teacher_forcing_prob(step: int, t: PredictorTraining) -> float:
    """Probability of feeding a ground-truth frame: ``teacher_forcing`` falling linearly to 0
    at ``teacher_forcing_steps`` (0 from then on: free-running)."""
    if t.teacher_forcing <= 0 or step >= t.teacher_forcing_steps:
        return 0.0
    return t.teacher_forcing * (1.0 - step / t.teacher_forcing_steps)


def mask_prob(step: int, t: PredictorTraining) -> float:
    """Drop probability of each conditioning token: ``mask_start`` -> ``mask_end`` linearly
    over ``mask_steps`` steps, then 0 (the authors' schedule, in steps)."""
    if step >= t.mask_steps:
        return 0.0
    return t.mask_start + (t.mask_end - t.mask_start) * step / max(1, t.mask_steps - 1)


# ============================================================================================
# Autoencoders
# ============================================================================================

@torch.no_grad()
def reconstruction_scores(vae: VAE, frames, limit: int | None = None, batch: int = 32) -> dict:
    """Reconstruction (posterior mean -> decoder) IS and L1 of OGM frames, mean over frames.

    :param frames: a ``lopr.data.FrameData`` holding ``ogm``."""
    was_training = vae.training
    vae.eval()
    device = next(vae.parameters()).device
    n = len(frames) if limit is None else min(limit, len(frames))
    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    is_all, l1_all = [], []
    for i in range(0, n, batch):
        x = frames[idx[i:i + batch]]["ogm"].to(device)
        rec = vae.decode(vae.encode(x)[0])
        is_all.append(metrics.image_similarity(rec[:, 0].cpu().numpy().astype(np.float32),
                                               x[:, 0].cpu().numpy().astype(np.float32)))
        l1_all.append((rec - x).abs().flatten(1).mean(1).cpu().numpy())
    vae.train(was_training)
    is_all, l1_all = np.concatenate(is_all), np.concatenate(l1_all)
    return {"IS_mean": float(is_all.mean()),
            "IS_se": float(is_all.std(ddof=1) / np.sqrt(len(is_all))) if n > 1 else None,
            "l1_mean": float(l1_all.mean()), "frames": int(n)}


class AutoencoderModule(pl.LightningModule):
    """VAE-GANs of every modality, trained with manual optimisation (G step, then D step).

    ``global_step`` counts both optimizers, so iteration = global_step // 2.
    """

    def __init__(self, cfg: LoprConfig, modalities):
        super().__init__()
        self.cfg, self.tcfg = cfg, cfg.autoencoder
        self.modalities = list(modalities)
        self.vaes = torch.nn.ModuleDict({m: VAE(getattr(cfg, m)) for m in self.modalities})
        self.discs = torch.nn.ModuleDict({m: MultiScaleDiscriminator(getattr(cfg, m))
                                          for m in self.modalities})
        # one learned log-scale of the Laplace reconstruction NLL per modality
        self.logvars = torch.nn.ParameterDict({
            m: torch.nn.Parameter(torch.tensor(float(self.tcfg.logvar_init)),
                                  requires_grad=self.tcfg.learn_logvar)
            for m in self.modalities})
        for m in self.modalities:
            self.register_buffer(f"mean_path_{m}", torch.zeros(()))
        self.automatic_optimization = False
        self.heldout = None
        self.start_step = 0

    def on_train_start(self):
        self.start_step = int(self.global_step)   # > 0 when resumed

    def configure_optimizers(self):
        lr = self.tcfg.lr
        gen = list(self.vaes.parameters()) + [p for p in self.logvars.values() if p.requires_grad]
        return (torch.optim.Adam(gen, lr=lr, betas=(0.5, 0.9)),
                torch.optim.Adam(self.discs.parameters(), lr=lr, betas=(0.5, 0.9)))

    def generator_loss(self, m: str, x: torch.Tensor, it: int):
        """Encoder/decoder loss of modality m on images x <B, C, S, S> at iteration ``it``.

        :return: (loss, reconstruction <B, C, S, S>, {term: value} for logging); the
            adversarial and feature-matching terms stay on for the whole run once
            ``adv_start`` is reached (a VAE-GAN, not an autoencoder with a GAN warm-up).
        """
        t = self.tcfg
        logits, mean, logvar = self.vaes[m](x)
        rec = torch.sigmoid(logits)
        fake_out = self.discs[m](rec)
        with torch.no_grad():
            real_out = self.discs[m](x)
        fm = losses.feature_matching(real_out, fake_out)
        nll = losses.reconstruction_nll(rec, x, self.logvars[m], t.fm_weight * fm)
        kl = losses.vae_kl(mean, logvar)
        loss = nll + t.kl_beta * kl
        parts = {"nll": nll.detach(), "kl": kl.detach(), "fm": fm.detach(),
                 "l1": (rec - x).abs().mean().detach(), "logvar": self.logvars[m].detach()}
        if it >= t.adv_start and t.adv_weight > 0:
            adv = losses.generator_adversarial(fake_out)
            weight = (losses.adaptive_weight(nll, adv, self.vaes[m].decoder.conv_out.weight)
                      if t.adaptive_adv and torch.is_grad_enabled() else torch.ones(()))
            loss = loss + t.adv_weight * weight * adv
            parts.update({"g_adv": adv.detach(), "adv_weight": t.adv_weight * weight})
        if t.path_reg > 0 and it % t.path_every == 0 and torch.is_grad_enabled():
            pen, _ = losses.path_length_penalty(self.vaes[m].decoder,
                                                mean[: max(1, len(mean) // 2)],
                                                getattr(self, f"mean_path_{m}"))
            loss = loss + t.path_reg * t.path_every * pen
            parts["path"] = pen.detach()
        return loss, rec, parts

    def training_step(self, batch, _):
        t = self.tcfg
        it = self.global_step // 2  # two optimizer steps per iteration
        opt_g, opt_d = self.optimizers()
        g_total, recs = 0.0, {}
        for m in self.modalities:
            loss, recs[m], parts = self.generator_loss(m, batch[m], it)
            self.log_dict({f"{m}/{k}": v for k, v in parts.items()}, prog_bar=False)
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


# ============================================================================================
# Predictor
# ============================================================================================

class BestWeights:
    """The best predictor weights so far for each selection (``det``: z = 0 IS during the
    deterministic stage; ``stoch``: best-of-K IS after it), kept as safetensors files in
    ``folder`` with their score and step, so that a resumed run keeps its best."""

    def __init__(self, folder: Path, fresh: bool):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if fresh:
            for path in self.folder.glob("best-*.safetensors"):
                path.unlink()

    def path(self, kind: str) -> Path:
        return self.folder / f"best-{kind}.safetensors"

    def meta(self, kind: str) -> dict | None:
        from safetensors import safe_open
        if not self.path(kind).is_file():
            return None
        with safe_open(str(self.path(kind)), framework="pt") as f:
            return json.loads(f.metadata()["best"])

    def offer(self, kind: str, score: float | None, step: int, predictor: LoprPredictor,
              label: str | None = None) -> bool:
        """Keep ``predictor``'s weights if ``score`` (lower is better) beats the kept one;
        a None score (no val windows) always replaces a None score. ``label`` names the
        weights in the meta (two starting points share step 0)."""
        from safetensors.torch import save_file
        old = self.meta(kind)
        if old is not None and (old["score"] is None) != (score is None):
            if score is None:
                return False          # a scored candidate beats an unscored one
        elif old is not None and score is not None and old["score"] <= score:
            return False
        state = {k: v.detach().cpu().contiguous() for k, v in predictor.state_dict().items()}
        tmp = self.path(kind).with_suffix(".tmp")
        meta = {"score": score, "step": step, **({"label": label} if label else {})}
        save_file(state, str(tmp), metadata={"best": json.dumps(meta)})
        tmp.replace(self.path(kind))
        return True

    def load_into(self, kind: str, predictor: LoprPredictor) -> dict | None:
        """Load the best weights of ``kind`` into predictor; :return: their meta, or None."""
        from safetensors.torch import load_file
        meta = self.meta(kind)
        if meta is not None:
            predictor.load_state_dict(load_file(str(self.path(kind))))
        return meta


class PredictorModule(pl.LightningModule):
    """:param ogm_vae: the frozen OGM autoencoder, to decode val probes (kept out of the
        module's state: it is not trained here).
    :param probe: ``lopr.data.val_probe`` windows, or None (no decoded IS, no selection).
    :param best: where the best weights go (None: no selection)."""

    def __init__(self, cfg: LoprConfig, predictor: LoprPredictor, ogm_vae: VAE | None = None,
                 probe: dict | None = None, best: BestWeights | None = None):
        super().__init__()
        self.cfg, self.tcfg = cfg, cfg.predictor_training
        self.predictor = predictor
        self._frozen = {"vae": ogm_vae, "probe": probe}   # plain dict: not submodules
        if ogm_vae is not None:   # decoded only, never trained here
            ogm_vae.eval().requires_grad_(False)
        ev = EvalConfig()         # the evaluator's IS classes, for decoded_class_balanced
        self._is_classes = ((ev.occupied_threshold, ev.free_threshold)
                            if self.tcfg.decoded_class_balanced else None)
        self.best = best
        self.last_scores: dict = {}
        self.initial_scores: dict = {}   # {label: probe} of the starting weights (offer_initial)
        self.start_step = 0

    def on_train_start(self):
        self.start_step = int(self.global_step)   # > 0 when resumed

    def on_train_batch_end(self, *args):
        # the deterministic stage's last weights are always a lopr-det candidate
        if self.best is not None and self.global_step == self.tcfg.det_steps \
                and self.global_rank == 0:
            scores = self.probe_scores()
            self.best.offer("det", scores.get("IS_zero"), int(self.global_step), self.predictor)

    def configure_optimizers(self):
        return torch.optim.AdamW(self.predictor.parameters(), lr=self.tcfg.lr,
                                 weight_decay=self.tcfg.weight_decay)

    def _feed(self, future: torch.Tensor, prob: float):
        """Scheduled-sampling feed for ``LoprPredictor.rollout``: each sample's next input is
        its ground-truth frame with probability ``prob``, else its own prediction."""
        if prob <= 0:
            return None

        def feed(step, pred):
            use_truth = torch.rand(len(pred), 1, 1, 1, 1, device=pred.device) < prob
            return torch.where(use_truth, future[:, step:step + 1], pred)
        return feed

    def training_step(self, batch, _):
        past, future = batch["past"], batch["future"]
        step = self.global_step
        stage, beta = beta_schedule(step, self.tcfg)
        b, z_dim = len(future), self.predictor.cfg.z_stoch
        conditioned = len(self.predictor.cfg.inputs) > 1
        tf = teacher_forcing_prob(step, self.tcfg)
        drop = mask_prob(step, self.tcfg) if conditioned else 0.0   # nothing to mask otherwise
        padding = self.predictor.scene_padding(past, drop) if conditioned else None
        if stage != "deterministic" and self.tcfg.train_samples > 1:
            return self._best_of_many_step(batch, padding, tf, drop)
        if stage == "deterministic":  # z from the prior, no posterior (authors and paper)
            z = torch.randn(b, z_dim, device=future.device)
            kl = torch.zeros((), device=future.device)
        else:  # z_stoch from the posterior over all frames (reparameterised)
            mean, logvar = self.predictor.posterior_params(torch.cat([past["ogm"], future], 1))
            z = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar)
            kl = losses.posterior_kl(mean, logvar)
        if tf >= 1.0:   # fully teacher-forced: the parallel pass gives the same predictions
            pred = self.predictor(past, future, z, padding)
        else:           # free-running from the P past frames, differentiated through
            pred = self.predictor.rollout(past, future.shape[1], z, padding=padding,
                                          feed=self._feed(future, tf))
        mse = losses.latent_mse(pred, future)    # every predicted frame
        loss = mse + beta * kl
        self.log_dict({"train/mse": mse, "train/kl": kl, "train/beta": beta,
                       "train/teacher_forcing": tf, "train/mask_prob": drop}, prog_bar=True)
        return loss

    def _best_of_many_step(self, batch, padding, tf: float, drop: float):
        """``train_samples`` = K prior draws per window, K rollouts from one scene encoding;
        the loss is each window's closest rollout's latent MSE (losses.best_of_many_mse), or
        with ``decoded_weight`` its latent MSE + the decoded frames' L1 (:meth:`_decoded_l1`)."""
        past, future = batch["past"], batch["future"]
        k, b = self.tcfg.train_samples, len(future)
        z = torch.randn(b * k, self.predictor.cfg.z_stoch, device=future.device)
        rep = lambda v: None if v is None else v.repeat_interleave(k, dim=0)   # noqa: E731
        scene = rep(self.predictor.encode_scene(past, padding))
        pred = self.predictor.rollout({"ogm": rep(past["ogm"])}, future.shape[1], z,
                                      scene_emb=scene, padding=rep(padding),
                                      feed=self._feed(rep(future), tf))
        logs = {"train/teacher_forcing": tf, "train/mask_prob": drop}
        if self.tcfg.decoded_weight <= 0:
            loss = losses.best_of_many_mse(pred, future, k)
            self.log_dict({"train/mse_best_of_many": loss, **logs}, prog_bar=True)
            return loss
        w = self.tcfg.decoded_weight
        mse = losses.per_sample_mse(pred, future, k)                     # (B*K,)
        frames = torch.randperm(future.shape[1])[:self.tcfg.decoded_frames].sort().values
        with torch.no_grad():   # choose the closest sample without keeping K decoders' graphs
            l1_all = self._decoded_l1(pred.detach(), batch, frames, k)
            total = (mse.detach() + w * l1_all).view(b, k)
            rows = total.argmin(1) + torch.arange(b, device=mse.device) * k
        l1 = self._decoded_l1(pred[rows], batch, frames, 1)
        loss = (mse[rows] + w * l1).mean()
        # the chosen sample's latent MSE: chosen on MSE + w * L1, so not cpu-mc-bom's curve
        self.log_dict({"train/loss_best_of_many": loss, "train/mse_chosen": mse[rows].mean(),
                       "train/decoded_l1": l1.mean(), **logs}, prog_bar=True)
        return loss

    def _decoded_l1(self, pred, batch, frames, k: int):
        """losses.seen_l1 of the frozen OGM decoder's frames ``frames`` of rollouts ``pred``
        <B * k, F, c, h, w> against the batch's true frames (window b: rows b*k .. b*k+k-1)
        -> <B * k>. The decoder is frozen but differentiated through."""
        truth = batch["truth"][:, frames]
        probs = self._decode(pred[:, frames].flatten(0, 1), truth.shape[-2:])
        probs = probs.view(len(pred), len(frames), *truth.shape[-2:])
        truth = truth.to(pred.device).repeat_interleave(k, dim=0)
        seen = batch["seen"][:, frames].to(pred.device).repeat_interleave(k, dim=0)
        return losses.seen_l1(probs, truth, seen, self._is_classes)

    def _decode(self, latents, hw) -> torch.Tensor:
        """Normalised OGM latents <N, c, h, w> -> the frozen decoder's probabilities
        <N, H, W>, resized to the truth's ``hw`` if the decoder's grid differs."""
        probs = self._frozen["vae"].to(latents.device).decode(
            self.predictor.denormalize("ogm", latents))
        if probs.shape[-2:] != tuple(hw):
            probs = F.interpolate(probs, size=tuple(hw), mode="bilinear")
        return probs[:, 0]

    def offer_initial(self, label: str = "predictor_init") -> None:
        """Score the starting weights (a ``predictor_init`` checkpoint, ``label`` says which
        form of them) on the probe and offer them to the selection they compete in, so a
        fine-tune never ships worse weights on val than the ones it started from."""
        scores = self.probe_scores()
        if scores:
            self.initial_scores[label] = {**scores, "step": 0}
            self._offer(scores, 0, label)

    def _offer(self, scores: dict, step: int, label: str | None = None) -> None:
        """Record probe ``scores`` at ``step`` and offer the weights to their selection:
        ``det`` (z = 0 IS) up to the end of the deterministic stage, ``stoch`` (best-of-K IS)
        after it or when there is none."""
        self.last_scores = {**scores, "step": step}
        if self.best is None or self.global_rank != 0:
            return
        if 0 < self.tcfg.det_steps and step <= self.tcfg.det_steps:
            self.best.offer("det", scores["IS_zero"], step, self.predictor, label)
        else:
            k = max(1, self.tcfg.val_samples)
            self.best.offer("stoch", scores[f"IS_best_of_{k}"], step, self.predictor, label)

    # -- validation -----------------------------------------------------------------------
    def validation_step(self, batch, batch_idx):
        past, future = batch["past"], batch["future"]
        g = torch.Generator().manual_seed(1000 + batch_idx)   # the same prior draws each time
        z = torch.randn(len(future), self.predictor.cfg.z_stoch, generator=g).to(future.device)
        roll = self.predictor.rollout(past, future.shape[1], z)
        self.log("val/rollout_mse_prior", losses.latent_mse(roll, future),
                 batch_size=len(future))
        self.log("val/teacher_mse", losses.latent_mse(self.predictor(past, future, z), future),
                 batch_size=len(future))

    @torch.no_grad()
    def probe_scores(self) -> dict[str, float]:
        """Decoded IS over the probe windows' F frames (mean over windows): z = 0, one prior
        sample, and best of ``val_samples`` prior samples (per window, the lowest mean IS);
        plus the prior-sample and best-of-K latent MSE."""
        vae, probe = self._frozen["vae"], self._frozen["probe"]
        if vae is None or probe is None:
            return {}
        device = self.device
        past = {m: v.to(device) for m, v in probe["past"].items()}
        future, truth = probe["future"].to(device), probe["truth"]
        n, f = future.shape[:2]
        k, z_dim = max(1, self.tcfg.val_samples), self.predictor.cfg.z_stoch
        g = torch.Generator().manual_seed(7)
        z = torch.cat([torch.zeros(n, z_dim), torch.randn(n * k, z_dim, generator=g)]).to(device)
        reps = 1 + k
        past_rep = {m: v.repeat(reps, *[1] * (v.dim() - 1)) for m, v in past.items()}
        roll = self.predictor.rollout(past_rep, f, z)                  # (n*(1+K), F, c, 4, 4)
        probs = self._decode(roll.flatten(0, 1), truth.shape[-2:]).clamp(0, 1)
        probs = probs.reshape(reps, n, f, *truth.shape[-2:]).cpu()
        if self.tcfg.probe_seen_only:   # unseen cells: the truth's value, so they cost nothing
            probs = torch.where(probe["seen"][None], probs, truth[None])
        probs = probs.numpy()
        is_frames = np.stack([metrics.image_similarity(probs[r].reshape(n * f, *truth.shape[-2:]),
                                                       truth.reshape(n * f, *truth.shape[-2:])
                                                       .numpy()).reshape(n, f)
                              for r in range(reps)])                   # (1+K, n, F)
        per_window = is_frames.mean(axis=2)                            # (1+K, n)
        mse = ((roll.reshape(reps, n, *roll.shape[1:]) - future[None]) ** 2).flatten(2).mean(2)
        return {"IS_zero": float(per_window[0].mean()),
                "IS_prior": float(per_window[1].mean()),
                f"IS_best_of_{k}": float(per_window[1:].min(axis=0).mean()),
                "rollout_mse_zero": float(mse[0].mean()),
                "rollout_mse_prior": float(mse[1].mean()),
                f"rollout_mse_best_of_{k}": float(mse[1:].min(dim=0).values.mean())}

    def on_validation_epoch_end(self):
        if self.trainer is not None and self.trainer.sanity_checking:
            return
        scores = self.probe_scores()
        if not scores:
            return
        self.log_dict({f"val/{k}": v for k, v in scores.items()})
        self._offer(scores, int(self.global_step))
