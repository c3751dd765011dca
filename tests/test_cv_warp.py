"""cv-warp: ego-motion estimate, the warp's geometry against the fusion kernel, and end to end
on synthetic stores whose ego drives straight or turns past static structure."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ogmbench.data.fusion import grid_affine, warp_bilinear
from ogmbench.data.store import OgmStore, probability_to_uint8
from ogmbench.evaluation.evaluate import EvalConfig, evaluate
from ogmbench.grid import GridSpec
from ogmbench.models.registry import ForecasterError, create_forecaster
from ogmbench.models.windows import WindowConfig, WindowDataset
from baselines.cv_warp import CvWarp, estimate_motion, future_poses, warp_into_frames

DT = 0.1


def _se2(x, y, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def _pose4(x, y, yaw):
    m = np.eye(4)
    m[:2, :2] = _se2(x, y, yaw)[:2, :2]
    m[0, 3], m[1, 3] = x, y
    return m


def _raster(points_world: np.ndarray, pose, grid: GridSpec, background: float = 0.1) -> np.ndarray:
    """<np.float32: H, W>: world points seen from ego pose (x, y, yaw) as occupied cells (1.0)
    on a free background."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    d = points_world - np.array([x, y])
    ego = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    row, col, inside = grid.cells_from_ego(ego)
    out = np.full(grid.shape, background, np.float32)
    out[row[inside], col[inside]] = 1.0
    return out


def _store(path, poses: list, points_world: np.ndarray, grid: GridSpec) -> OgmStore:
    store = OgmStore.create(path, source="synthetic-test", grid=grid)
    ogm = np.stack([_raster(points_world, p, grid) for p in poses])
    ts = 1_000_000_000 + 100_000 * np.arange(len(poses), dtype=np.int64)
    store.write_scene("drive", ogm=probability_to_uint8(ogm), timestamp_us=ts,
                      ego_pose=np.stack([_pose4(*p) for p in poses]), split="test")
    return store


def _centroid(grid_p: np.ndarray, background: float = 0.1, level: float = 0.55) -> np.ndarray:
    """(row, col) centroid of the occupied structure: cells above ``level``, weighted by their
    excess over the background. Entering cells (0.5) and their blends with the background stay
    below ``level``; leaving out a structure cell's weaker bilinear neighbour moves the centroid
    by less than half a cell."""
    w = np.where(grid_p > level, grid_p - background, 0.0)
    rows, cols = np.mgrid[0:grid_p.shape[0], 0:grid_p.shape[1]]
    return np.array([(rows * w).sum(), (cols * w).sum()]) / w.sum()


def _predict(store: OgmStore, model: CvWarp, index: int = 0) -> tuple[np.ndarray, dict]:
    ds = WindowDataset(store, "test", WindowConfig(past=5, future=30, ego_pose=True))
    item = ds[index]
    batch = {k: torch.from_numpy(np.asarray(v))[None] for k, v in item["past"].items()}
    return model.predict(batch, 30, 1)[0, 0].numpy(), item


# --------------------------------------------------------------------------------------------
# Motion estimate
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("v, w", [(5.0, 0.0), (7.3, 0.4), (3.0, -0.9), (-2.0, 0.0), (0.0, 0.0)])
def test_speed_and_yaw_rate_of_a_ctrv_track_are_recovered(v, w):
    """Past poses on an exact constant-speed, constant-turn-rate arc, seen from the last one."""
    t = DT * np.arange(-4, 1)  # the 5 past frames, the last at t = 0
    track = np.zeros((len(t), 3))
    for i, ti in enumerate(t):  # pose at time ti relative to the pose at 0, on the arc
        yaw = w * ti
        if abs(w) < 1e-12:
            track[i] = (v * ti, 0.0, 0.0)
        else:
            track[i] = (v / w * math.sin(yaw), v / w * (1 - math.cos(yaw)), yaw)
    stamps = (1e6 * (t - t[0])).round().astype(np.int64)
    for history in (1, 2, 4):
        v_hat, w_hat, a_hat = estimate_motion(track, stamps, history)
        assert v_hat == pytest.approx(v, abs=1e-9) and w_hat == pytest.approx(w, abs=1e-9)
        assert a_hat == pytest.approx(0.0, abs=1e-9)
    # extrapolated forward by ctrv, the track continues on the same arc
    ahead = future_poses(track, stamps, np.array([0.5, 1.0]), "ctrv")
    for (x, y, yaw), tau in zip(ahead, (0.5, 1.0)):
        assert yaw == pytest.approx(w * tau, abs=1e-9)
        if abs(w) > 1e-12:
            assert x == pytest.approx(v / w * math.sin(w * tau), abs=1e-9)
            assert y == pytest.approx(v / w * (1 - math.cos(w * tau)), abs=1e-9)
        else:
            assert (x, y) == pytest.approx((v * tau, 0.0), abs=1e-9)


def test_decelerating_track_stops_under_the_ca_model():
    """Speed 4 m/s falling by 2 m/s^2: stops 2 s after the last past frame, after 4 m."""
    t = DT * np.arange(-4, 1)
    v0, a = 4.0, -2.0
    x = v0 * t + 0.5 * a * t ** 2  # position relative to the last frame (x = 0 at t = 0)
    track = np.stack([x, np.zeros_like(t), np.zeros_like(t)], axis=1)
    stamps = (1e6 * (t - t[0])).round().astype(np.int64)
    v_hat, _, a_hat = estimate_motion(track, stamps, 1)
    assert a_hat == pytest.approx(a, rel=1e-6)
    ahead = future_poses(track, stamps, np.array([1.0, 2.5, 3.0]), "ca", history=1)
    # the history-1 speed is the mean over the last step, 0.1 s * |a| / 2 above the speed at 0
    v_last = v_hat
    stop = v_last / -a
    assert ahead[0, 0] == pytest.approx(v_last * 1.0 + 0.5 * a * 1.0, rel=1e-6)
    assert ahead[1, 0] == pytest.approx(ahead[2, 0]) == pytest.approx(v_last * stop / 2, rel=1e-6)


# --------------------------------------------------------------------------------------------
# Warp geometry
# --------------------------------------------------------------------------------------------

@settings(max_examples=40, deadline=None)
@given(x=st.floats(-6, 6), y=st.floats(-6, 6), yaw=st.floats(-math.pi, math.pi),
       size=st.sampled_from([(16, 16), (32, 48), (64, 64)]), res=st.sampled_from([0.25, 1 / 3, 1.0]),
       seed=st.integers(0, 2**16))
def test_warp_equals_the_fusion_kernel_within_opencv_quantisation(x, y, yaw, size, res, seed):
    """warp_into_frames samples with OpenCV (sub-cell positions quantised to 1/32 cell); the
    fusion kernel ``warp_bilinear`` is tested against scipy. Values differ by at most the
    position error (1/64 cell per axis) times the largest step between neighbours (<= 1)."""
    grid = GridSpec(size[0], size[1], res)
    src = np.random.default_rng(seed).random(grid.shape, dtype=np.float32)
    out = np.empty((1, *grid.shape), np.float32)
    warp_into_frames(src, np.array([[x, y, yaw]]), grid, out)
    ref = warp_bilinear(src[None], grid_affine(grid, _se2(x, y, yaw)), 0.5)[0]
    assert np.abs(out[0] - ref).max() <= 2 / 64 + 1e-5


def test_zero_motion_and_static_model_give_the_last_frame_exactly():
    grid = GridSpec(32, 32, 0.5)
    last = np.random.default_rng(0).random((2, 5, 32, 32), dtype=np.float32)
    stand = torch.zeros(2, 5, 3)  # ego standing still
    ts = torch.arange(5, dtype=torch.int64).repeat(2, 1) * 100_000
    batch = {"ogm": torch.from_numpy(last), "ego_pose": stand, "timestamp_us": ts}
    pred = CvWarp(grid).predict(batch, 7, 1)
    assert pred.shape == (2, 1, 7, 32, 32) and pred.dtype == torch.float32
    np.testing.assert_array_equal(pred.numpy(), np.broadcast_to(last[:, None, None, -1], pred.shape))
    moving = dict(batch, ego_pose=torch.tensor([[-0.4 * i, 0.0, 0.0] for i in range(4, -1, -1)]
                                               ).repeat(2, 1, 1))
    pred = CvWarp(grid, motion="static").predict(moving, 7, 1)
    np.testing.assert_array_equal(pred.numpy(), np.broadcast_to(last[:, None, None, -1], pred.shape))


def test_cells_entering_the_grid_are_unknown():
    """Driving forward 1.25 cells per frame: after t frames the front ceil(1.25 t) columns have
    no source cell at all and are exactly 0.5; columns whose source is fully inside keep 0.1."""
    grid = GridSpec(32, 32, 0.5)
    speed = 1.25 * grid.resolution / DT  # m/s
    poses = torch.tensor([[-speed * DT * i, 0.0, 0.0] for i in range(4, -1, -1)])[None]
    ts = (torch.arange(5, dtype=torch.int64) * 100_000)[None]
    last = torch.full((1, 5, 32, 32), 0.1)
    pred = CvWarp(grid, motion="cv").predict({"ogm": last, "ego_pose": poses, "timestamp_us": ts},
                                             8, 1)[0, 0].numpy()
    for t in range(1, 9):
        shift = 1.25 * t
        entered = math.floor(shift)  # source centre beyond the last centre by >= 1 cell
        if entered:
            assert np.all(pred[t - 1][:, 32 - entered:] == np.float32(0.5)), t
        inside = 32 - math.ceil(shift) - 1  # all 4 neighbours inside
        np.testing.assert_allclose(pred[t - 1][:, :inside], 0.1, atol=1e-6)
        blend = pred[t - 1][:, inside:32 - entered]
        assert np.all((blend >= 0.1 - 1e-6) & (blend <= 0.5 + 1e-6))


# --------------------------------------------------------------------------------------------
# End to end on synthetic stores
# --------------------------------------------------------------------------------------------

def test_straight_ego_moves_a_static_wall_by_v_t_over_resolution(tmp_path):
    """Ego at 3.7 m/s straight along world x; a wall across the road 26 m ahead. In the
    prediction for future frame t, the wall sits v * 0.1 t / res cells further back than in the
    last past frame, within one cell, and on the true future frame's wall within 1.5 cells."""
    grid = GridSpec(64, 128, 0.5)
    v = 3.7
    poses = [(v * DT * i, 0.0, 0.0) for i in range(35)]
    wall = np.stack([np.full(41, 26.0), np.linspace(-10, 10, 41)], axis=1)
    store = _store(tmp_path / "s.zarr", poses, wall, grid)
    pred, item = _predict(store, CvWarp(grid, motion="ctrv"))
    col_last = _centroid(item["past"]["ogm"][-1])[1]
    for t in range(1, 31):
        expected = col_last - v * DT * t / grid.resolution
        got = _centroid(pred[t - 1])[1]
        assert abs(got - expected) < 1.0, (t, got, expected)
        # the truth is rasterised by floor (up to one cell off its continuous position), as was
        # the last past frame the prediction is warped from
        assert abs(got - _centroid(item["future"]["ogm"][t - 1])[1]) < 1.5, t
    assert col_last - _centroid(pred[-1])[1] == pytest.approx(v * 3.0 / 0.5, abs=1.0)  # 22.2


def test_turning_ego_rotates_structure_by_the_integrated_yaw(tmp_path):
    """Ego turning left at 0.3 rad/s while driving 4 m/s on a circle. A post at a fixed world
    point, seen from the predicted ego frames, lands where the true future frames see it; and
    the rotation of the predicted post's bearing between frames equals -w * dt * t."""
    grid = GridSpec(128, 128, 0.5)
    v, w = 4.0, 0.3
    poses = []
    for i in range(35):
        yaw = w * DT * i
        poses.append((v / w * math.sin(yaw), v / w * (1 - math.cos(yaw)), yaw))
    post = np.array([[poses[4][0] + 18.0 + dx, poses[4][1] + 9.0 + dy]
                     for dx in (-0.5, 0.0, 0.5) for dy in (-0.5, 0.0, 0.5)])
    store = _store(tmp_path / "s.zarr", poses, post, grid)
    pred, item = _predict(store, CvWarp(grid, motion="ctrv"))
    cu, cv = grid.width / 2 - 0.5, grid.height / 2 - 0.5

    def ego_xy(centroid):  # (row, col) -> ego metres
        return np.array([centroid[1] - cu, cv - centroid[0]]) * grid.resolution

    start = ego_xy(_centroid(item["past"]["ogm"][-1]))
    for t in (5, 10, 20, 30):
        got = ego_xy(_centroid(pred[t - 1]))
        truth = ego_xy(_centroid(item["future"]["ogm"][t - 1]))
        assert np.linalg.norm(got - truth) < 1.5 * grid.resolution, t  # both rasterised by floor
        # the ego pose at t in the last past frame, from the circle: the post relative to it
        yaw = w * DT * t
        ex, ey = v / w * math.sin(yaw), v / w * (1 - math.cos(yaw))
        c, s = math.cos(yaw), math.sin(yaw)
        d = start - np.array([ex, ey])
        expected = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        assert np.linalg.norm(got - expected) < grid.resolution, t


def test_cv_warp_is_registered_and_evaluates_with_ego_pose(tmp_path):
    grid = GridSpec(32, 32, 0.5)
    poses = [(0.3 * i, 0.0, 0.0) for i in range(40)]
    store = _store(tmp_path / "s.zarr", poses, np.array([[8.0, 0.0]]), grid)
    model = create_forecaster("cv-warp", grid=grid)
    assert model.inputs == ("ogm", "ego_pose") and not model.stochastic
    res = evaluate(model, store, EvalConfig(), progress=False)
    assert res.model.inputs == ["ogm", "ego_pose"] and res.model.parameters == 0
    assert res.windows.count == 6
    with pytest.raises(ForecasterError, match="motion must be one of"):
        create_forecaster("cv-warp", motion="warp-drive")


def test_model_options_reach_the_constructor_through_the_cli(tmp_path):
    from click.testing import CliRunner

    from ogmbench.cli.main import main
    from ogmbench.evaluation.evaluate import load_results

    grid = GridSpec(32, 32, 0.5)
    store = _store(tmp_path / "s.zarr", [(0.3 * i, 0.0, 0.0) for i in range(40)],
                   np.array([[8.0, 0.0]]), grid)
    out = tmp_path / "r.json"
    r = CliRunner().invoke(main, ["evaluate", "--model", "cv-warp", "--store", str(store.path),
                                  "--model-option", "motion=damped", "--model-option",
                                  "damping_s=1.5", "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert load_results(out).model.config == {"motion": "damped", "damping_s": 1.5}
    for option, message in (("motion=warp", "motion must be one of"), ("nokey", "not KEY=VALUE")):
        r = CliRunner().invoke(main, ["evaluate", "--model", "cv-warp", "--store", str(store.path),
                                      "--model-option", option, "--out", str(tmp_path / "x.json")])
        assert r.exit_code != 0 and message in r.output and "Traceback" not in r.output
        assert not (tmp_path / "x.json").exists()


# --------------------------------------------------------------------------------------------
# Fill of the entering cells, and the true-pose oracle of scripts/experiments/ego_motion_bounds.py
# --------------------------------------------------------------------------------------------

def test_edge_fill_gives_entering_cells_the_nearest_edge_value_and_leaves_the_rest():
    """Driving forward 1.25 cells per frame: with ``fill="edge"`` the columns that came into view
    hold the last column's value of their row; every cell with no neighbour outside the grid
    is the same under both fills."""
    grid = GridSpec(32, 32, 0.5)
    speed = 1.25 * grid.resolution / DT
    poses = torch.tensor([[-speed * DT * i, 0.0, 0.0] for i in range(4, -1, -1)])[None]
    ts = (torch.arange(5, dtype=torch.int64) * 100_000)[None]
    last = torch.from_numpy(np.random.default_rng(3).random((1, 5, 32, 32), dtype=np.float32))
    batch = {"ogm": last, "ego_pose": poses, "timestamp_us": ts}
    edge = CvWarp(grid, motion="cv", fill="edge").predict(batch, 8, 1)[0, 0].numpy()
    unknown = CvWarp(grid, motion="cv").predict(batch, 8, 1)[0, 0].numpy()
    edge_col = last[0, -1, :, -1].numpy()
    for t in (4, 8):  # whole-cell shifts (5 and 10 cells): no sub-cell blend
        entered = int(1.25 * t)
        np.testing.assert_allclose(edge[t - 1][:, 32 - entered:],
                                   np.broadcast_to(edge_col[:, None], (32, entered)), atol=1e-6)
        assert np.all(unknown[t - 1][:, 32 - entered:] == np.float32(0.5))
    for t in range(1, 9):
        inside = 32 - math.ceil(1.25 * t) - 1
        np.testing.assert_array_equal(edge[t - 1][:, :inside], unknown[t - 1][:, :inside])
    with pytest.raises(ForecasterError, match="fill must be one of"):
        CvWarp(grid, fill="mirror")


def test_true_pose_oracle_reads_the_windows_own_future_poses(tmp_path):
    """On a ctrv circle the oracle's poses are inv(global_from_last) @ global_from_future of
    the stored matrices (brute force), and its prediction equals cv-warp's ctrv extrapolation,
    which is exact on such a track."""
    from ego_motion_bounds import TruePoseWarp

    grid = GridSpec(64, 64, 0.5)
    v, w = 4.0, 0.3
    poses = [(v / w * math.sin(w * DT * i), v / w * (1 - math.cos(w * DT * i)), w * DT * i)
             for i in range(40)]
    store = _store(tmp_path / "s.zarr", poses, np.array([[12.0, 3.0], [6.0, -5.0]]), grid)
    oracle = TruePoseWarp(store, fill="edge")
    matrices = np.asarray(store.scene("drive").ego_pose[:])
    stamps = np.asarray(store.scene("drive").timestamp_us[:])
    rel = oracle.last_from_future(int(stamps[7]), 30)
    for t in (1, 12, 30):
        m = np.linalg.inv(matrices[7]) @ matrices[7 + t]
        np.testing.assert_allclose(rel[t - 1], [m[0, 3], m[1, 3], math.atan2(m[1, 0], m[0, 0])],
                                   atol=1e-5)
    pred, item = _predict(store, oracle, index=3)
    ctrv, _ = _predict(store, CvWarp(grid, motion="ctrv", history=4, fill="edge"), index=3)
    assert np.abs(pred - ctrv).max() < 0.05  # OpenCV quantises sub-cell positions to 1/32
    with pytest.raises(ValueError, match="fewer than 30 frames"):
        oracle.last_from_future(int(stamps[20]), 30)
