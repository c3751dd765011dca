"""flow-warp: blobs moved along their optical flow, from the past grids and ego poses only."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from test_agent_metrics import CAR_LENGTH, CAR_WIDTH, GRID, crossing_car_store, footprint

from ogmbench.models.windows import WindowConfig, WindowDataset
from baselines.flow_warp import FlowWarp, cell_flow


@pytest.mark.parametrize("speed", [2.5, 5.0])
def test_a_box_driving_at_constant_speed_is_forecast_within_one_cell_at_one_second(tmp_path,
                                                                                   speed):
    """Speeds whose frame-to-frame step is a whole number of cells over the flow's span (the
    grid shows a box at the cells its footprint covers, so other speeds move in jumps)."""
    store = crossing_car_store(tmp_path / "s.zarr", speed=speed, frames=40)
    ds = WindowDataset(store, "test", WindowConfig(ego_pose=True))
    xs, ys = GRID.cell_centres()
    model = FlowWarp(grid=GRID)
    for index in (0, 5):
        _, start = ds.window(index)
        batch = {k: torch.from_numpy(v) for k, v in ds.read_batch([index])["past"].items()}
        out = model.predict(batch, 30).numpy()[0, 0]
        x_true = -12.0 + speed * 0.1 * (start + 4 + 10)
        got = (out[9] > 0.5) & (np.abs(ys - 5.0) < 4.0)
        assert got.any()
        assert abs(xs[got].mean() - x_true) <= GRID.resolution
        assert abs(ys[got].mean() - 5.0) <= GRID.resolution
        want = footprint(GRID, x_true, 5.0, CAR_LENGTH, CAR_WIDTH)
        assert (got & ~want).sum() <= 2 * CAR_WIDTH / GRID.resolution
    # the wall (a static blob of 40 cells) stays where it is
    np.testing.assert_array_equal(out[:, 2, 10:50] > 0.5, True)


def test_cell_flow_finds_a_shift_of_a_textured_grid():
    rng = np.random.default_rng(0)
    earlier = rng.uniform(0.0, 1.0, (64, 64)).astype(np.float32)
    earlier = (earlier + np.roll(earlier, 1, 0) + np.roll(earlier, 1, 1)) / 3  # smoother texture
    last = np.roll(earlier, (2, 3), axis=(0, 1))   # everything moved 2 rows down, 3 cols right
    flow = cell_flow(last, earlier, upsample=2)
    np.testing.assert_allclose(np.median(flow[8:-8, 8:-8].reshape(-1, 2), axis=0), [3.0, 2.0],
                               atol=0.2)


def test_nothing_moves_in_a_static_scene(tmp_path):
    """The crossing car at speed 0: flow-warp forecasts the last grid itself (ego at rest)."""
    store = crossing_car_store(tmp_path / "s.zarr", speed=0.0, frames=40)
    ds = WindowDataset(store, "test", WindowConfig(ego_pose=True))
    batch = {k: torch.from_numpy(v) for k, v in ds.read_batch([0])["past"].items()}
    out = FlowWarp(grid=GRID).predict(batch, 30).numpy()[0, 0]
    np.testing.assert_allclose(out, np.repeat(batch["ogm"][0, -1].numpy()[None], 30, axis=0),
                               atol=1e-6)
