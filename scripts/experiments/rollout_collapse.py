"""How a LOPR rollout leaves the latent distribution: per predicted frame, the latent MSE,
the spread of the predicted latent, and how alike its quadrant tokens become.

``python scripts/experiments/rollout_collapse.py --store S --checkpoint C [--model lopr-det]
[--split val] [--stride 20] [--windows 48] [--horizon 30] [--context-frames N]``

Encodes ``--windows`` windows of 5 + ``horizon`` OGM frames of ``--split`` with the
checkpoint's own autoencoder (posterior means, normalised as the predictor sees them), rolls
out ``horizon`` frames from the first 5 with z = 0, and prints one JSON line per frame: the
MSE against the encoded truth, the std over a frame's latent values (predicted, true), and the
mean pairwise cosine similarity of a frame's Q quadrant tokens (predicted, true). Tokens that
collapse onto one vector decode into a lattice of one repeated patch (docs/lopr.md).
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import torch
import torch.nn.functional as F

from experiment_args import checkpoint_parser
from ogmbench.models.registry import load_forecaster
from ogmbench.models.windows import WindowConfig, WindowDataset
from lopr.predictor import split_tokens


def token_similarity(z: torch.Tensor, k: int) -> torch.Tensor:
    """(B, T, c, h, w) -> (T,): mean over windows of the mean pairwise cosine similarity of a
    frame's k*k quadrant tokens (the diagonal left out)."""
    t = F.normalize(split_tokens(z, k), dim=-1)                         # (B, T, Q, D)
    q = t.shape[2]
    sim = t @ t.transpose(-1, -2)                                        # (B, T, Q, Q)
    return ((sim.sum((-1, -2)) - q) / (q * (q - 1))).mean(0)


@torch.no_grad()
def collapse_curve(store: str, checkpoint: str, model: str = "lopr-det", split: str = "val",
                   stride: int = 20, windows: int = 48, horizon: int = 30, past: int = 5,
                   context_frames: int | None = None) -> list:
    forecaster, _ = load_forecaster(model, checkpoint=checkpoint)
    forecaster.eval()
    forecaster.predictor.cfg = dataclasses.replace(forecaster.predictor.cfg,
                                                   context_frames=context_frames)
    data = WindowDataset(store, split, WindowConfig(past=past, future=horizon, stride=stride))
    idx = list(range(min(windows, len(data))))
    batch = data[idx]
    frames = torch.from_numpy(np.concatenate([batch["past"]["ogm"], batch["future"]["ogm"]], 1))
    latents = forecaster.encode_past({"ogm": frames})["ogm"]           # (B, P+F, c, h, w)
    predictor = forecaster.predictor
    z = torch.zeros(len(idx), predictor.cfg.z_stoch)
    roll = predictor.rollout({"ogm": latents[:, :past]}, horizon, z)
    truth = latents[:, past:]
    k = predictor.cfg.quadrants
    mse = ((roll - truth) ** 2).flatten(2).mean(2).mean(0)
    sim_pred, sim_true = token_similarity(roll, k), token_similarity(truth, k)
    std_pred, std_true = roll.flatten(2).std(2).mean(0), truth.flatten(2).std(2).mean(0)
    return [{"frame": f + 1, "mse": round(float(mse[f]), 4),
             "std_pred": round(float(std_pred[f]), 4), "std_true": round(float(std_true[f]), 4),
             "token_cos_pred": round(float(sim_pred[f]), 4),
             "token_cos_true": round(float(sim_true[f]), 4), "windows": len(idx)}
            for f in range(horizon)]


def main(argv: list[str] | None = None) -> None:
    ap = checkpoint_parser(__doc__.splitlines()[0], stride=20)
    ap.add_argument("--windows", type=int, default=48)
    ap.add_argument("--horizon", type=int, default=30)
    ap.add_argument("--context-frames", type=int, default=None,
                    help="slide the decoder's window at this many frames (default: whole sequence)")
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    for row in collapse_curve(args.store, args.checkpoint, args.model, args.split, args.stride,
                              args.windows, args.horizon, context_frames=args.context_frames):
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
