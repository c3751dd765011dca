"""The data behind the agent-metric thresholds (``docs/evaluation.md``, "Agent metrics").

``python scripts/agent_thresholds.py STORE [--margin-cells 0 0.5 1]`` prints, for every
moving box (speed > 0.5 m/s) in the grid of every frame of a built store with boxes:

- how many boxes hold at least one truth-occupied cell, and how many hold >= 5 lidar points;
- the percentiles of the truth-occupied cells per visible moving box;
- for a forecast that is perfect except that the agent lags 1, 2, 3, 5 or 10 frames behind (the
  truth's occupied cells inside the box moved back by the agent's own velocity x the lag, so ego
  motion plays no part), the share of the truth's occupied cells that stay inside the box, and
  the fraction of agents "kept" at keep shares 0.25 / 0.5 / 0.75 / 1.0;

each for boxes grown by the given margins (in cells).
"""
from __future__ import annotations

import argparse

import numpy as np

from ogmbench.data.agent_boxes import box_cells, speed_group
from ogmbench.data.store import OgmStore, uint8_to_probability

LAGS = (1, 2, 3, 5, 10)
SHARES = (0.25, 0.5, 0.75, 1.0)


def threshold_table(store: OgmStore, margin_cells: float, occupied: float = 0.85) -> dict:
    """The numbers above for one margin (see the module docstring)."""
    grid = store.grid
    n_occ, pts, fast = [], [], 0
    ratios = {lag: [] for lag in LAGS}
    for name in store.scene_names():
        scene = store.scene(name)
        boxes = scene.boxes()
        if boxes is None:
            continue
        occ = uint8_to_probability(np.asarray(scene.ogm[:])) >= occupied
        flat = occ.reshape(len(occ), -1)
        for t in range(scene.num_frames):
            rows = boxes.frame(t)
            for row, n_points in zip(boxes.boxes[rows], boxes.points[rows]):
                group = speed_group(np.array([np.hypot(row[7], row[8])]))[0]
                if group < 1:
                    continue
                cells = box_cells(row, grid, margin_cells * grid.resolution)
                if cells.size == 0:
                    continue
                fast += group == 2
                truth = int(flat[t, cells].sum())
                n_occ.append(truth)
                pts.append(int(n_points))
                if truth:
                    occupied_cells = cells[flat[t, cells]]
                    xy = grid.ego_from_cells(occupied_cells // grid.width,
                                             occupied_cells % grid.width)
                    for lag in LAGS:
                        moved = xy - np.asarray(row[7:9], np.float64)[:, None] * 0.1 * lag
                        r, c, ok = grid.cells_from_ego(moved)
                        inside = np.isin(r[ok] * grid.width + c[ok], cells)
                        ratios[lag].append(inside.sum() / truth)
    n_occ, pts = np.asarray(n_occ), np.asarray(pts)
    return {"moving_boxes": int(n_occ.size), "fast": int(fast),
            "with_occupied_cell": float(np.mean(n_occ >= 1)) if n_occ.size else None,
            "with_5_points": float(np.mean(pts >= 5)) if pts.size else None,
            "points_but_no_occupied_cell": float(np.mean((pts >= 5) & (n_occ == 0)))
            if pts.size else None,
            "occupied_cells_p5_p25_p50_p75_p95":
                np.percentile(n_occ[n_occ >= 1], [5, 25, 50, 75, 95]).tolist()
                if (n_occ >= 1).any() else None,
            "kept_by_lag": {lag: [float(np.mean(np.asarray(r) >= s)) for s in SHARES]
                            for lag, r in ratios.items() if r}}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("store")
    parser.add_argument("--margin-cells", type=float, nargs="+", default=[0.0, 0.5, 1.0])
    args = parser.parse_args(argv)
    store = OgmStore.open(args.store)
    for margin in args.margin_cells:
        table = threshold_table(store, margin)
        print(f"box margin {margin:g} cells: {table['moving_boxes']} moving boxes "
              f"({table['fast']} fast); >= 1 occupied cell {table['with_occupied_cell']:.3f}, "
              f">= 5 points {table['with_5_points']:.3f}, >= 5 points but no occupied cell "
              f"{table['points_but_no_occupied_cell']:.3f}; occupied cells per visible box "
              f"p5/25/50/75/95 {table['occupied_cells_p5_p25_p50_p75_p95']}")
        for lag, kept in table["kept_by_lag"].items():
            print(f"  agent {lag:2d} frame(s) late: kept at share "
                  + " / ".join(f"{s:g}: {k:.3f}" for s, k in zip(SHARES, kept)))


if __name__ == "__main__":
    main()
