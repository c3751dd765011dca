"""Ground segmentation quality against nuScenes-lidarseg labels (``ogmbench bench ground``).

Works on any dataroot with lidarseg (the simulator writes labels for every lidar file; real
nuScenes-lidarseg labels key frames). Points go through the same selection as the build
pipeline (finite, beyond ``min_range``, off the ego body); ``noise`` and ``vehicle.ego`` points
are left out; ``flat.*`` classes are ground. Reported: precision and recall of NON-ground points
(the ones that become occupied cells), the ground-point recall, and the per-class miss counts.
"""
from __future__ import annotations

import os
import time
from collections import Counter

import numpy as np

from ogmbench.grid import transform_matrix
from ogmbench.ground import segment_ground
from ogmbench.occupancy import OccupancyParams, select_returns
from ogmbench.sources.nuscenes import load_nuscenes, read_lidar_points

GROUND_PREFIX = "flat."
IGNORED = ("noise", "vehicle.ego")


def bench_ground(dataroot: str, version: str, max_sweeps: int = 400,
                 params: OccupancyParams = OccupancyParams()) -> dict:
    """Confusion of :func:`segment_ground` against lidarseg labels over up to ``max_sweeps``."""
    from dataclasses import replace

    nusc = load_nuscenes(dataroot, version)
    if not getattr(nusc, "lidarseg", None):
        raise ValueError(f"{dataroot}: version {version} has no lidarseg labels")
    names = {c["index"]: c["name"] for c in nusc.category if "index" in c}
    tp = fp = fn = tn = 0
    missed_obstacles: Counter = Counter()
    sweeps = 0
    seconds = 0.0
    for record in nusc.lidarseg[:max_sweeps]:
        sd = nusc.get("sample_data", record["sample_data_token"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ego_from_sensor = transform_matrix(cs["translation"], cs["rotation"])
        points = read_lidar_points(os.path.join(nusc.dataroot, sd["filename"]))
        labels = np.fromfile(os.path.join(nusc.dataroot, record["filename"]), dtype=np.uint8)
        if labels.size != points.shape[1]:
            raise ValueError(f"{record['filename']}: {labels.size} labels for {points.shape[1]} points")
        body = np.asarray(params.ego_body or (0, 0, 0, 0), dtype=np.float64)
        sensor, _, keep, _, _, _ = select_returns(points, ego_from_sensor, params.min_range, body,
                                                  params.ego_body is not None)
        lab = labels[keep]
        valid = np.array([names.get(int(v), "noise") not in IGNORED for v in lab])
        truth_ground = np.array([names.get(int(v), "").startswith(GROUND_PREFIX) for v in lab])
        start = time.perf_counter()
        found_ground = segment_ground(
            sensor, replace(params.ground, origin_height=float(ego_from_sensor[2, 3])))
        seconds += time.perf_counter() - start
        t, f = ~truth_ground[valid], ~found_ground[valid]
        tp += int(np.count_nonzero(t & f))
        fp += int(np.count_nonzero(~t & f))
        fn += int(np.count_nonzero(t & ~f))
        tn += int(np.count_nonzero(~t & ~f))
        for v in lab[valid][t & ~f]:
            missed_obstacles[names.get(int(v), "?")] += 1
        sweeps += 1
    return {
        "sweeps": sweeps,
        "points": tp + fp + fn + tn,
        "nonground_precision": tp / max(tp + fp, 1),
        "nonground_recall": tp / max(tp + fn, 1),
        "ground_recall": tn / max(tn + fp, 1),
        "ms_per_sweep": 1e3 * seconds / max(sweeps, 1),
        "missed_obstacle_points_by_class": dict(missed_obstacles.most_common(8)),
    }
