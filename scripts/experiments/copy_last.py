"""What LOPR in the last past frame starts from: the predictor that copies the last latent.

``python scripts/experiments/copy_last.py --store S --checkpoint C [--split val] [--stride 5]
[--sharpness 8] [--speed-scales 0.5,...,1.3] [--out results.json]``

Builds the ``frame="last_past"`` forecaster of the checkpoint's OGM autoencoder with a fresh
predictor, whose zero-initialised residual head makes every predicted latent the last past
frame's (``lopr.predictor``: a residual on frame t). Each forecast is then the decoded last
past frame, sharpened, moved into the future ego frames by constant-velocity extrapolation
with edge fill: the point where `cpu-mc` training starts, scored by the common evaluator
(``--speed-scales`` with more than one value: best of that many ego speeds). A trained
`cpu-mc` predictor has to beat this row to have learned anything.
"""
from __future__ import annotations

import json

import torch

from experiment_args import checkpoint_parser
from ogmbench.data.store import OgmStore
from ogmbench.evaluation.evaluate import EvalConfig, evaluate
from ogmbench.models.registry import load_forecaster
from lopr.forecaster import Lopr, LoprDeterministic


def copy_last_forecaster(checkpoint: str, grid, sharpness: float, speed_scales) -> torch.nn.Module:
    """The ``last_past`` forecaster of ``checkpoint``'s OGM autoencoder, fresh predictor."""
    source, ckpt = load_forecaster("lopr-det", checkpoint=checkpoint, grid=grid)
    cls = Lopr if len(speed_scales) > 1 else LoprDeterministic
    model = cls(grid=grid, ogm_autoencoder=ckpt.config["ogm_autoencoder"],
                predictor=ckpt.config["predictor"], sharpness=sharpness, frame="last_past",
                fill="edge", ego_motion="cv", speed_scales=tuple(speed_scales))
    model.autoencoders["ogm"].load_state_dict(source.autoencoders["ogm"].state_dict())
    # the latent normalisation of the source; the head stays zero (copy the last latent)
    for name, buf in source.predictor.named_buffers():
        if name.startswith(("shift_", "scale_")):
            getattr(model.predictor, name).copy_(buf)
    return model.eval()


def main(argv=None) -> None:
    ap = checkpoint_parser(__doc__.splitlines()[0], stride=5)
    ap.add_argument("--sharpness", type=float, default=8.0)
    ap.add_argument("--speed-scales", default="1.0")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    store = OgmStore.open(args.store)
    scales = [float(v) for v in args.speed_scales.split(",")]
    model = copy_last_forecaster(args.checkpoint, store.grid, args.sharpness, scales)
    label = f"copy-last (sharpness {args.sharpness:g}, {len(scales)} speeds)"
    res = evaluate(model, store, EvalConfig(split=args.split, stride=args.stride,
                                            samples=len(scales), label=label),
                   out=args.out, progress=False)
    best = res.metrics.best_of_k
    print(json.dumps({"label": label, **{k: round(v.mean, 3) for k, v in best.IS.items()},
                      "Acc": round(best.Acc.mean, 3), "windows": res.windows.count}))


if __name__ == "__main__":
    main()
