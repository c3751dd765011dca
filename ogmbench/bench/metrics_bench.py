"""Timings of the image-similarity kernels (``ogmbench bench kernels``), against a plain reference.

Every figure is measured in the calling process. The first calls (numba compile, or loading the
on-disk cache that ``cache=True`` keeps) are reported apart from the warm timings, which take
the best of ``n_repeat`` repeats, the one least disturbed by other load on the machine (the
median is reported beside it).

Reproduce::

    python -c "from ogmbench.bench.metrics_bench import bench_image_similarity; print(bench_image_similarity())"
"""
from __future__ import annotations

import statistics
import time
from typing import Callable

import numba
import numpy as np

from ogmbench.evaluation import metrics
from ogmbench.evaluation.metrics import image_similarity


# ---------------------------------------------------------------------------------------------
# Grids
# ---------------------------------------------------------------------------------------------

def synthetic_ogm(rng: np.random.Generator, shape=(128, 128)) -> np.ndarray:
    """An OGM-like probability grid: unknown (0.5) background, a free disc of sensed ground
    around the ego, rectangular occupied objects (cars, walls) with unknown shadows behind them.

    :return: <np.float32: H, W> probabilities in [0, 1].
    """
    h, w = shape
    rows, cols = np.mgrid[:h, :w].astype(np.float64)
    dy, dx = rows - (h / 2 - 0.5), cols - (w / 2 - 0.5)
    radius = np.hypot(dx, dy)
    angle = np.arctan2(dy, dx)
    p = np.full(shape, 0.5)
    p[radius < rng.uniform(0.3, 0.5) * min(h, w)] = 0.08
    for _ in range(rng.integers(4, 13)):
        if rng.random() < 0.7:  # a car-sized box
            bh, bw = rng.integers(4, 8), rng.integers(9, 15)
        else:  # a wall segment
            bh, bw = rng.integers(1, 3), rng.integers(15, 40)
        if rng.random() < 0.5:
            bh, bw = bw, bh
        r0, c0 = rng.integers(0, h - bh), rng.integers(0, w - bw)
        box = np.zeros(shape, bool)
        box[r0:r0 + bh, c0:c0 + bw] = True
        # the box hides what lies behind it, seen from the grid centre
        a_min, a_max = angle[box].min(), angle[box].max()
        if a_max - a_min < np.pi:  # skip boxes straddling the +-pi seam
            shadow = (angle >= a_min) & (angle <= a_max) & (radius > radius[box].max())
            p[shadow] = 0.5
        p[box] = rng.uniform(0.9, 1.0)
    p += rng.normal(0.0, 0.04, shape)
    return np.clip(p, 0.0, 1.0).astype(np.float32)


def synthetic_prediction(rng: np.random.Generator, truth: np.ndarray) -> np.ndarray:
    """A plausible forecast of ``truth``: shifted by a few cells, softened and noisy.

    :param truth: <np.float32: H, W>.
    :return: <np.float32: H, W>.
    """
    shift = rng.integers(-3, 4, size=2)
    p = np.roll(truth, tuple(shift), axis=(0, 1)).astype(np.float64)
    p = 0.5 + (p - 0.5) * rng.uniform(0.8, 1.0)  # less confident than the truth
    p += rng.normal(0.0, 0.06, truth.shape)
    return np.clip(p, 0.0, 1.0).astype(np.float32)


def synthetic_pairs(n: int, seed: int = 0, shape=(128, 128), n_distinct: int = 256):
    """``n`` (prediction, truth) pairs in the store's uint8 encoding, ``round(255 p)``.

    ``n_distinct`` distinct pairs are generated and repeated, which keeps generation fast.

    :return: (pred, truth), each <np.uint8: n, H, W>.
    """
    rng = np.random.default_rng(seed)
    k = max(1, min(n, n_distinct))
    truth = np.empty((k,) + tuple(shape), np.uint8)
    pred = np.empty_like(truth)
    for i in range(k):
        t = synthetic_ogm(rng, shape)
        truth[i] = np.round(255 * t)
        pred[i] = np.round(255 * synthetic_prediction(rng, t))
    index = np.arange(n) % k
    return pred[index], truth[index]


# ---------------------------------------------------------------------------------------------
# The plain reference: what the public reference computes, the way it computes it
# ---------------------------------------------------------------------------------------------

def reference_distance_map(mask: np.ndarray) -> np.ndarray:
    """Manhattan distance from every cell to the nearest True cell of ``mask`` (inf if none), by
    a forward and a backward raster pass in Python loops.

    :param mask: <np.bool: H, W>.
    :return: <np.float64: H, W>.
    """
    h, w = mask.shape
    dist = np.where(mask, 0.0, np.inf)
    for i in range(h):  # forward: from the top and left neighbours
        for j in range(w):
            best = dist[i, j]
            if i > 0 and dist[i - 1, j] + 1 < best:
                best = dist[i - 1, j] + 1
            if j > 0 and dist[i, j - 1] + 1 < best:
                best = dist[i, j - 1] + 1
            dist[i, j] = best
    for i in range(h - 1, -1, -1):  # backward: from the bottom and right neighbours
        for j in range(w - 1, -1, -1):
            best = dist[i, j]
            if i < h - 1 and dist[i + 1, j] + 1 < best:
                best = dist[i + 1, j] + 1
            if j < w - 1 and dist[i, j + 1] + 1 < best:
                best = dist[i, j + 1] + 1
            dist[i, j] = best
    return dist


def reference_image_similarity(m1: np.ndarray, m2: np.ndarray, occupied_threshold: float = 0.85,
                               free_threshold: float = 0.20) -> float:
    """IS of two probability grids, reference empty-class rule, in NumPy and Python loops.

    :param m1: <np.float: H, W> probabilities; ``m2`` likewise.
    """
    # In float64: NumPy would compare float32 grids with the threshold rounded to float32 (0.7
    # becomes 0.69999999), a class boundary the metric does not have.
    m1, m2 = np.asarray(m1, np.float64), np.asarray(m2, np.float64)
    h, w = m1.shape

    def classes(m):
        return (m >= occupied_threshold, (m >= free_threshold) & (m < occupied_threshold),
                m < free_threshold)

    def direction(cells_from, cells_to):
        n = int(cells_from.sum())
        if n == 0 or not cells_to.any():
            return float(h + w)
        return float(reference_distance_map(cells_to)[cells_from].sum()) / n

    total = 0.0
    for a, b in zip(classes(m1), classes(m2)):
        total += direction(a, b) + direction(b, a)
    return total


# ---------------------------------------------------------------------------------------------
# The benchmark
# ---------------------------------------------------------------------------------------------

def _timings_s(fn: Callable[[], object], n_repeat: int) -> list[float]:
    """Wall times of ``n_repeat`` calls of ``fn``."""
    return [wall for wall, _ in _wall_and_cpu_s(fn, n_repeat)]


def _wall_and_cpu_s(fn: Callable[[], object], n_repeat: int) -> list[tuple[float, float]]:
    """(wall time, CPU time of this process over all its threads) of ``n_repeat`` calls."""
    times = []
    for _ in range(n_repeat):
        wall, cpu = time.perf_counter(), time.process_time()
        fn()
        times.append((time.perf_counter() - wall, time.process_time() - cpu))
    return times


def _first_call(fn: Callable[[], object], dispatcher) -> tuple[float, str]:
    """Time of the first call and whether numba compiled or loaded from its on-disk cache."""
    misses_before = sum(dispatcher.stats.cache_misses.values())
    compiled_before = len(dispatcher.signatures)
    start = time.perf_counter()
    fn()
    elapsed = time.perf_counter() - start
    if len(dispatcher.signatures) == compiled_before:
        source = "already loaded"
    elif sum(dispatcher.stats.cache_misses.values()) > misses_before:
        source = "compiled"
    else:
        source = "loaded from cache"
    return elapsed, source


def bench_image_similarity(n_batch: int = 10_000, n_repeat: int = 5, n_reference: int = 3,
                           seed: int = 0) -> dict:
    """Measure image similarity on 128 x 128 OGM-like pairs, single-threaded and batched.

    Grids are in the store's uint8 encoding (``synthetic_pairs``); 10,000 pairs take 330 MB.

    :param n_batch: pairs in the batched timings.
    :param n_repeat: repeats of every warm timing (best and median reported).
    :param n_reference: pairs timed with the plain reference (about 0.2 s each).
    :return: dict with
        ``grid`` "HxW"; ``dtype`` of the inputs; ``n_batch``; ``threads`` (numba's);
        ``first_call_single_s`` / ``first_call_batched_s``: first call of the single-pair and
        the parallel batched path, with ``first_call_single_source`` /
        ``first_call_batched_source`` saying "compiled", "loaded from cache" or "already loaded";
        ``single_pair_us``: one public call on one (H, W) pair, validation included, best of
        the repeats (mean over a loop of up to 200 distinct pairs); ``single_pair_us_median``;
        ``numpy_two_pass_minimum_accumulate_us``: ``np.minimum.accumulate`` along both axes of
        one grid, the pure-NumPy floor of one class's two-pass transform, best of the repeats;
        ``serial_batch_us_per_pair``: one (N, H, W) call with ``parallel=False``, per pair;
        ``parallel_batch_us_per_pair``: the same with ``parallel=True``;
        ``parallel_speedup``: serial over parallel batch time (best of each; the two alternate
        repeat by repeat), and ``parallel_speedup_median``, the median of the per-repeat ratios;
        ``parallel_cores_used``: CPU time over wall time of the best parallel run (how many
        cores it actually got: below ``threads`` when other processes compete), and
        ``parallel_cpu_over_serial_cpu``: CPU time of the best parallel over the best serial
        run (the threads' extra work; 1.0 means none);
        ``reference_ms_per_pair``: the plain NumPy/Python implementation in this module on
        ``n_reference`` pairs; ``speedup_vs_reference_single`` = reference / single_pair_us and
        ``speedup_vs_reference_batched`` = reference / parallel_batch_us_per_pair;
        ``reference_max_abs_diff``: largest |ours - reference| on those pairs, and
        ``reference_agrees`` (all within 1e-9).
    """
    if n_batch < 2 or n_repeat < 1 or n_reference < 1:
        raise ValueError("need n_batch >= 2, n_repeat >= 1, n_reference >= 1")
    pred, truth = synthetic_pairs(n_batch, seed=seed)
    n_distinct = min(n_batch, 200)
    out: dict = {"grid": f"{pred.shape[1]}x{pred.shape[2]}", "dtype": str(pred.dtype),
                 "n_batch": n_batch, "threads": numba.get_num_threads()}

    out["first_call_single_s"], out["first_call_single_source"] = _first_call(
        lambda: image_similarity(pred[0], truth[0]), metrics._is_parts_serial)
    out["first_call_batched_s"], out["first_call_batched_source"] = _first_call(
        lambda: image_similarity(pred[:2], truth[:2], parallel=True), metrics._is_parts_parallel)

    def single_loop():
        for k in range(n_distinct):
            image_similarity(pred[k], truth[k])

    single = [t / n_distinct * 1e6 for t in _timings_s(single_loop, n_repeat)]
    out["single_pair_us"] = min(single)
    out["single_pair_us_median"] = statistics.median(single)

    # A pure-NumPy floor for a two-pass transform of one grid: np.minimum.accumulate along
    # each axis of one (H, W) float32 grid (one class of one grid; IS transforms three classes
    # of two grids, then sums them).
    grid = pred[0].astype(np.float32) / np.float32(255)

    def numpy_two_passes():
        for k in range(n_distinct):
            np.minimum.accumulate(np.minimum.accumulate(grid, axis=0), axis=1)

    floor = [t / n_distinct * 1e6 for t in _timings_s(numpy_two_passes, n_repeat)]
    out["numpy_two_pass_minimum_accumulate_us"] = min(floor)

    # Serial and parallel repeats alternate so that both meet the same outside load.
    serial, parallel = [], []
    for _ in range(n_repeat):
        serial += _wall_and_cpu_s(lambda: image_similarity(pred, truth, parallel=False), 1)
        parallel += _wall_and_cpu_s(lambda: image_similarity(pred, truth, parallel=True), 1)
    best_serial, best_parallel = min(serial), min(parallel)
    out["serial_batch_us_per_pair"] = best_serial[0] / n_batch * 1e6
    out["parallel_batch_us_per_pair"] = best_parallel[0] / n_batch * 1e6
    out["parallel_speedup"] = best_serial[0] / best_parallel[0]
    out["parallel_speedup_median"] = statistics.median(s[0] / p[0] for s, p in zip(serial, parallel))
    # How much of the cores the parallel run got, and what the threads cost in extra work:
    # under outside load the first falls below the thread count and caps the speed-up.
    out["parallel_cores_used"] = best_parallel[1] / best_parallel[0]
    out["parallel_cpu_over_serial_cpu"] = best_parallel[1] / best_serial[1]

    # The reference reads the same uint8 grids as the store's float32 read-back.
    ref_pred = pred[:n_reference].astype(np.float32) / np.float32(255)
    ref_truth = truth[:n_reference].astype(np.float32) / np.float32(255)
    start = time.perf_counter()
    reference = [reference_image_similarity(ref_pred[k], ref_truth[k]) for k in range(n_reference)]
    out["reference_ms_per_pair"] = (time.perf_counter() - start) / n_reference * 1e3
    out["speedup_vs_reference_single"] = out["reference_ms_per_pair"] * 1e3 / out["single_pair_us"]
    out["speedup_vs_reference_batched"] = (out["reference_ms_per_pair"] * 1e3
                                           / out["parallel_batch_us_per_pair"])
    ours = image_similarity(pred[:n_reference], truth[:n_reference], parallel=False)
    diff = float(np.max(np.abs(ours - np.array(reference))))
    out["reference_max_abs_diff"] = diff
    out["reference_agrees"] = bool(diff <= 1e-9)
    return out
