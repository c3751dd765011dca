"""How much of the 3 s score is the ego's own motion, and the cells that come into view.

Scores the last past OGM moved into each future ego frame by three ego motions, each with both
fills of the cells that enter the grid (``baselines.cv_warp.FILLS``: 0.5, or the nearest edge
cell), on one split of a store, with the common evaluator:

- no motion (``last-frame``);
- motion extrapolated from the past poses (``cv-warp``, its ``damped`` default and ``cv``);
- the **true** future poses, read from the store (``TruePoseWarp``). That is an oracle: it reads
  the future, which no forecaster may do, so it is never registered as a model. It bounds what
  knowing the ego's motion alone is worth.

``python scripts/experiments/ego_motion_bounds.py --store S.zarr --split val --out DIR``
writes one results JSON per row and ``DIR/leaderboard.{csv,md}`` (docs/results.md, "Reference:
the last frame moved by the ego's motion").
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from ogmbench.data.store import OgmStore
from ogmbench.evaluation.evaluate import EvalConfig, evaluate
from ogmbench.evaluation.leaderboard import write_leaderboard
from ogmbench.models.registry import create_forecaster
from ogmbench.models.windows import poses_in_last_frame
from baselines.cv_warp import FILLS, CvWarp, warp_into_frames


class TruePoseWarp:
    """The last past OGM warped by the true future ego poses of its window (an oracle).

    A window is found by the timestamp of its last past frame; its future frames are the next
    ``horizon`` frames of that scene, as ``WindowDataset`` cuts them (consecutive frames).

    :param store: The store the evaluator reads, with its ``ego_pose`` <np.float64: T, 4, 4>.
    :param fill: One of ``FILLS``.
    """

    name = "true-pose-warp"
    stochastic = False
    inputs = ("ogm",)

    def __init__(self, store: OgmStore, fill: str = "unknown"):
        self.store, self.fill = store, fill
        self._frame_of = {}  # last past timestamp -> (scene, frame index)
        for scene in store.scene_names():
            stamps = np.asarray(store.scene(scene).timestamp_us[:]).tolist()
            self._frame_of.update({t: (scene, i) for i, t in enumerate(stamps)})

    def last_from_future(self, last_past_us: int, horizon: int) -> np.ndarray:
        """<np.float64: horizon, 3>: the true future poses (x, y, yaw) in the last past frame."""
        scene, i = self._frame_of[int(last_past_us)]
        global_from_ego = np.asarray(self.store.scene(scene).ego_pose[i:i + horizon + 1])
        if len(global_from_ego) != horizon + 1:
            raise ValueError(f"{scene}: fewer than {horizon} frames after frame {i}")
        # poses_in_last_frame expresses every pose in the frame of the sequence's last one
        ordered = np.concatenate([global_from_ego[1:], global_from_ego[:1]])
        return poses_in_last_frame(ordered)[:-1].astype(np.float64)

    def predict(self, batch: dict[str, torch.Tensor], horizon: int,
                num_samples: int = 1) -> torch.Tensor:
        """:return: <torch.float32: B, 1, horizon, H, W>."""
        last = batch["ogm"][:, -1].numpy().astype(np.float32, copy=False)
        out = np.empty((len(last), 1, horizon, *last.shape[1:]), np.float32)
        for b, stamp in enumerate(batch["timestamp_us"][:, -1].tolist()):
            warp_into_frames(last[b], self.last_from_future(stamp, horizon), self.store.grid,
                             out[b, 0], self.fill)
        return torch.from_numpy(out)


def rows(store: OgmStore) -> list[tuple[str, object]]:
    """(label, model) of every row, in table order."""
    out = [("last-frame", create_forecaster("last-frame"))]
    for motion in ("damped", "cv"):
        out += [(f"cv-warp ({motion}, {fill} fill)", CvWarp(store.grid, motion=motion, fill=fill))
                for fill in FILLS]
    out += [(f"true-pose warp (oracle, {fill} fill)", TruePoseWarp(store, fill)) for fill in FILLS]
    return out


def run(store_path: str | Path, split: str, out: str | Path, stride: int = 5) -> Path:
    """Evaluate every row on ``split``; return the leaderboard CSV."""
    store = OgmStore.open(store_path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for label, model in rows(store):
        path = out / (label.replace(" ", "_").replace("(", "").replace(")", "").replace(",", "")
                      + ".json")
        res = evaluate(model, store, EvalConfig(split=split, stride=stride, label=label),
                       out=path, progress=False)
        best = res.metrics.best_of_k
        print(f"{label:40s} IS_5->15 {best.IS['IS_5->15'].mean:6.2f}  "
              f"IS_5->30 {best.IS['IS_5->30'].mean:6.2f}  Acc {best.Acc.mean:.3f}", flush=True)
        paths.append(path)
    csv, _ = write_leaderboard(paths, out / "leaderboard.csv")
    return csv


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--store", required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--out", required=True)
    parser.add_argument("--stride", type=int, default=5)
    args = parser.parse_args(argv)
    print(run(args.store, args.split, args.out, args.stride))


if __name__ == "__main__":
    main()
