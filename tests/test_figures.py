"""Figures: IS-vs-horizon plot, prediction strips, and the store viewer (orientation kept)."""
from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import SceneSpec
from PIL import Image

from ogmbench.data.store import OgmStore, probability_to_uint8
from ogmbench.evaluation.evaluate import EvalConfig, evaluate
from ogmbench.evaluation.figures import (FigureError, plot_is_vs_horizon, predict_windows, visualize_scene)
from ogmbench.grid import GridSpec
from baselines.last_frame import LastFrame


@pytest.fixture
def run(make_store, tmp_path):
    store = make_store({"a": SceneSpec(frames=45)})
    path = tmp_path / "lf.json"
    evaluate(LastFrame(), store, EvalConfig(), out=path, progress=False)
    return path


def test_is_vs_horizon_png(run, tmp_path):
    out = plot_is_vs_horizon([run, run], tmp_path / "fig" / "is.png")
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size[0] > 300
    with pytest.raises(FigureError, match="must end in .png"):
        plot_is_vs_horizon([run], tmp_path / "is.jpg")


def test_prediction_strip_png_and_gif_through_the_cli(run, tmp_path):
    from ogmbench.cli.main import main
    png, gif = tmp_path / "strip.png", tmp_path / "strip.gif"
    for out in (png, gif):
        r = CliRunner().invoke(main, ["visualize", "--results", str(run), "--windows", "0,5",
                                      "--out", str(out)])
        assert r.exit_code == 0, r.output
    with Image.open(gif) as im:
        assert im.n_frames == 30  # one image per future frame
    with Image.open(png) as im:
        assert im.format == "PNG"
    r = CliRunner().invoke(main, ["visualize", "--results", str(run), "--windows", "99",
                                  "--out", str(png)])
    assert r.exit_code == 1 and "window indices [99] outside the run's 0..10" in r.output


def test_predict_windows_redraws_the_run(run):
    (p,) = predict_windows(run, [3])
    assert (p["scene"], p["start"], p["best"], p["random"]) == ("a", 3, 0, 0)
    assert p["samples"].shape == (1, 30, 32, 32)
    np.testing.assert_array_equal(p["samples"][0, 0], p["past"][-1])  # last frame, repeated


def test_store_viewer_keeps_the_grid_rule(tmp_path):
    """A point forward-left of the ego (x > 0, y > 0) is drawn at the top right of the OGM."""
    grid = GridSpec(16, 16, 1.0)
    row, col, inside = grid.cells_from_ego(np.array([[7.5], [7.5]]))
    assert inside[0] and (row[0], col[0]) == (0, 15)
    ogm = np.full((3, 16, 16), 0.0, dtype=np.float32)
    ogm[:, row[0], col[0]] = 1.0
    store = OgmStore.create(tmp_path / "s.zarr", source="synthetic-test", grid=grid)
    cam = np.zeros((3, 1, 3, 16, 16), np.uint8)
    cam[:, 0, 0] = 200  # red camera
    mp = np.zeros((3, 3, 16, 16), np.uint8)
    mp[:, 0, :, 8:] = 1  # drivable area ahead of the ego (right half of the raster)
    store.write_scene("x", ogm=probability_to_uint8(ogm), timestamp_us=np.arange(3) * 100_000,
                      ego_pose=np.tile(np.eye(4), (3, 1, 1)), split="test", camera=cam, map=mp)
    png = visualize_scene(store, "x", tmp_path / "x.png", frames=[0])
    img = np.asarray(Image.open(png).convert("RGB"))
    label, scale = 16, 2  # tiles: a 16-pixel label strip, then cells drawn 2x2
    ogm_tile = img[label:label + 16 * scale, :16 * scale]
    assert (ogm_tile[:scale, -scale:] == 0).all()  # occupied: black, top right
    assert (ogm_tile[scale:, :] == 255).all() and (ogm_tile[:, :-scale] == 255).all()
    # PNG rows are modalities (OGM, camera, map), each a label strip and a tile, 4 pixels apart
    y_cam = label + 16 * scale + 4 + label
    assert (img[y_cam:y_cam + 16 * scale, :16 * scale] == [200, 0, 0]).all()
    y_map = 2 * (label + 16 * scale + 4) + label
    map_tile = img[y_map:y_map + 16 * scale, :16 * scale]
    assert (map_tile[:, :16] == 255).all() and (map_tile[:, 16:] == [150, 150, 150]).all()
    gif = visualize_scene(store, "x", tmp_path / "x.gif")
    with Image.open(gif) as im:  # identical frames are merged by the GIF writer: 1, not 3
        assert im.n_frames == 1 and im.info["duration"] == 300


def test_visualize_cli_scene_and_usage_errors(make_store, tmp_path):
    from ogmbench.cli.main import main
    store = make_store({"a": SceneSpec(frames=12)}, camera=True, map=True)
    r = CliRunner().invoke(main, ["visualize", str(store.path), "--scene", "a", "--out",
                                  str(tmp_path / "a.gif")])
    assert r.exit_code == 0, r.output
    with Image.open(tmp_path / "a.gif") as im:
        assert im.n_frames == 12
    r = CliRunner().invoke(main, ["visualize", str(store.path), "--scene", "nope", "--out",
                                  str(tmp_path / "a.png")])
    assert r.exit_code == 1 and "no complete scene 'nope'" in r.output
    assert "Traceback" not in r.output and r.output.count("\n") == 1
    r = CliRunner().invoke(main, ["visualize", "--out", str(tmp_path / "a.png")])
    assert r.exit_code == 2 and "give either STORE --scene NAME or --results" in r.output


def test_stochastic_strip_shows_truth_best_and_random(tmp_path):
    rng = np.random.default_rng(0)
    p = {"scene": "s", "start": 0, "index": 0, "past": rng.random((5, 16, 16), np.float32),
         "truth": rng.random((30, 16, 16), np.float32),
         "samples": rng.random((4, 30, 16, 16), np.float32), "best": 2, "random": 1}
    from ogmbench.evaluation.figures import draw_prediction_strip
    gif = draw_prediction_strip([p, p], tmp_path / "s.gif")
    with Image.open(gif) as im:
        assert im.n_frames == 30
        # two windows stacked, each row truth | best | random: three 32-pixel tiles plus gaps
        assert im.size == (3 * 32 + 2 * 4, 2 * (16 + 32 + 4))
    png = draw_prediction_strip([p], tmp_path / "s.png", frames=(1, 30))
    assert Image.open(png).format == "PNG"


def test_cv_warp_runs_are_marked_by_their_inputs_and_redrawn_from_ego_poses(make_store, tmp_path):
    from baselines.cv_warp import CvWarp
    from ogmbench.evaluation.evaluate import load_results
    from ogmbench.evaluation.figures import run_label

    store = make_store({"a": SceneSpec(frames=45)})
    path = tmp_path / "cv.json"
    res = evaluate(CvWarp(store.grid), store, EvalConfig(), out=path, progress=False)
    assert run_label(load_results(path)) == "cv-warp [+ego_pose]"
    # the strip re-runs the model on the run's windows, ego poses included: same scores
    redrawn = predict_windows(path, [0, 3])
    assert [p["model"] for p in redrawn] == ["cv-warp [+ego_pose]"] * 2
    from ogmbench.evaluation import metrics
    for p, w in zip(redrawn, (0, 3)):
        is_ = metrics.image_similarity(p["samples"][0], p["truth"])
        assert is_.mean() == pytest.approx(res.per_window["IS_5->30_best"][w], rel=1e-9)
