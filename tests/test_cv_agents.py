"""cv-agents: tracked agents moved at constant velocity; the past boxes it reads are past only."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_agent_metrics import CAR_LENGTH, CAR_WIDTH, GRID, crossing_car_store, footprint

from ogmbench.data.sources.base import AgentBoxes
from ogmbench.evaluation.evaluate import EvalConfig, evaluate
from ogmbench.models.windows import WindowConfig, WindowDataset
from baselines.cv_agents import CvAgents, agent_tracks, box_cells, displacement


def batch_of(ds: WindowDataset, index: int) -> dict:
    return {k: torch.from_numpy(v) for k, v in ds.read_batch([index])["past"].items()}


def test_a_box_driving_at_constant_speed_is_forecast_within_one_cell_at_one_second(tmp_path):
    store = crossing_car_store(tmp_path / "s.zarr", speed=3.0)
    ds = WindowDataset(store, "test", WindowConfig(ego_pose=True, past_boxes=True))
    xs, ys = GRID.cell_centres()
    for index in (0, 7):
        _, start = ds.window(index)
        out = CvAgents(grid=GRID).predict(batch_of(ds, index), 30).numpy()[0, 0]
        x_true = -12.0 + 3.0 * 0.1 * (start + 4 + 10)   # the car 1 s after the last past frame
        near = np.abs(ys - 5.0) < 4.0                   # the wall is elsewhere
        got = (out[9] > 0.5) & near
        want = footprint(GRID, x_true, 5.0, CAR_LENGTH, CAR_WIDTH)
        assert abs(xs[got].mean() - x_true) <= GRID.resolution
        assert abs(ys[got].mean() - 5.0) <= GRID.resolution
        assert (got & ~want).sum() <= 2 * CAR_WIDTH / GRID.resolution   # one cell row at most
        assert not ((out[9] > 0.5) & footprint(GRID, x_true - 3.0, 5.0, 1.0, 1.0)).any(), \
            "the cells the car left still read occupied"


def test_cv_agents_reaches_full_moving_recall_where_cv_warp_does_not(tmp_path):
    store = crossing_car_store(tmp_path / "s.zarr", speed=3.0)
    from baselines.cv_warp import CvWarp

    config = EvalConfig(bootstrap_resamples=10)
    mar = {m.name: evaluate(m, store, config, progress=False).metrics.best_of_k.agents
           .horizons["moving_recall"]["5->30"].mean for m in (CvWarp(grid=GRID), CvAgents(grid=GRID))}
    assert mar["cv-agents"] == 1.0 and mar["cv-warp"] < 0.5


def test_past_boxes_are_of_the_past_frames_only(tmp_path):
    """Boxes carry their frame in their length (1000 + t); every box a model is handed is one
    of frames start .. start+P-1, in order, and the evaluator gives cv-agents no other."""
    def stamp(t, boxes):
        return AgentBoxes(center=boxes.center, size=np.array([[1000.0 + t, 2.0, 1.6]]),
                          yaw=boxes.yaw, velocity=boxes.velocity, category=boxes.category,
                          instance=boxes.instance)

    store = crossing_car_store(tmp_path / "s.zarr", boxes_fn=stamp)
    seen = []

    class Spy(CvAgents):
        def predict(self, batch, horizon, num_samples=1):
            seen.append({k: v.clone() for k, v in batch.items()})
            return super().predict(batch, horizon, num_samples)

    res = evaluate(Spy(grid=GRID), store, EvalConfig(batch_size=4, bootstrap_resamples=10),
                   progress=False)
    starts = iter(res.per_window["start"])
    for batch in seen:
        assert set(batch) == {"ogm", "timestamp_us", "ego_pose", "past_boxes", "past_box_instance"}
        for lengths in batch["past_boxes"][..., 2].numpy():
            start = next(starts)
            assert lengths[:, 0].tolist() == [1000.0 + t for t in range(start, start + 5)]
    assert next(starts, None) is None


def test_past_boxes_are_moved_into_the_last_past_frame(tmp_path):
    store = crossing_car_store(tmp_path / "s.zarr")
    ds = WindowDataset(store, "test", WindowConfig(past_boxes=True))
    past = ds.read_batch([3])["past"]
    # the ego is at rest, so the last frame's coordinates are the frames' own
    np.testing.assert_allclose(past["past_boxes"][0, :, 0, 0],
                               [-12.0 + 0.3 * t for t in range(3, 8)], atol=1e-5)
    assert past["past_box_instance"].tolist() == [[[0]] * 5]


def test_agent_tracks_and_displacement():
    boxes = np.full((3, 2, 5), np.nan)
    instance = np.full((3, 2), -1)
    boxes[0, 0] = (0.0, 0.0, 4.0, 2.0, 0.0)
    boxes[2, 0] = (2.0, 1.0, 4.0, 2.0, 0.2)   # seen at frames 0 and 2: 0.2 s apart
    boxes[2, 1] = (5.0, 5.0, 1.0, 1.0, 0.0)   # seen in the last frame only
    instance[0, 0], instance[2, 0], instance[2, 1] = 7, 7, 9
    tracks = agent_tracks(boxes, instance, np.array([0, 100_000, 200_000]), yaw_rate=True)
    np.testing.assert_allclose(tracks[0, 5:], [10.0, 5.0, 1.0])
    np.testing.assert_allclose(tracks[1, 5:], 0.0)
    dx, dy, dyaw = displacement(1.0, 0.0, math.pi / 2, 1.0)   # a quarter circle of radius 2/pi
    assert (dx, dy, dyaw) == pytest.approx((2 / math.pi, 2 / math.pi, math.pi / 2))
    assert displacement(2.0, -1.0, 0.0, 0.5) == (1.0, -0.5, 0.0)


def test_box_cells_are_the_cells_inside_the_rotated_box():
    rows, cols, u, v = box_cells(GRID, 1.0, -2.0, 0.6, 4.0, 2.0)
    xs, ys = GRID.cell_centres()
    want = footprint(GRID, 1.0, -2.0, 4.0, 2.0, yaw=0.6)
    got = np.zeros(GRID.shape, bool)
    got[rows, cols] = True
    assert np.array_equal(got, want)
    np.testing.assert_allclose(np.hypot(u, v), np.hypot(xs[rows, cols] - 1.0,
                                                        ys[rows, cols] + 2.0))
