"""Ground segmentation quality against nuScenes-lidarseg labels (``ogmbench bench ground``).

Works on any dataroot with lidarseg (the simulator writes labels for every lidar file; real
nuScenes-lidarseg labels key frames). Points go through the same selection as the build
pipeline (finite, beyond ``min_range``, off the ego body); ``noise`` and ``vehicle.ego`` points
are left out; ``flat.*`` classes are ground. Reported, per method and per range band (horizontal
distance from the sensor) and over all: precision and recall of each of the two classes (ground,
non-ground), the share of every lidarseg class labelled right, and the time per sweep (wall and
process CPU time). With
``compare=("patchworkpp",)`` Patchwork++ (``pypatchworkpp``, the ``patchworkpp`` extra) runs on
the very same selected points, its time measured the same way.
"""
from __future__ import annotations

import os
import time
from collections import defaultdict
from dataclasses import replace

import numpy as np

from ogmbench.grid import transform_matrix
from ogmbench.ground import segment_ground
from ogmbench.occupancy import OccupancyParams, select_returns
from ogmbench.sources.nuscenes import load_nuscenes, read_lidar_points

GROUND_PREFIX = "flat."
IGNORED = ("noise", "vehicle.ego")
BANDS = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, 50.0), (50.0, float("inf")))
METHODS = ("ogmbench", "patchworkpp")


def band_name(lo: float, hi: float) -> str:
    return f">{lo:g}" if hi == float("inf") else f"{lo:g}-{hi:g}"


class _Patchwork:
    """Patchwork++ with its default parameters, the sensor height set per sweep."""

    def __init__(self):
        try:
            import pypatchworkpp
        except ImportError:
            raise ValueError("--compare patchworkpp needs pypatchworkpp: pip install -e '.[patchworkpp]'") from None
        self._mod = pypatchworkpp
        self._by_height = {}

    def __call__(self, sensor: np.ndarray, height: float) -> np.ndarray:
        pw = self._by_height.get(height)
        if pw is None:
            p = self._mod.Parameters()
            p.sensor_height = height
            p.verbose = False
            pw = self._by_height[height] = self._mod.patchworkpp(p)
        xyzi = np.zeros((sensor.shape[1], 4), np.float64)
        xyzi[:, :3] = sensor.T
        pw.estimateGround(xyzi)
        out = np.zeros(sensor.shape[1], bool)
        out[np.asarray(pw.getGroundIndices(), dtype=np.int64)] = True
        return out


def _empty() -> dict:
    return {"tp": 0, "fp": 0, "fn": 0, "tn": 0}


def _add(c: dict, truth_ground: np.ndarray, found_ground: np.ndarray) -> None:
    c["tn"] += int(np.count_nonzero(truth_ground & found_ground))       # ground called ground
    c["fp"] += int(np.count_nonzero(truth_ground & ~found_ground))      # ground called obstacle
    c["fn"] += int(np.count_nonzero(~truth_ground & found_ground))      # obstacle called ground
    c["tp"] += int(np.count_nonzero(~truth_ground & ~found_ground))


def _scores(c: dict) -> dict:
    tp, fp, fn, tn = c["tp"], c["fp"], c["fn"], c["tn"]
    return {"ground_points": tn + fp, "nonground_points": tp + fn,
            "ground_precision": tn / max(tn + fn, 1), "ground_recall": tn / max(tn + fp, 1),
            "nonground_precision": tp / max(tp + fp, 1), "nonground_recall": tp / max(tp + fn, 1)}


def bench_ground(dataroots, version: str, max_sweeps: int = 400,
                 params: OccupancyParams = OccupancyParams(), compare=()) -> dict:
    """Confusion of :func:`segment_ground` (and of each method in ``compare``) against lidarseg
    labels over up to ``max_sweeps`` sweeps of each dataroot in ``dataroots``."""
    if isinstance(dataroots, str):
        dataroots = [dataroots]
    unknown = [m for m in compare if m not in METHODS[1:]]
    if unknown:
        raise ValueError(f"--compare: unknown method {unknown[0]!r}; choose from {', '.join(METHODS[1:])}")
    by_height = {}   # the parameters per sensor height, made once (as Patchwork++'s instances)

    def ours(sensor, h):
        p = by_height.get(h)
        if p is None:
            p = by_height[h] = replace(params.ground, origin_height=h)
        return segment_ground(sensor, p)

    methods = {"ogmbench": ours}
    if "patchworkpp" in compare:
        methods["patchworkpp"] = _Patchwork()
    conf = {m: defaultdict(_empty) for m in methods}
    by_class = {m: defaultdict(lambda: [0, 0]) for m in methods}
    seconds = dict.fromkeys(methods, 0.0)
    cpu_seconds = dict.fromkeys(methods, 0.0)
    sweeps = 0
    for dataroot in dataroots:
        nusc = load_nuscenes(dataroot, version)
        if not getattr(nusc, "lidarseg", None):
            raise ValueError(f"{dataroot}: version {version} has no lidarseg labels")
        names = {c["index"]: c["name"] for c in nusc.category if "index" in c}
        lut_valid = np.zeros(256, bool)
        lut_ground = np.zeros(256, bool)
        for idx, name in names.items():
            lut_valid[idx] = name not in IGNORED
            lut_ground[idx] = name.startswith(GROUND_PREFIX)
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
            valid = lut_valid[lab]
            truth = lut_ground[lab][valid]
            rng = np.hypot(sensor[0], sensor[1])[valid]
            band = np.searchsorted([b[1] for b in BANDS[:-1]], rng, side="right")
            height = float(ego_from_sensor[2, 3])
            for m, fn in methods.items():
                if sweeps == 0:
                    fn(sensor, height)  # compile / initialise outside the timing
                start, cpu = time.perf_counter(), time.process_time()
                found = fn(sensor, height)
                seconds[m] += time.perf_counter() - start
                cpu_seconds[m] += time.process_time() - cpu
                found = found[valid]
                _add(conf[m]["all"], truth, found)
                for k, (lo, hi) in enumerate(BANDS):
                    sel = band == k
                    _add(conf[m][band_name(lo, hi)], truth[sel], found[sel])
                right = found == truth
                for v in np.unique(lab[valid]):
                    sel = lab[valid] == v
                    cnt = by_class[m][names.get(int(v), "?")]
                    cnt[0] += int(np.count_nonzero(right[sel]))
                    cnt[1] += int(np.count_nonzero(sel))
            sweeps += 1
    out = {"sweeps": sweeps, "dataroots": list(dataroots), "load_avg_1min": os.getloadavg()[0],
           "methods": {}}
    for m in methods:
        bands = {band_name(lo, hi): _scores(conf[m][band_name(lo, hi)]) for lo, hi in BANDS}
        out["methods"][m] = {
            "ms_per_sweep": 1e3 * seconds[m] / max(sweeps, 1),
            "cpu_ms_per_sweep": 1e3 * cpu_seconds[m] / max(sweeps, 1),
            "all": _scores(conf[m]["all"]),
            "bands": bands,
            "class_correct": {k: round(v[0] / max(v[1], 1), 4) for k, v in sorted(by_class[m].items())},
            "class_points": {k: v[1] for k, v in sorted(by_class[m].items())},
        }
    return out


def format_ground_report(res: dict) -> str:
    """The table ``ogmbench bench ground`` prints."""
    lines = [f"{res['sweeps']} labelled sweeps from {len(res['dataroots'])} dataroot(s); "
             f"load average {res['load_avg_1min']:.2f} at the end (times are shared-machine times)"]
    head = f"{'method':12s} {'band m':>7s} {'g.prec':>7s} {'g.rec':>7s} {'ng.prec':>7s} {'ng.rec':>7s} {'ground':>8s} {'nonground':>9s}"
    lines.append(head)
    for m, r in res["methods"].items():
        for name, s in list(r["bands"].items()) + [("all", r["all"])]:
            lines.append(f"{m:12s} {name:>7s} {s['ground_precision']:7.4f} {s['ground_recall']:7.4f} "
                         f"{s['nonground_precision']:7.4f} {s['nonground_recall']:7.4f} "
                         f"{s['ground_points']:8d} {s['nonground_points']:9d}")
    for m, r in res["methods"].items():
        lines.append(f"{m}: {r['ms_per_sweep']:.2f} ms per sweep ({r['cpu_ms_per_sweep']:.2f} ms CPU); share right per class: "
                     + ", ".join(f"{k} {v:.3f}" for k, v in r["class_correct"].items()))
    return "\n".join(lines)
