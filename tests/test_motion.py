"""Motion fields: true displacements from boxes, forward splatting, displacement errors, and
the fields of cv-agents, flow-warp and motionnet against a box driving at constant speed."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ogmbench.grid import GridSpec
from ogmbench.models.motion import (DisplacementErrors, boxes_into_frame, metres_to_cells,
                                    splat_forward, true_displacements)

GRID = GridSpec(64, 64, 0.5)


def box(x, y, yaw, length=4.0, width=2.0):
    return np.array([x, y, 0.0, length, width, 1.5, yaw, np.nan, np.nan])


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 12))
def test_splatting_conserves_mass_where_nothing_leaves_the_grid(seed, reach):
    rng = np.random.default_rng(seed)
    h = w = 32
    mass = np.zeros((h, w), np.float32)
    inner = slice(12, 20)   # displacements of up to 12 cells keep every source on the grid
    mass[inner, inner] = rng.random((8, 8)).astype(np.float32)
    disp = rng.uniform(-reach, reach, (2, h, w))
    out = splat_forward(mass, disp)
    assert math.isclose(float(out.sum()), float(mass.sum()), rel_tol=1e-5, abs_tol=1e-5)
    # brute force: every source cell's mass added at its rounded target
    want = np.zeros((h, w))
    for r, c in zip(*np.nonzero(mass)):
        want[int(np.rint(r + disp[1, r, c])), int(np.rint(c + disp[0, r, c]))] += mass[r, c]
    np.testing.assert_allclose(out, want, atol=1e-5)


def test_splatting_drops_what_leaves_the_grid():
    mass = np.zeros((8, 8), np.float32)
    mass[4, 6] = 1.0
    disp = np.zeros((2, 8, 8))
    disp[0, 4, 6] = 3.0   # three columns right: off the grid
    assert splat_forward(mass, disp).sum() == 0.0


def test_true_displacements_move_each_box_cell_rigidly():
    last = np.stack([box(5.0, 2.0, 0.3)])
    later = np.stack([box(9.0, 4.0, 0.3 + math.pi / 6)])
    motion = true_displacements(last, np.array([7]), [later], [np.array([7])], GRID)
    rows, cols = np.nonzero(motion.instance == 7)
    assert len(rows) > 10 and (motion.instance[motion.instance != 7] == -1).all()
    px, py = GRID.ego_from_cells(rows, cols)
    for r, c, x, y in zip(rows, cols, px, py):   # brute force: into the box frame and back out
        u = math.cos(0.3) * (x - 5.0) + math.sin(0.3) * (y - 2.0)
        v = -math.sin(0.3) * (x - 5.0) + math.cos(0.3) * (y - 2.0)
        yaw = 0.3 + math.pi / 6
        tx = 9.0 + math.cos(yaw) * u - math.sin(yaw) * v
        ty = 4.0 + math.sin(yaw) * u + math.cos(yaw) * v
        assert motion.displacement[0, 0, r, c] == pytest.approx(tx - x, abs=1e-4)
        assert motion.displacement[0, 1, r, c] == pytest.approx(ty - y, abs=1e-4)
    assert (motion.displacement[0][:, motion.instance == -1] == 0).all()


def test_an_agent_gone_later_has_no_truth():
    last = np.stack([box(5.0, 2.0, 0.0), box(-6.0, -3.0, 1.0)])
    later = np.stack([box(6.0, 2.0, 0.0)])
    motion = true_displacements(last, np.array([1, 2]), [later], [np.array([1])], GRID)
    assert not motion.valid[0][motion.instance == 2].any()
    assert motion.valid[0][motion.instance == 1].all()


def test_boxes_into_frame_matches_a_matrix_product():
    b = np.stack([box(3.0, -1.0, 0.4), box(-2.0, 5.0, -1.2)])
    pose = np.array([1.5, -0.5, 0.7])
    moved = boxes_into_frame(b, pose)
    c, s = math.cos(0.7), math.sin(0.7)
    m = np.array([[c, -s, 1.5], [s, c, -0.5], [0, 0, 1]])
    xy = (m @ np.vstack([b[:, :2].T, np.ones(2)]))[:2].T
    np.testing.assert_allclose(moved[:, :2], xy, atol=1e-12)
    np.testing.assert_allclose(moved[:, 6], b[:, 6] + 0.7)


def test_metres_to_cells_follows_the_grid_axes():
    d = np.zeros((2, 4, 4))
    d[0], d[1] = 1.0, 1.0   # 1 m forward (+x: +col), 1 m left (+y: -row)
    cells = metres_to_cells(d, GridSpec(4, 4, 0.5))
    assert (cells[0] == 2.0).all() and (cells[1] == -2.0).all()


def test_displacement_errors_group_cells_by_true_speed_and_floor_at_zero_motion():
    last = np.stack([box(0.0, 0.0, 0.0), box(10.0, 10.0, 0.0)])
    later = np.stack([box(8.0, 0.0, 0.0), box(10.0, 10.0, 0.0)])   # 8 m/s and parked
    truth = true_displacements(last, np.array([0, 1]), [later], [np.array([0, 1])], GRID)
    ogm = np.where(truth.instance >= 0, 0.9, 0.1).astype(np.float32)
    scorer = DisplacementErrors(1.0, 0.85)
    perfect = truth.displacement[0].copy()
    scorer.add(perfect, truth, ogm)
    out = scorer.summary()
    n_fast = int((truth.instance == 0).sum())
    assert out["cells"] == {"static": int((truth.instance == 1).sum()), "slow": 0, "fast": n_fast}
    assert out["model"]["fast"]["mean"] == pytest.approx(0.0, abs=1e-6)
    assert out["zero_motion"]["fast"]["mean"] == pytest.approx(8.0, abs=1e-4)
    assert out["model"]["slow"]["mean"] is None


# -- the fields of the forecasters -------------------------------------------------------------

def driving_box_batch(speed: float = 6.0, past: int = 5):
    """A batch of one window: an empty grid with one car driving along +x at ``speed`` m/s
    (standing ego), its cells occupied in every past frame, its past boxes tracked."""
    grid = GridSpec(128, 128, 1 / 3)
    ogm = np.full((1, past, 128, 128), 0.1, np.float32)
    boxes = np.zeros((1, past, 1, 5), np.float32)
    for t in range(past):
        x = -10.0 + speed * 0.1 * (t - past + 1)
        b = box(x, 0.0, 0.0)
        from ogmbench.data.agent_boxes import box_cells
        cells = box_cells(b, grid)
        ogm[0, t].reshape(-1)[cells] = 0.95
        boxes[0, t, 0] = (x, 0.0, 4.0, 2.0, 0.0)
    batch = {"ogm": torch.from_numpy(ogm), "ego_pose": torch.zeros(1, past, 3),
             "timestamp_us": torch.arange(past)[None] * 100_000,
             "past_boxes": torch.from_numpy(boxes),
             "past_box_instance": torch.zeros(1, past, 1, dtype=torch.int64)}
    truth = true_displacements(np.stack([box(-10.0, 0.0, 0.0)]), np.array([0]),
                               [np.stack([box(-10.0 + speed, 0.0, 0.0)])], [np.array([0])], grid)
    return grid, batch, truth


@pytest.mark.parametrize("name", ["cv-agents", "flow-warp"])
def test_the_field_of_a_car_at_constant_speed_is_right_within_one_cell_at_one_second(name):
    from ogmbench.models.registry import create_forecaster

    grid, batch, truth = driving_box_batch()
    model = create_forecaster(name, grid=grid)
    field = model.motion_field(batch, 1.0).numpy()[0]
    car = truth.instance == 0
    err = np.hypot(*(field[:, car] - truth.displacement[0][:, car]))
    assert np.median(err) <= grid.resolution
    assert (field[:, truth.instance == -1] == 0).all()


def test_motionnet_pushes_the_occupied_mass_along_its_field():
    from baselines.motionnet import MotionNet

    grid = GridSpec(64, 64, 0.5)
    model = MotionNet(grid=grid, horizons=2, horizon_step_s=0.5)
    last = np.full((64, 64), 0.1, np.float32)
    last[30:34, 20:28] = 0.9
    disp = np.zeros((2, 2, 64, 64), np.float32)
    disp[0, 0, 30:34, 20:28] = 2.0    # 2 m forward by 0.5 s, 4 m by 1 s
    disp[1, 0, 30:34, 20:28] = 4.0
    moving = np.zeros((64, 64), bool)
    moving[30:34, 20:28] = True
    frames = model.push_mass(last, disp, moving, np.array([0.5, 1.0]), grid)
    assert np.allclose(frames[1][30:34, 28:36], 0.9)     # 8 cells on
    assert np.allclose(frames[1][30:34, 20:28], 0.1)     # left free
    assert np.allclose(frames[0][30:34, 24:32], 0.9)
    assert model.at_time(disp, 0.25)[0, 31, 21] == pytest.approx(1.0)   # linear from 0
    assert model.at_time(disp, 0.75)[0, 31, 21] == pytest.approx(3.0)


def test_motionnet_never_moves_unknown_cells():
    from baselines.motionnet import UNKNOWN_STORED, MotionNet
    from ogmbench.data.store import uint8_to_probability
    from ogmbench.models.registry import ForecasterError

    grid = GridSpec(32, 32, 0.5)
    # the store keeps 0.5 as 128/255, just above 0.5: a threshold of 0.5 would move it
    assert uint8_to_probability(np.uint8(128)) == np.float32(UNKNOWN_STORED)
    with pytest.raises(ForecasterError, match="unknown cells"):
        MotionNet(grid=grid, horizons=1, occupied=0.5)
    model = MotionNet(grid=grid, horizons=1, horizon_step_s=1.0)
    last = np.full((32, 32), UNKNOWN_STORED, np.float32)
    last[10:12, 10:12] = 0.9
    disp = np.zeros((1, 2, 32, 32), np.float32)
    disp[0, 0] = 3.0                                  # everything "moves" 6 cells forward
    frames = model.push_mass(last, disp, np.ones((32, 32), bool), np.array([1.0]), grid)
    assert (frames[0][10:12, 16:18] > 0.85).all()     # the occupied block moved
    assert (frames[0][10:12, 10:12] < 0.6).all()      # and left its place
    unknown = np.ones((32, 32), bool)
    unknown[10:12, 10:12] = unknown[10:12, 16:18] = False
    assert np.allclose(frames[0][unknown], UNKNOWN_STORED)  # unknown stays where it was


# -- motionnet training, end to end --------------------------------------------------------------

def car_scenes_store(path):
    """A train, a val and a test scene of 64 frames: a car crossing at 4, 6 and 5 m/s beside a
    static wall, the ego at rest; every box tracked."""
    from test_agent_metrics import crossing_cars_store

    return crossing_cars_store(path, [("tr", "train", 4.0, 5.0, -14.0),
                                      ("va", "val", 6.0, 5.0, -14.0),
                                      ("te", "test", 5.0, 5.0, -14.0)], frames=64)


TINY_MOTIONNET = {"arch": {"channels": [4, 4, 8, 8]},
                  "train": {"max_steps": 4, "batch_pairs": 1, "val_windows": 3, "val_every": 2,
                            "checkpoint_every": 2, "num_threads": 1}}


def test_motionnet_labels_are_the_window_truth(tmp_path):
    from baselines.motionnet_train import MotionNetArch, labels
    from ogmbench.models.windows import WindowConfig, WindowDataset

    store = car_scenes_store(tmp_path / "s.zarr")
    ds = WindowDataset(store, "train", WindowConfig(past=5, future=30, ego_pose=True))
    batch = labels(ds, [0, 1], MotionNetArch(), "edge", ds.grid)
    car = batch["instance"][0] >= 0
    assert car.any() and batch["moving"][0][car].all() and not batch["moving"][0][~car].any()
    # 4 m/s: 2 m at the first horizon (0.5 s), 12 m at the last (3 s), along +x only
    d = batch["displacement"][0][:, :, car]
    assert torch.allclose(d[0, 0], torch.tensor(2.0), atol=1e-4)
    assert torch.allclose(d[-1, 0], torch.tensor(12.0), atol=1e-4)
    assert torch.allclose(d[:, 1], torch.tensor(0.0), atol=1e-4)


def test_motionnet_trains_and_evaluates_through_the_cli(tmp_path):
    import json

    from click.testing import CliRunner

    from ogmbench.cli.main import main
    from ogmbench.models.registry import load_checkpoint

    store = car_scenes_store(tmp_path / "s.zarr")
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY_MOTIONNET))
    run = CliRunner().invoke(main, ["train", "--model", "motionnet", "--store", str(store.path),
                                    "--config", str(cfg), "--out", str(tmp_path / "run")])
    assert run.exit_code == 0, run.output
    ckpt = tmp_path / "run" / "motionnet.safetensors"
    assert load_checkpoint(ckpt, model="motionnet").extra["selected_by"].startswith("best val")
    summary = json.loads((tmp_path / "run" / "train_summary.json").read_text())
    assert summary["steps"] == 4 and len(summary["val_history"]) == 2
    out = tmp_path / "res.json"
    result = CliRunner().invoke(main, ["evaluate", "--model", "motionnet", "--store",
                                       str(store.path), "--checkpoint", str(ckpt),
                                       "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    motion = json.loads(out.read_text())["motion"]
    assert motion["horizon_s"] == 1.0 and motion["cells"]["fast"] == 0
    assert motion["cells"]["slow"] > 0     # 5 m/s is "slow" (<= 5 m/s)
    assert motion["zero_motion"]["slow"]["mean"] == pytest.approx(5.0, abs=0.01)


def test_motionnet_resumed_run_ends_with_the_weights_of_an_uninterrupted_one(tmp_path):
    import json
    import shutil

    from safetensors.torch import load_file

    from ogmbench.models.training import TrainingError, TrainRequest, train

    store = car_scenes_store(tmp_path / "s.zarr")
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({"arch": TINY_MOTIONNET["arch"],
                               "train": {**TINY_MOTIONNET["train"], "val_windows": 0}}))
    common = dict(model="motionnet", store=str(store.path), config=str(cfg), progress=False)
    full = train(TrainRequest(**common, out=str(tmp_path / "full")))
    part = tmp_path / "part"
    shutil.copytree(tmp_path / "full", part)
    (part / full.name).unlink()
    shutil.copy(next((part / "checkpoints").glob("*step=2.ckpt")),
                part / "checkpoints" / "last.ckpt")
    resumed = train(TrainRequest(**common, out=str(part), resume=True))
    summary = json.loads((part / "train_summary.json").read_text())
    assert summary["steps"] == 4 and summary["resumed_from_step"] == 2
    a, b = load_file(str(full)), load_file(str(resumed))
    assert a.keys() == b.keys() and all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    with pytest.raises(TrainingError, match="differs from the recorded"):
        train(TrainRequest(**common, out=str(part), resume=True, max_steps=6))


def test_the_arrow_figure_draws_the_truth_beside_each_field(tmp_path):
    from baselines.cv_agents import CvAgents
    from baselines.cv_warp import CvWarp
    from ogmbench.evaluation.evaluate import EvalConfig, evaluate
    from ogmbench.evaluation.figures import FigureError, plot_motion_fields

    store = car_scenes_store(tmp_path / "s.zarr")
    config = EvalConfig(bootstrap_resamples=10, stride=5)
    agents = tmp_path / "cv-agents.json"
    evaluate(CvAgents(grid=store.grid), store, config, out=agents, progress=False)
    warp = tmp_path / "cv-warp.json"
    evaluate(CvWarp(grid=store.grid), store, config, out=warp, progress=False)
    out = plot_motion_fields([warp, agents], tmp_path / "fields.png")
    from PIL import Image
    width, height = Image.open(out).size
    assert width > 1.5 * height   # two panels: the truth and cv-agents (cv-warp has no field)
    with pytest.raises(FigureError, match="no results file with motion metrics"):
        plot_motion_fields([warp], tmp_path / "none.png")
    # the leaderboard: motion columns for the row with a field, empty for the other
    import csv

    from ogmbench.evaluation.leaderboard import write_leaderboard
    table, md = write_leaderboard([warp, agents], tmp_path / "lb.csv")
    rows = {r["model"]: r for r in csv.DictReader(table.open())}
    assert rows["cv-warp"]["disp_err_slow_mean"] == ""
    assert float(rows["cv-agents"]["disp_err_slow_mean"]) < 0.2
    assert float(rows["cv-agents"]["zero_motion_err_slow_mean"]) == pytest.approx(5.0, abs=0.01)
    text = md.read_text()
    assert "Motion fields" in text and "| zero motion |" in text


def test_a_mirrored_batch_is_the_same_physics():
    from baselines.motionnet_train import mirrored

    aligned = torch.rand(2, 5, 8, 8)
    disp = torch.randn(2, 6, 2, 8, 8)
    batch = {"aligned": aligned, "displacement": disp, "moving": disp[:, 0, 0] > 0}
    out = mirrored(batch)
    assert torch.equal(out["aligned"][:, :, 0], aligned[:, :, 7])        # rows reversed
    assert torch.equal(out["displacement"][:, :, 0, 0], disp[:, :, 0, 7])   # dx kept
    assert torch.equal(out["displacement"][:, :, 1, 0], -disp[:, :, 1, 7])  # dy negated
    assert torch.equal(out["moving"][:, 0], batch["moving"][:, 7])


def test_the_paper_preset_builds_the_paper_width_and_runs():
    from baselines.motionnet import MotionNet
    from baselines.motionnet_train import PRESETS
    from ogmbench.config_loader import to_dict

    paper = PRESETS["paper"].arch
    assert paper.channels == (32, 64, 128, 256, 512)
    model = MotionNet(grid=GridSpec(64, 64, 0.5), **to_dict(paper)).eval()
    assert sum(p.numel() for p in model.parameters()) > 7_000_000
    with torch.no_grad():
        out = model(torch.rand(1, 5, 64, 64))
    assert out["displacement"].shape == (1, 6, 2, 64, 64)
    assert out["moving_logit"].shape == (1, 1, 64, 64)
