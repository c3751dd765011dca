"""Timings of the evaluation path (``ogmbench bench evaluation``): window reading, a whole
1,000-window evaluation, and cv-warp's prediction latency.

These used to be asserts inside tests, which are flaky on a shared machine; here they are
measured and printed. The stores are synthetic (``write_synthetic_store``-style moving blobs on
128 x 128 grids), written to a temporary folder.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, RandomSampler, SequentialSampler

from ogmbench.bench.kernels import best_time_ms
from ogmbench.data.store import OgmStore, probability_to_uint8
from ogmbench.grid import GridSpec
from ogmbench.models.windows import WindowConfig, WindowDataset


def _store(path: Path, scenes: int, frames: int, grid: GridSpec, seed: int = 0) -> OgmStore:
    """Scenes of moving occupied blobs on a free disc; ego driving 0.5 m per frame along x."""
    store = OgmStore.create(path, source="bench-synthetic", grid=grid)
    rng = np.random.default_rng(seed)
    h, w = grid.shape
    rows, cols = np.mgrid[0:h, 0:w]
    base = np.where((rows - h / 2) ** 2 + (cols - w / 2) ** 2 < (0.45 * h) ** 2, 0.05, 0.5)
    for s in range(scenes):
        ogm = np.repeat(base[None].astype(np.float32), frames, axis=0)
        pos = rng.uniform(0.25 * h, 0.75 * h, (3, 2))
        vel = rng.uniform(-0.8, 0.8, (3, 2))
        for t in range(frames):
            for (r0, c0), (vr, vc) in zip(pos, vel):
                r, c = int(r0 + vr * t) % h, int(c0 + vc * t) % w
                ogm[t, max(r - 4, 0):r + 5, max(c - 4, 0):c + 5] = 0.95
        pose = np.tile(np.eye(4), (frames, 1, 1))
        pose[:, 0, 3] = 0.5 * np.arange(frames)
        ts = 1_000_000_000 * (s + 1) + 100_000 * np.arange(frames, dtype=np.int64)
        store.write_scene(f"s{s}", ogm=probability_to_uint8(ogm), timestamp_us=ts, ego_pose=pose,
                          split="test")
    return store


def bench_windows(store: OgmStore) -> dict:
    """Training windows (5+15) through a DataLoader, batch 16, 0 workers, cold cache each pass."""
    def rate(shuffle: bool, cache_bytes: int = 1 << 30) -> float:
        ds = WindowDataset(store, "test", WindowConfig.for_training(), cache_bytes=cache_bytes)
        order = (RandomSampler(ds, generator=torch.Generator().manual_seed(0)) if shuffle
                 else SequentialSampler(ds))
        loader = DataLoader(ds, batch_size=None, sampler=BatchSampler(order, 16, False))
        t0 = time.perf_counter()
        n = sum(batch["past"]["ogm"].shape[0] for batch in loader)
        return n / (time.perf_counter() - t0)

    return {"sequential_windows_per_s": rate(False), "shuffled_windows_per_s": rate(True),
            "shuffled_4_chunk_cache_windows_per_s": rate(True, 4 * 16 * 128 * 128)}


def bench_evaluate_last_frame(store: OgmStore) -> dict:
    """``evaluate`` of last-frame over every window of ``store`` (30 future frames, metric
    included), as ``ogmbench evaluate`` runs it."""
    from ogmbench.evaluation.evaluate import EvalConfig, evaluate_model

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        path = evaluate_model("last-frame", store.path, EvalConfig(), out=Path(tmp) / "r.json",
                              progress=False)
        wall = time.perf_counter() - t0
        from ogmbench.evaluation.evaluate import load_results
        run = load_results(path)
    return {"windows": run.windows.count, "wall_s": wall, "total_s": run.timing.total_s,
            "predict_s": run.timing.predict_s, "metric_s": run.timing.metric_s}


def bench_cv_warp(grid: GridSpec, horizon: int = 30, loops: int = 50) -> dict:
    """cv-warp ``predict`` of one window (batch 1, ``horizon`` frames) on the calling thread,
    next to the same number of warps by the fusion kernel (numba) and by OpenCV alone."""
    import math

    import cv2

    from ogmbench.models.registry import create_forecaster
    from ogmbench.data.fusion import grid_affine, warp_bilinear

    torch_threads, cv2_threads = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    try:
        model = create_forecaster("cv-warp", grid=grid)
        rng = np.random.default_rng(0)
        h, w = grid.shape
        batch = {"ogm": torch.from_numpy(rng.random((1, 5, h, w), dtype=np.float32)),
                 "ego_pose": torch.tensor([[[-0.5 * i, 0.02 * i, -0.01 * i] for i in range(4, -1, -1)]],
                                          dtype=torch.float32),
                 "timestamp_us": (torch.arange(5, dtype=torch.int64) * 100_000)[None]}
        model.predict(batch, horizon, 1)
        src = batch["ogm"][0, -1].numpy()
        affines = [grid_affine(grid, np.array([[math.cos(0.01 * t), -math.sin(0.01 * t), 0.5 * t],
                                               [math.sin(0.01 * t), math.cos(0.01 * t), 0.0],
                                               [0.0, 0.0, 1.0]])) for t in range(1, horizon + 1)]
        warp_bilinear(src[None], affines[0], 0.5)
        m = np.array([[1.0, 0.0, 1.5], [0.0, 1.0, 0.0]])
        out = np.empty((h, w), np.float32)
        return {
            "predict_ms_per_window": best_time_ms(lambda: model.predict(batch, horizon, 1), loops),
            "fusion_warp_bilinear_ms_per_window": best_time_ms(
                lambda: [warp_bilinear(src[None], a, 0.5) for a in affines], loops),
            "opencv_warp_affine_ms_per_window": best_time_ms(
                lambda: [cv2.warpAffine(src, m, (w, h), dst=out, flags=cv2.INTER_LINEAR
                                        | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                                        borderValue=0.5) for _ in range(horizon)], loops),
            "frames": horizon, "grid": f"{h}x{w}", "threads": 1,
        }
    finally:
        torch.set_num_threads(torch_threads)
        cv2.setNumThreads(cv2_threads)


def bench_evaluation(windows: bool = True, evaluate_1000: bool = True, cv_warp: bool = True) -> dict:
    """All three, each on its own synthetic store in a temporary folder."""
    grid = GridSpec()
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        if windows:
            out["windows_5+15_batch16"] = bench_windows(_store(Path(tmp) / "w.zarr", 3, 200, grid))
        if evaluate_1000:  # 4 scenes of 284 frames = 4 x 250 windows of 5+30
            out["evaluate_last_frame_1000_windows"] = bench_evaluate_last_frame(
                _store(Path(tmp) / "e.zarr", 4, 284, grid))
        if cv_warp:
            out["cv_warp"] = bench_cv_warp(grid)
    return out
