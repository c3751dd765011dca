"""Ground segmentation quality against nuScenes-lidarseg labels (``ogmbench bench ground``), and
against SemanticKITTI labels (``--dataset kitti``, :func:`bench_ground_kitti`).

Works on any dataroot with lidarseg (the simulator writes labels for every lidar file; real
nuScenes-lidarseg labels key frames). Points go through the same selection as the build
pipeline (finite, beyond ``min_range``, off the ego body); ``noise`` and ``vehicle.ego`` points
are left out; ``flat.*`` classes are ground. Reported, per method and per range band (horizontal
distance from the sensor) and over all: precision and recall of each of the two classes (ground,
non-ground), the share of every lidarseg class labelled right, and the time per sweep (wall and
process CPU time). With
``compare=("patchworkpp",)`` Patchwork++ (``pypatchworkpp``, the ``patchworkpp`` extra) runs on
the very same selected points, its time measured the same way.

SemanticKITTI (:func:`bench_ground_kitti`): ground is :data:`SEMANTICKITTI_GROUND` (40 road, 44
parking, 48 sidewalk, 49 other-ground, 60 lane-marking, 72 terrain) and 0 unlabeled, 1 outlier
and 70 vegetation are not scored, the protocol of Patchwork++'s paper and of its
``python/examples/evaluate_semantickitti.py`` (``--eval_protocol patchworkpp``); reported per method and range band:
precision, recall and F1 of the ground class (counts pooled over the scans), the share of every
class labelled right and the time per scan. Patchwork++ runs on the same points whenever
``pypatchworkpp`` is importable.
"""
from __future__ import annotations

import os
import time
from collections import defaultdict
from dataclasses import replace

import numpy as np

from ogmbench.data.ground import segment_ground
from ogmbench.data.occupancy import OccupancyParams, select_returns
from ogmbench.grid import transform_matrix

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


def _make_methods(params: OccupancyParams, compare) -> dict:
    """name -> segmenter ``(sensor points <3, n>, sensor height) -> ground mask``: ours, and
    each method of ``compare``."""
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
    return methods


class _Tally:
    """Confusion per method and range band, share right per class, and time per sweep."""

    def __init__(self, methods: dict):
        self.methods = methods
        self.conf = {m: defaultdict(_empty) for m in methods}
        self.by_class = {m: defaultdict(lambda: [0, 0]) for m in methods}
        self.seconds = dict.fromkeys(methods, 0.0)
        self.cpu_seconds = dict.fromkeys(methods, 0.0)
        self.sweeps = 0

    def add(self, sensor: np.ndarray, height: float, valid: np.ndarray, truth: np.ndarray,
            band: np.ndarray, classes: np.ndarray, names: dict) -> None:
        """One sweep: ``sensor`` <3, n> selected points; ``valid`` <n> those scored; ``truth``,
        ``band`` and ``classes`` per scored point (ground or not, band index, label value)."""
        for m, fn in self.methods.items():
            if self.sweeps == 0:
                fn(sensor, height)  # compile / initialise outside the timing
            start, cpu = time.perf_counter(), time.process_time()
            found = fn(sensor, height)
            self.seconds[m] += time.perf_counter() - start
            self.cpu_seconds[m] += time.process_time() - cpu
            found = found[valid]
            _add(self.conf[m]["all"], truth, found)
            for k, (lo, hi) in enumerate(BANDS):
                sel = band == k
                _add(self.conf[m][band_name(lo, hi)], truth[sel], found[sel])
            right = found == truth
            for v in np.unique(classes):
                sel = classes == v
                cnt = self.by_class[m][names.get(int(v), "?")]
                cnt[0] += int(np.count_nonzero(right[sel]))
                cnt[1] += int(np.count_nonzero(sel))
        self.sweeps += 1

    def results(self, scores=None, **head) -> dict:
        scores = scores or _scores
        out = {"sweeps": self.sweeps, **head, "methods": {}}
        for m in self.methods:
            bands = {band_name(lo, hi): scores(self.conf[m][band_name(lo, hi)]) for lo, hi in BANDS}
            out["methods"][m] = {
                "ms_per_sweep": 1e3 * self.seconds[m] / max(self.sweeps, 1),
                "cpu_ms_per_sweep": 1e3 * self.cpu_seconds[m] / max(self.sweeps, 1),
                "all": scores(self.conf[m]["all"]),
                "bands": bands,
                "class_correct": {k: round(v[0] / max(v[1], 1), 4)
                                  for k, v in sorted(self.by_class[m].items())},
                "class_points": {k: v[1] for k, v in sorted(self.by_class[m].items())},
            }
        return out


def _band_index(sensor: np.ndarray) -> np.ndarray:
    return np.searchsorted([b[1] for b in BANDS[:-1]], np.hypot(sensor[0], sensor[1]), side="right")


def bench_ground(dataroots, version: str, max_sweeps: int = 400,
                 params: OccupancyParams = OccupancyParams(), compare=()) -> dict:
    """Confusion of :func:`segment_ground` (and of each method in ``compare``) against lidarseg
    labels over up to ``max_sweeps`` sweeps of each dataroot in ``dataroots``."""
    from ogmbench.data.sources.nuscenes import load_nuscenes, read_lidar_points

    if isinstance(dataroots, str):
        dataroots = [dataroots]
    tally = _Tally(_make_methods(params, compare))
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
            band = _band_index(sensor)[valid]
            tally.add(sensor, float(ego_from_sensor[2, 3]), valid, truth, band, lab[valid], names)
    return tally.results(dataroots=list(dataroots), load_avg_1min=os.getloadavg()[0])


# ----- SemanticKITTI -------------------------------------------------------------------------
#: SemanticKITTI's raw label values (semantic-kitti.yaml), for the per-class report.
SEMANTICKITTI_NAMES = {
    0: "unlabeled", 1: "outlier", 10: "car", 11: "bicycle", 13: "bus", 15: "motorcycle",
    16: "on-rails", 18: "truck", 20: "other-vehicle", 30: "person", 31: "bicyclist",
    32: "motorcyclist", 40: "road", 44: "parking", 48: "sidewalk", 49: "other-ground",
    50: "building", 51: "fence", 52: "other-structure", 60: "lane-marking", 70: "vegetation",
    71: "trunk", 72: "terrain", 80: "pole", 81: "traffic-sign", 99: "other-object",
    252: "moving-car", 253: "moving-bicyclist", 254: "moving-person",
    255: "moving-motorcyclist", 256: "moving-on-rails", 257: "moving-bus", 258: "moving-truck",
    259: "moving-other-vehicle"}
#: Ground as Patchwork++'s SemanticKITTI evaluation counts it: road, parking, sidewalk,
#: other-ground, lane-marking and terrain.
SEMANTICKITTI_GROUND = (40, 44, 48, 49, 60, 72)
#: Not scored: unlabeled, outlier and vegetation (ground or not by height: Patchwork++ leaves it out).
SEMANTICKITTI_EXCLUDED = (0, 1, 70)
#: The KITTI bench's point selection: as the build's, but no ego-body box (the default box is
#: the nuScenes car around a rear-axle origin; KITTI's ego origin is under the velodyne).
KITTI_PARAMS = OccupancyParams(ego_body=None)


def _kitti_scores(c: dict) -> dict:
    s = _scores(c)
    p, r = s["ground_precision"], s["ground_recall"]
    s["ground_f1"] = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return s


def patchworkpp_available() -> bool:
    try:
        import pypatchworkpp  # noqa: F401
    except ImportError:
        return False
    return True


def bench_ground_kitti(dataroots, sequences=None, max_sweeps: int = 400,
                       params: OccupancyParams = KITTI_PARAMS, compare=None,
                       sensor_height: float | None = None,
                       ground_classes=SEMANTICKITTI_GROUND,
                       excluded_classes=SEMANTICKITTI_EXCLUDED) -> dict:
    """Precision, recall and F1 of the ground class of :func:`segment_ground` (and of each
    method in ``compare``) against SemanticKITTI labels, per range band and over all, on up to
    ``max_sweeps`` labelled scans of each dataroot (in sequence order).

    :param dataroots: KITTI folder(s) holding ``sequences/`` (see :mod:`ogmbench.data.sources.kitti`).
    :param sequences: sequences to read (None: all).
    :param compare: methods also run on the same points; None: Patchwork++ when
        ``pypatchworkpp`` is importable (``not_scored`` says so when it is not).
    :param sensor_height: the velodyne's height above the ground (None: the source's 1.73 m).
    :param ground_classes: label values that are ground; ``excluded_classes``: not scored
        (default: unlabeled, outlier and vegetation, as the Patchwork++ paper; ``(0, 1)`` scores
        vegetation as non-ground).

    Scans whose points or labels cannot be read are skipped and counted (``skipped``).
    """
    from ogmbench.errors import FrameError, SourceError
    from ogmbench.data.sources.kitti import KittiSource, read_labels

    if isinstance(dataroots, (str, os.PathLike)):
        dataroots = [dataroots]
    not_scored = {}
    if compare is None:
        if patchworkpp_available():
            compare = ("patchworkpp",)
        else:
            compare = ()
            not_scored["patchworkpp"] = "not installed (pip install -e '.[patchworkpp]')"
    tally = _Tally(_make_methods(params, tuple(compare)))
    lut_valid = np.ones(1 << 16, bool)
    lut_valid[list(excluded_classes)] = False
    lut_ground = np.zeros(1 << 16, bool)
    lut_ground[list(ground_classes)] = True
    body = np.asarray(params.ego_body or (0, 0, 0, 0), dtype=np.float64)
    skipped, read_sequences = [], []
    options = {} if sensor_height is None else {"sensor_height": sensor_height}
    for dataroot in dataroots:
        source = KittiSource(os.fspath(dataroot), sequences=sequences, **options)
        done, labelled = 0, 0
        for info in source.scenes():
            if done >= max_sweeps:
                break
            reader = source.open_scene(info)
            read_sequences.append(info.name)
            for sweep, label_path in zip(reader.sweeps(), reader.label_paths):
                if label_path is None:
                    continue
                labelled += 1
                if done >= max_sweeps:
                    break
                try:
                    points = sweep.load_points()
                    labels = read_labels(label_path, points.shape[1])
                except FrameError as exc:
                    skipped.append(str(exc).splitlines()[0])
                    continue
                sensor, _, keep, _, _, _ = select_returns(points, sweep.ego_from_sensor,
                                                          params.min_range, body,
                                                          params.ego_body is not None)
                lab = labels[keep]
                valid = lut_valid[lab]
                truth = lut_ground[lab][valid]
                band = _band_index(sensor)[valid]
                tally.add(sensor, float(sweep.ego_from_sensor[2, 3]), valid, truth, band,
                          lab[valid], SEMANTICKITTI_NAMES)
                done += 1
        if not labelled:
            raise SourceError(f"kitti: no SemanticKITTI labels (sequences/NN/labels/NNNNNN.label) "
                              f"in {os.fspath(dataroot)} for the chosen sequences")
    return tally.results(
        scores=_kitti_scores, dataroots=[os.fspath(d) for d in dataroots],
        scenes=read_sequences, load_avg_1min=os.getloadavg()[0],
        ground_classes={int(v): SEMANTICKITTI_NAMES.get(int(v), str(v)) for v in ground_classes},
        excluded_classes={int(v): SEMANTICKITTI_NAMES.get(int(v), str(v)) for v in excluded_classes},
        skipped=len(skipped), skipped_examples=skipped[:10], not_scored=not_scored)


def format_ground_report_kitti(res: dict) -> str:
    """The table ``ogmbench bench ground --dataset kitti`` prints."""
    lines = [f"{res['sweeps']} labelled scans of {', '.join(res['scenes']) or 'no sequence'} from "
             f"{len(res['dataroots'])} dataroot(s); load average {res['load_avg_1min']:.2f} at the "
             "end (times are shared-machine times)",
             "ground = " + ", ".join(f"{k} {v}" for k, v in res["ground_classes"].items())
             + "; not scored: " + ", ".join(f"{k} {v}" for k, v in res["excluded_classes"].items())]
    lines.append(f"{'method':12s} {'band m':>7s} {'precision':>9s} {'recall':>7s} {'F1':>7s} "
                 f"{'ground':>8s} {'nonground':>9s}")
    for m, r in res["methods"].items():
        for name, s in list(r["bands"].items()) + [("all", r["all"])]:
            lines.append(f"{m:12s} {name:>7s} {s['ground_precision']:9.4f} {s['ground_recall']:7.4f} "
                         f"{s['ground_f1']:7.4f} {s['ground_points']:8d} {s['nonground_points']:9d}")
    for m, r in res["methods"].items():
        lines.append(f"{m}: {r['ms_per_sweep']:.2f} ms per scan ({r['cpu_ms_per_sweep']:.2f} ms "
                     "CPU); share right per class: "
                     + ", ".join(f"{k} {v:.3f}" for k, v in r["class_correct"].items()))
    for m, why in res["not_scored"].items():
        lines.append(f"{m}: {why}, not scored")
    if res["skipped"]:
        lines.append(f"skipped: {res['skipped']} unreadable scan(s), e.g. {res['skipped_examples'][0]}")
    return "\n".join(lines)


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
