"""Rollouts past the trained context: attend over the whole sequence, or slide the window.

``python scripts/experiments/context_window.py --store S --checkpoint C [--model lopr-det]
[--split val] [--stride 5] [--windows 19] --out DIR``

LOPR's predictor is trained on P + F - 1 = 19 input frames (5 past, 15 future) but the
benchmark rolls out 30. Beyond frame 19 an unlimited rollout attends at positions training
never produced; a sliding one (``PredictorConfig.context_frames``) predicts each later frame
from the last frames at the trained positions. This scores one checkpoint both ways through the
common evaluator on the same windows (the ``val`` split by default: a choice of inference
setting is made on val, never on test) and prints IS per horizon and Acc for each, writing
``DIR/context_<setting>.json`` (results) and ``DIR/context_window.json`` (the comparison).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from experiment_args import checkpoint_parser
from ogmbench.data.store import OgmStore
from ogmbench.evaluation.evaluate import EvalConfig, evaluate
from ogmbench.models.registry import load_forecaster


def compare(store: str, checkpoint: str, out: str | Path, *, model: str = "lopr-det",
            split: str = "val", stride: int = 5, samples: int = 10,
            windows=(None, 19), progress: bool = False) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store_obj = OgmStore.open(store)
    forecaster, ckpt = load_forecaster(model, grid=store_obj.grid, checkpoint=checkpoint)
    config = EvalConfig(split=split, stride=stride, samples=samples)
    rows = {}
    for window in windows:
        forecaster.predictor.cfg = dataclasses.replace(forecaster.predictor.cfg,
                                                       context_frames=window)
        name = "unlimited" if window is None else f"{window}_frames"
        results = evaluate(forecaster, store_obj, config, out=out / f"context_{name}.json",
                           checkpoint=ckpt, model_config={"context_frames": window},
                           progress=progress, command=["python", "-m", __name__])
        best = results.metrics.best_of_k
        rows[name] = {key: round(stat.mean, 3) for key, stat in best.IS.items()}
        rows[name]["Acc"] = round(best.Acc.mean, 4)
    summary = {"model": model, "checkpoint": str(checkpoint), "split": split,
               "stride": stride, "samples": samples, "scores": rows}
    (out / "context_window.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(argv=None) -> None:
    ap = checkpoint_parser(__doc__.splitlines()[0], stride=5)
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--windows", type=int, nargs="*", default=[19],
                    help="sliding context lengths compared with the unlimited rollout")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    summary = compare(args.store, args.checkpoint, args.out, model=args.model, split=args.split,
                      stride=args.stride, samples=args.samples,
                      windows=(None, *args.windows))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
