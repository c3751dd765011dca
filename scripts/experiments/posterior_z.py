"""How much LOPR's stochastic latent z_stoch can carry: decoded IS of rollouts with z = 0, with
prior draws, and with the posterior's mean (which sees the true future: an oracle, for scale).

``python scripts/experiments/posterior_z.py --store S --checkpoint C [--model lopr] [--split val]
[--stride 5] [--windows 64] [--samples 10] [--horizon 30]``

Encodes the first ``--windows`` windows of 5 + ``horizon`` OGM frames of ``--split`` with the
checkpoint's autoencoder, rolls out ``horizon`` frames from the first 5 under each z, decodes them with the
checkpoint's own decoder and calibration (its protocol's sharpness), in the frame the windows
are stored in (an ego-frame checkpoint's own), and prints one JSON line per z: IS_5->15 and IS_5->H
(mean over windows of the mean per-frame IS, as the evaluator's) and the latent rollout MSE
(for best-of-K: the mean over the K draws).
``prior_best_of_K`` keeps, per window, the draw with the lowest mean IS, as best-of-K does.
If the posterior's z scores far better than z = 0, the decoder uses z and the prior is what
fails to find it; if not, z carries nothing the rollout uses.
"""
from __future__ import annotations

import json
import sys

import numpy as np
import torch

from experiment_args import checkpoint_parser
from ogmbench.data.store import OgmStore
from ogmbench.errors import OgmbenchError
from ogmbench.evaluation import metrics
from ogmbench.evaluation.evaluate import best_of_k
from ogmbench.models.frames import protocol_of, sharpen, sharpness_schedule
from ogmbench.models.registry import load_forecaster
from ogmbench.models.windows import WindowConfig, WindowDataset


def _scores(forecaster, protocol, latents_past, truth_latents, truth_frames, z
            ) -> tuple[np.ndarray, float]:
    """Per-window, per-frame IS <np.float64: B, F> and latent MSE of one rollout under z."""
    roll = forecaster.predictor.rollout({"ogm": latents_past}, truth_latents.shape[1], z)
    probs = forecaster.decode_ogm(roll, truth_frames.shape[-2:])
    probs = sharpen(probs, sharpness_schedule(protocol.sharpness, protocol.sharpness_end,
                                              protocol.sharpness_frames, probs.shape[1]))
    probs = probs.numpy().astype(np.float32)
    b, f, h, w = probs.shape
    is_frames = np.asarray(metrics.image_similarity(
        probs.reshape(b * f, h, w), truth_frames.reshape(b * f, h, w)), dtype=np.float64)
    return is_frames.reshape(b, f), float(((roll - truth_latents) ** 2).mean())


@torch.no_grad()
def z_scores(store: str, checkpoint: str, model: str = "lopr", split: str = "val",
             stride: int = 5, windows: int = 64, samples: int = 10, horizon: int = 30,
             past: int = 5, seed: int = 0) -> list[dict]:
    """One row per z: ``zero``, ``prior_first`` (one draw), ``prior_best_of_K``,
    ``posterior_mean``; each with ``IS_5->15``, ``IS_5->H``, ``latent_mse``, ``windows``."""
    framed, _ = load_forecaster(model, checkpoint=checkpoint, grid=OgmStore.open(store).grid)
    protocol = protocol_of(framed)
    forecaster = getattr(framed, "model", framed).eval()   # LOPR itself, without its frame path
    if tuple(forecaster.inputs) != ("ogm",):
        raise OgmbenchError(f"{model} reads {forecaster.inputs}; use an OGM-only model")
    data = WindowDataset(store, split, WindowConfig(past=past, future=horizon, stride=stride))
    idx = list(range(min(windows, len(data))))
    batch = data[idx]
    truth = np.ascontiguousarray(batch["future"]["ogm"], dtype=np.float32)   # (B, F, H, W)
    frames = torch.from_numpy(np.concatenate([batch["past"]["ogm"], batch["future"]["ogm"]], 1))
    latents = forecaster.encode_past({"ogm": frames})["ogm"]                 # (B, P+F, c, h, w)
    lat_past, lat_future = latents[:, :past], latents[:, past:]
    n, z_dim = len(idx), forecaster.predictor.cfg.z_stoch
    rows = {}
    rows["zero"] = _scores(forecaster, protocol, lat_past, lat_future, truth, torch.zeros(n, z_dim))
    g = torch.Generator().manual_seed(seed)
    draws = [_scores(forecaster, protocol, lat_past, lat_future, truth, torch.randn(n, z_dim, generator=g))
             for _ in range(samples)]
    rows["prior_first"] = draws[0]
    per_draw = np.stack([d[0] for d in draws], axis=1)                         # (B, K, F)
    best = best_of_k(per_draw)                                                # (B,)
    rows[f"prior_best_of_{samples}"] = (per_draw[np.arange(n), best],
                                        float(np.mean([d[1] for d in draws])))
    mean, _ = forecaster.predictor.posterior_params(latents)
    rows["posterior_mean"] = _scores(forecaster, protocol, lat_past, lat_future, truth, mean)
    short = min(15, horizon)
    return [{"z": name, f"IS_{past}->{short}": round(float(is_f[:, :short].mean()), 3),
             f"IS_{past}->{horizon}": round(float(is_f.mean()), 3),
             "latent_mse": round(mse, 4), "windows": n}
            for name, (is_f, mse) in rows.items()]


def main(argv: list[str] | None = None) -> None:
    ap = checkpoint_parser(__doc__.splitlines()[0], stride=5)
    ap.set_defaults(model="lopr")
    ap.add_argument("--windows", type=int, default=64)
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--horizon", type=int, default=30)
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    try:
        rows = z_scores(args.store, args.checkpoint, args.model, args.split, args.stride,
                        args.windows, args.samples, args.horizon)
    except OgmbenchError as err:
        sys.exit(f"posterior_z: {err}")
    for row in rows:
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
