"""Free-running against teacher-forced predictor training on one small simulated store.

``python scripts/experiments/free_running_vs_teacher_forced.py --work DIR`` simulates a store
(``ogmbench simulate`` + ``ogmbench build-grids``: 5 scenes of 10 s, seed 0, 64 x 64 grid; the
sim's hash split gives 4 train scenes and 1 val scene), trains one small OGM autoencoder
briefly, then two predictors from it with the same steps, batch, schedule and seed, which
differ only in what is fed back during training:

- ``free-running``: the model's own predictions (``teacher_forcing = 0``, the authors' way);
- ``teacher-forced``: the ground-truth frames (``teacher_forcing = 1`` for the whole run).

Both are scored on the val split by the 15-frame latent rollout MSE (normalised latents, one
prior sample of z_stoch, the training loop's own validation) and by decoded IS_5->15 through
the common evaluator (``lopr-det``: z = 0; ``lopr``: one prior sample; val windows at
stride 2), on the final weights
(no checkpoint selection, so that val is not also the selection set). Writes
``DIR/comparison.json`` and prints a Markdown table. Sized to run in a few minutes on 2 cores.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

# pinned (not inherited from the cpu preset, which has changed since) so that the figures in
# docs/lopr.md stay reproducible
AE = {"base_channels": 8, "channel_mults": [1, 2, 4, 8, 8], "blocks": 1, "latent_size": 4, "patch": 1,
      "full_res_blocks": False, "attn_resolutions": [], "mid_attention": False,
      "disc_channels": 8, "disc_layers": 3, "disc_scales": 1}


def _config(ae_steps: int, steps: int, teacher_forced: bool) -> dict:
    det = int(steps * 0.6)
    return {
        "preset": "cpu", "ogm": AE,
        "predictor": {"d_embed": 256, "n_enc": 2, "n_dec": 1, "n_heads": 2, "d_ff": 128,
                      "dropout": 0.01, "z_stoch": 64, "quadrants": 2},
        "autoencoder": {"batch_size": 8, "max_steps": ae_steps, "adv_start": ae_steps // 2,
                        "val_every": ae_steps, "val_frames": 64},
        "predictor_training": {
            "batch_size": 16, "det_steps": det, "low_steps": (steps - det) // 2,
            "high_steps": steps - det - (steps - det) // 2, "ramp_steps": (steps - det) // 4,
            "teacher_forcing": 1.0 if teacher_forced else 0.0,
            "teacher_forcing_steps": 10**9 if teacher_forced else 0,
            "val_every": steps, "val_windows": 0, "conditioned": False},
    }


def _run(cmd: list[str]) -> None:
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True, help="folder for the store, runs and results")
    ap.add_argument("--ae-steps", type=int, default=60)
    ap.add_argument("--steps", type=int, default=150, help="predictor steps of each run")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from lopr.train import train
    from ogmbench.evaluation.evaluate import EvalConfig, evaluate_model
    from ogmbench.evaluation.leaderboard import leaderboard_rows
    from ogmbench.models.train_report import read_lightning_logs
    from ogmbench.models.training import TrainRequest

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    store, walls = work / "store.zarr", {}
    started = time.time()
    if not store.exists():
        _run(["ogmbench", "simulate", "--out", str(work / "raw"), "--scenes", "5", "--seconds",
              "10", "--seed", "0", "--workers", "2", "--camera-size", "160x90", "--no-progress"])
        _run(["ogmbench", "build-grids", "--dataset", "nuscenes", "--dataroot",
              str(work / "raw"), "--version", "v1.0-mini", "--out", str(store),
              "--grid-size", "64", "--resolution", "0.6666667", "--cameras", "none",
              "--map-layers", "none", "--workers", "2", "--no-progress"])
    walls["data_s"] = time.time() - started

    def request(out: Path, stage: str, config: Path) -> TrainRequest:
        return TrainRequest(model="lopr", store=str(store), out=str(out), config=str(config),
                            stage=stage, seed=args.seed, progress=False, accelerator="cpu")

    ae_cfg = work / "ae.json"
    ae_cfg.write_text(json.dumps(_config(args.ae_steps, args.steps, False)))
    t0 = time.time()
    train(request(work / "lopr-autoencoder", "autoencoder", ae_cfg))
    walls["autoencoder_s"] = time.time() - t0

    results = {}
    for label, forced in (("free-running", False), ("teacher-forced", True)):
        cfg = work / f"{label}.json"
        cfg.write_text(json.dumps({**_config(args.ae_steps, args.steps, forced),
                                   "autoencoder_checkpoint": str(
                                       work / "lopr-autoencoder" / "autoencoder.safetensors")}))
        out = work / label
        t0 = time.time()
        train(request(out, "predictor", cfg))
        walls[f"{label}_train_s"] = time.time() - t0
        logs = read_lightning_logs(out / "lopr")
        last = max(s for s, r in logs.items() if "val/rollout_mse_prior" in r)
        row = {"val_rollout_mse_prior_z": logs[last]["val/rollout_mse_prior"],
               "val_teacher_forced_mse": logs[last]["val/teacher_mse"], "step": last}
        for name in ("lopr-det", "lopr"):
            res = work / "results" / f"{label}-{name}.json"
            evaluate_model(name, store, EvalConfig(split="val", future=15, is_horizons=(15,),
                                                   acc_frame=15, samples=1, stride=2,
                                                   seed=args.seed),
                           checkpoint=out / f"{name}.safetensors", out=res, progress=False)
            board = leaderboard_rows([res])[0]
            row[f"{name}_IS_5->15"] = board["IS_5->15"]
            row[f"{name}_IS_5->15_se"] = board["IS_5->15_se"]
            row["val_windows"] = board["windows"]
        results[label] = row
    walls["total_s"] = time.time() - started
    summary = {"command": "python scripts/experiments/free_running_vs_teacher_forced.py "
                          f"--work {work} --ae-steps {args.ae_steps} --steps {args.steps} "
                          f"--seed {args.seed}",
               "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
               "wall": walls, "results": results}
    (work / "comparison.json").write_text(json.dumps(summary, indent=1))
    print("| training | val rollout MSE (15 frames, prior z) | teacher-forced MSE | "
          "IS_5->15 lopr-det (z = 0) | IS_5->15 lopr (1 prior sample) |")
    print("|---|---|---|---|---|")
    for label, r in results.items():
        print(f"| {label} | {r['val_rollout_mse_prior_z']:.4f} | {r['val_teacher_forced_mse']:.4f}"
              f" | {r['lopr-det_IS_5->15']:.2f} ± {r['lopr-det_IS_5->15_se']:.2f}"
              f" | {r['lopr_IS_5->15']:.2f} ± {r['lopr_IS_5->15_se']:.2f} |")
    print(json.dumps({"wall": walls, "load": summary["load_average_1_5_15"]}))
    return summary


if __name__ == "__main__":
    main()
