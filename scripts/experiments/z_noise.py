"""The control of `cpu-mc-bom`: its starting point, with no step of training.

``python scripts/experiments/z_noise.py --checkpoint C --out C2 [--model lopr-all] [--std 0.2]
[--seed 0]`` writes ``C2``: checkpoint ``C`` with z added to every decoder token
(``z_to_tokens``) through the random projection a `cpu-mc-bom` run starts from
(``LoprPredictor.init_z_tokens`` seeded as ``ogmbench train --seed``), every other weight
unchanged. Calibrated and scored like any checkpoint (``ogmbench calibrate``), it says how
much of what `cpu-mc-bom` gains on val is the variety of random z alone, before the best-of-many
loss trained anything.
"""
from __future__ import annotations

import argparse

import torch

from ogmbench.models.registry import load_checkpoint, load_forecaster, save_checkpoint


def z_noise_checkpoint(name: str, checkpoint: str, out: str, std: float, seed: int) -> str:
    """Write the control checkpoint (see the module docstring); :return: its sha256."""
    ckpt = load_checkpoint(checkpoint, model=name)
    predictor = {**ckpt.config["predictor"], "z_to_tokens": True}
    model, _ = load_forecaster(name, grid=ckpt.grid, **{**ckpt.config, "predictor": predictor})
    missing, unexpected = model.load_state_dict(ckpt.state_dict, strict=False)
    if unexpected or any(not k.startswith("predictor.z_tokens.") for k in missing):
        raise SystemExit(f"{checkpoint}: does not fit {name} with z_to_tokens "
                         f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    model.predictor.init_z_tokens(std, torch.Generator().manual_seed(seed))
    return save_checkpoint(out, model, ckpt.grid, config={**ckpt.config, "predictor": predictor},
                           extra={**ckpt.extra, "z_noise_control": {
                               "from": str(checkpoint), "sha256": ckpt.sha256, "std": std,
                               "seed": seed}})


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--model", default="lopr-all")
    ap.add_argument("--std", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    sha = z_noise_checkpoint(args.model, args.checkpoint, args.out, args.std, args.seed)
    print(f"wrote {args.out} ({sha[:12]})")


if __name__ == "__main__":
    main()
