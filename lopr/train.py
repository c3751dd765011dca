"""LOPR's stage runner: ``ogmbench train --model lopr --stage autoencoder|predictor``.

Stage ``autoencoder`` trains one VAE-GAN per modality the store has (OGM; camera and map when
built with them) and writes ``<out>/autoencoder.safetensors`` plus ``<out>/reconstruction.json``
(reconstruction IS on held-out val/test frames). Stage ``predictor`` encodes the store once
into latents (``lopr.latents``), then trains the transformer through its three stages and
writes forecaster checkpoints ``<out>/lopr-det.safetensors`` (best on val during the
deterministic stage), ``<out>/lopr.safetensors`` (best on val after it) and, when the store has
camera and map, ``<out>/lopr-all.safetensors`` (a second predictor conditioned on them). The
predictor stage finds the autoencoder at ``LoprConfig.autoencoder_checkpoint`` or, by default,
``<out>/../lopr-autoencoder/``.

Both stages run through ``ogmbench.models.training.lightning_trainer`` (CSV + TensorBoard logs,
checkpoints, ``last.ckpt`` for ``--resume``, seeds, DDP with ``--devices N``), and end with
``ogmbench.models.train_report.write_train_report`` (loss curves and ``train_summary.json``). The
data live in ``lopr.data``, the Lightning modules and schedules in ``lopr.modules``.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from ogmbench.data.store import OgmStore
from ogmbench.models.train_report import write_train_report
from ogmbench.models.training import (TrainingError, TrainRequest, clock_summary, lightning_trainer,
                                      read_config_file, resume_path)
from lopr.checkpoints import AE_FILE, load_autoencoders, save_autoencoders, write_forecaster
from lopr.config import PRESETS, LoprConfig, latent_shapes
from lopr.data import (FrameData, LastPastFrameWindows, LatentWindows, latent_stats, loader,
                       val_probe)
from lopr.forecaster import Lopr, LoprAll, LoprDeterministic
from lopr.latents import encode_store, latents_path, load_latents
from lopr.modules import (AutoencoderModule, BestWeights, PredictorModule, beta_schedule,
                          reconstruction_scores)
from lopr.predictor import LoprPredictor
from lopr.preprocess import MODALITIES


def load_config(choice: str) -> LoprConfig:
    """A preset name, or a JSON file of LoprConfig fields (nested dicts); an optional
    ``"preset"`` key names the preset the file's fields override."""
    if choice in PRESETS:
        return PRESETS[choice]
    path, data = read_config_file(choice, PRESETS)
    base = PRESETS.get(data.pop("preset", "paper"))
    if base is None:
        raise TrainingError(f"{path}: unknown preset; known: {', '.join(PRESETS)}")
    return LoprConfig.from_dict(data, str(path), base=base)


def train(request: TrainRequest) -> Path:
    cfg = load_config(request.config)
    if not Path(request.store).exists():
        raise TrainingError(f"--store {request.store}: not found")
    _cap_cpu_threads(request)
    if request.stage == "autoencoder":
        return train_autoencoder(request, cfg)
    if request.stage == "predictor":
        return train_predictor(request, cfg)
    raise TrainingError("lopr has two stages: --stage autoencoder, then --stage predictor "
                        f"(got {request.stage!r})")


def _cap_cpu_threads(request: TrainRequest) -> None:
    """Two torch threads on CPU runs (a shared small machine: more threads contend with the
    data path); GPU runs keep torch's default."""
    on_cpu = request.accelerator == "cpu" or (request.accelerator == "auto"
                                              and not torch.cuda.is_available())
    if on_cpu:
        torch.set_num_threads(min(torch.get_num_threads(), 2))


# ============================================================================================
# Stage 1: autoencoders
# ============================================================================================

def train_autoencoder(request: TrainRequest, cfg: LoprConfig) -> Path:
    out = Path(request.out)
    store = OgmStore.open(request.store)
    t = cfg.autoencoder
    sizes = {m: getattr(cfg, m).input_size for m in MODALITIES}
    data = FrameData(store, "train", MODALITIES, sizes, seed=request.seed)
    heldout_split = "val" if store.scene_names("val") else "test"
    heldout = FrameData(store, heldout_split, ("ogm",), sizes, max_frames=t.val_frames)
    steps = request.max_steps or t.max_steps
    module = AutoencoderModule(cfg, data.modalities)
    module.heldout = heldout
    # two optimizer steps (G, D) per iteration: checkpoints on whole iterations
    trainer = lightning_trainer(request, out, max_steps=2 * steps,
                                checkpoint_every=max(2, 2 * min(500, steps)),
                                checkpoint_unit=2, log_every=10)
    started = time.time()
    trainer.fit(module, train_dataloaders=loader(data, t.batch_size, True, request.seed),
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
            frames = FrameData(store, split, ("ogm",), sizes, max_frames=t.val_frames)
            report["held_out"][split] = reconstruction_scores(vaes["ogm"], frames)
    (out / "reconstruction.json").write_text(json.dumps(report, indent=1))
    write_train_report(out, {
        "model": "lopr", "stage": "autoencoder", "config": request.config,
        "iterations": steps, "optimizer_steps": int(trainer.global_step),
        "optimizer_steps_this_attempt": int(trainer.global_step) - module.start_step,
        "wall_s": wall,
        "batch_size": t.batch_size, "modalities": module.modalities,
        "images_per_s_this_attempt": t.batch_size * len(module.modalities)
        * (trainer.global_step - module.start_step) / 2 / wall, "resumed": request.resume,
        "reconstruction_IS": {s: r["IS_mean"] for s, r in report["held_out"].items()},
        **clock_summary(trainer)})
    print(json.dumps(report["held_out"]))
    return out / AE_FILE


# ============================================================================================
# Stage 2: predictor
# ============================================================================================

def train_predictor(request: TrainRequest, cfg: LoprConfig) -> Path:
    out = Path(request.out)
    store = OgmStore.open(request.store)
    t = cfg.predictor_training
    ae_path = Path(cfg.autoencoder_checkpoint or out.parent / "lopr-autoencoder" / AE_FILE)
    vaes, ae_configs, ae_sha = load_autoencoders(ae_path)
    root = encode_store(store, vaes, ae_sha)
    train_names, val_names = store.scene_names("train"), store.scene_names("val")
    if not train_names:
        raise TrainingError(f"{store.path}: no train scenes")
    latents = load_latents(root, train_names)
    val_latents = load_latents(root, val_names) if val_names else {}
    have = [m for m in MODALITIES if m in vaes and all(m in v for v in latents.values())]
    variants = [("lopr", Lopr, ("ogm",))] if t.unconditioned else []
    if t.conditioned and set(have) >= {"camera", "map"}:
        variants.append(("lopr-all", LoprAll, ("ogm", "camera", "map")))
    if not variants:
        raise TrainingError(f"{store.path}: has no camera and map for lopr-all, and this "
                            "config trains no lopr (PredictorTraining.unconditioned is off)")
    steps = request.max_steps or (t.det_steps + t.low_steps + t.high_steps)
    extra = {"autoencoder": str(ae_path), "autoencoder_sha256": ae_sha,
             "latents": str(latents_path(store.path, ae_sha)), "steps": steps,
             "config": request.config}
    init_dir = None
    if cfg.predictor_init:
        init_dir = Path(cfg.predictor_init)
        init_dir = init_dir if init_dir.is_absolute() else out.parent / init_dir
        extra["initialised_from_folder"] = str(init_dir)
    # every variant's starting weights are read before the first trains (a missing one
    # fails now, not after an hour)
    inits = {name: _initial_weights(init_dir, name, ae_sha) if init_dir else None
             for name, _, _ in variants}
    windows = _last_past_frame_windows(cfg, store, vaes, latents, val_latents, have)
    written, summaries = [], {}
    for name, cls, inputs in variants:
        ckpts, summary = _train_variant(request, cfg, name, cls, inputs, steps, store, vaes,
                                        ae_configs, latents, val_latents, extra, inits[name],
                                        windows)
        written += ckpts
        summaries[name] = summary
    (out / "predictor_runs.json").write_text(json.dumps(
        {"checkpoints": [str(p) for p in written], "variants": summaries, **extra}, indent=1))
    return out / f"{variants[0][0]}.safetensors"


def _last_past_frame_windows(cfg: LoprConfig, store, vaes, latents, val_latents, have
                             ) -> dict | None:
    """For ``cfg.frame == "last_past"``: the train and val windows, encoded once for every
    variant ({"train", "val"}: LastPastFrameWindows or None); None for the paper's frame."""
    if cfg.frame != "last_past":
        return None
    t = cfg.predictor_training
    stats = latent_stats(latents, have)
    started = time.time()
    out = {"train": LastPastFrameWindows(store, vaes["ogm"], latents, t.past, t.future, have,
                                         stats, cfg.fill, stride=t.train_stride), "val": None}
    if val_latents:  # a fixed, evenly spread subset of about 256 windows keeps validation cheap
        count = len(LatentWindows(val_latents, t.past, t.future, have, stats))
        out["val"] = LastPastFrameWindows(store, vaes["ogm"], val_latents, t.past, t.future,
                                          have, stats, cfg.fill, stride=max(1, count // 256))
    print(f"last past frame: {len(out['train'])} train and "
          f"{len(out['val']) if out['val'] else 0} val windows encoded in "
          f"{time.time() - started:.0f} s", flush=True)
    return out


def _initial_weights(init_dir: Path, name: str, ae_sha: str) -> dict:
    """Predictor weights of forecaster checkpoint ``<init_dir>/<name>.safetensors``, which
    must have been trained on the latents of the same autoencoder (sha256 ``ae_sha``).

    :return: {"state_dict": predictor tensors, "path": ..., "sha256": ...}."""
    from ogmbench.models.registry import CheckpointError, load_checkpoint
    path = init_dir / f"{name}.safetensors"
    try:
        ckpt = load_checkpoint(path, model=name)
    except CheckpointError as err:
        raise TrainingError(f"predictor_init: {err}") from None
    if ckpt.extra.get("autoencoder_sha256") != ae_sha:
        raise TrainingError(f"predictor_init: {path} was trained on another autoencoder "
                            f"({str(ckpt.extra.get('autoencoder_sha256'))[:12]}, "
                            f"not {ae_sha[:12]})")
    state = {k[len("predictor."):]: v for k, v in ckpt.state_dict.items()
             if k.startswith("predictor.")}
    return {"state_dict": state, "path": str(path), "sha256": ckpt.sha256}


def _train_variant(request, cfg, name, cls, inputs, steps, store, vaes, ae_configs, latents,
                   val_latents, extra, init: dict | None = None, windows: dict | None = None
                   ) -> tuple[list[Path], dict]:
    """Train one predictor (``lopr`` or ``lopr-all``) in ``<out>/<name>/`` and write its
    forecaster checkpoints (``lopr`` also writes ``lopr-det``); ``init`` (from
    :func:`_initial_weights`): start from those weights instead of a fresh model."""
    out, t = Path(request.out), cfg.predictor_training
    run_dir = out / name
    shapes = latent_shapes({m: vaes[m].cfg for m in inputs})
    predictor = LoprPredictor(dataclasses.replace(cfg.predictor, inputs=inputs), shapes)
    stats = latent_stats(latents, inputs)
    for m, (shift, scale) in stats.items():
        getattr(predictor, f"shift_{m}").copy_(torch.from_numpy(shift))
        getattr(predictor, f"scale_{m}").copy_(torch.from_numpy(scale))
    if init is not None:
        # a zero-initialised z_tokens (z_to_tokens) may be new: the model starts as the init
        try:
            missing, unexpected = predictor.load_state_dict(init["state_dict"], strict=False)
        except RuntimeError as err:
            raise TrainingError(f"predictor_init: {init['path']} does not fit the "
                                f"{name} predictor of this config: "
                                f"{str(err).splitlines()[0]}") from None
        missing = [k for k in missing if not k.startswith("z_tokens.")]
        if missing or unexpected:
            raise TrainingError(f"predictor_init: {init['path']} does not fit the {name} "
                                f"predictor of this config (missing {missing[:3]}, "
                                f"unexpected {unexpected[:3]})")
        for m, (shift, scale) in stats.items():  # the data are normalised with `stats`
            if not (np.allclose(getattr(predictor, f"shift_{m}").numpy(), shift, atol=1e-4)
                    and np.allclose(getattr(predictor, f"scale_{m}").numpy(), scale,
                                    atol=1e-4)):
                raise TrainingError(f"predictor_init: {init['path']} normalises {m} latents "
                                    "otherwise than this store's train split (another store?)")
    if windows is not None:  # frame="last_past": encoded once, read with this variant's inputs
        data, val = (None if w is None else copy.copy(w) for w in (windows["train"], windows["val"]))
        for w in (data, val):
            if w is not None:
                w.modalities, w.stats = list(inputs), stats
        if t.decoded_weight > 0:   # the decoded-frame loss reads the true frames
            data = data.with_truth()
        probe = val_probe(val, store, t.val_windows) if val is not None else None
    else:
        data = LatentWindows(latents, t.past, t.future, inputs, stats)
        val = LatentWindows(val_latents, t.past, t.future, inputs, stats) if val_latents else None
        probe = val_probe(val, store, t.val_windows) if val is not None else None
        if val is not None:  # a fixed, evenly spread subset keeps validation cheap
            val.index = val.index[::max(1, len(val.index) // 256)]
    resume = request.resume and (run_dir / "checkpoints" / "last.ckpt").is_file()
    best = BestWeights(run_dir, fresh=not resume)
    module = PredictorModule(cfg, predictor, ogm_vae=vaes["ogm"], probe=probe, best=best)
    trainer = lightning_trainer(request, run_dir, max_steps=steps,
                                val_check_interval=min(t.val_every, steps) if val else None,
                                checkpoint_every=max(1, min(500, steps)),
                                gradient_clip_val=1.0)
    started = time.time()
    offer_start = init is not None and not resume and probe is not None
    if offer_start:
        module.offer_initial()   # the weights it starts from compete in the selection too
    if t.z_tokens_init_std > 0 and predictor.cfg.z_to_tokens and not resume:
        # after the offer: the init itself has z_tokens = 0
        predictor.init_z_tokens(t.z_tokens_init_std, torch.Generator().manual_seed(request.seed))
        if offer_start:  # and the stage's real start, with its random z projection
            module.offer_initial("predictor_init + random z_tokens")
    trainer.fit(module, train_dataloaders=loader(data, t.batch_size, True, request.seed),
                val_dataloaders=loader(val, 64, False) if val else None,
                ckpt_path=resume_path(request, run_dir) if resume else None)
    if val is not None:  # the final weights are candidates too
        trainer.validate(module, dataloaders=loader(val, 64, False), verbose=False)
    wall = time.time() - started
    if trainer.global_rank != 0:
        return [], {}
    final_state = {k: v.clone() for k, v in predictor.cpu().state_dict().items()}
    common = {**extra, "train_windows": len(data), "train_wall_s": wall}
    started_from = init and {"path": init["path"], "sha256": init["sha256"]}
    if started_from:
        common["initialised_from"] = started_from
    written, chosen = [], {}
    selections = [("stoch", out / f"{name}.safetensors", cls)]
    if name == "lopr":
        selections.insert(0, ("det", out / "lopr-det.safetensors", LoprDeterministic))
    for kind, path, model_cls in selections:
        predictor.load_state_dict(final_state)
        meta = best.load_into(kind, predictor)
        chosen[path.stem] = meta or {"step": int(trainer.global_step), "score": None,
                                     "note": "final weights (no val selection)"}
        write_forecaster(path, model_cls, predictor.eval(), vaes, ae_configs, store.grid,
                         {**common, "selected_on_val": chosen[path.stem],
                          "stage": "initial weights" if chosen[path.stem]["step"] == 0
                          else beta_schedule(chosen[path.stem]["step"] - 1, t)[0]},
                         cfg.forecaster_options(stochastic=model_cls.stochastic))
        written.append(path)
    summary = {"model": name, "stage": "predictor", "config": request.config,
               "steps": int(trainer.global_step),
               "steps_this_attempt": int(trainer.global_step) - module.start_step,
               "wall_s": wall, "batch_size": t.batch_size,
               "windows_per_s_this_attempt": t.batch_size * (trainer.global_step
                                                             - module.start_step) / wall,
               "resumed": resume, "selected": chosen,
               "initialised_from": started_from,
               "last_val": module.last_scores,
               "initial_val": module.initial_scores or None,
               **clock_summary(trainer)}
    write_train_report(run_dir, summary)
    return written, summary
