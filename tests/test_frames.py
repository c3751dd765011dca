"""The forecasting protocol every model gets (``ogmbench.models.frames``): the frame path checked
against an independent warp, the speed samples, calibration on val only, and the trainers'
last-past-frame windows."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.ndimage import map_coordinates

from ogmbench.data.store import OgmStore, probability_to_uint8
from ogmbench.evaluation import evaluate as evaluate_module
from ogmbench.evaluation.calibrate import CalibrationError, calibrate, sweep_sharpness
from ogmbench.evaluation.evaluate import EvalConfig, choose_protocol, evaluate
from ogmbench.grid import GridSpec
from ogmbench.models.ego_motion import future_poses
from ogmbench.models.frames import (PROTOCOLS, ForecastProtocol, LastPastFrameBatches,
                                    ProtocolForecaster, describe_protocol, split_config)
from ogmbench.models.registry import ForecasterError, create_forecaster, load_checkpoint
from ogmbench.models.windows import WindowConfig, WindowDataset

GRID = GridSpec(32, 32, 0.5)


def _curving_store(path, splits=("val", "test")) -> OgmStore:
    """Scenes whose ego drives an arc (speed and yaw rate change), past blobs and a wall, so
    a frame error shows."""
    from conftest import synthetic_ogm

    store = OgmStore.create(path, source="synthetic-test", grid=GRID)
    rng = np.random.default_rng(3)
    for i, split in enumerate(splits):
        t = 45
        yaw = np.cumsum(np.linspace(0.02, 0.06, t)) * (1 if i % 2 == 0 else -1)
        speed = np.linspace(0.4, 0.9, t)  # metres per frame
        x = np.cumsum(speed * np.cos(yaw))
        y = np.cumsum(speed * np.sin(yaw))
        pose = np.tile(np.eye(4), (t, 1, 1))
        pose[:, 0, 0], pose[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
        pose[:, 1, 0], pose[:, 1, 1] = np.sin(yaw), np.cos(yaw)
        pose[:, 0, 3], pose[:, 1, 3] = x, y
        ts = 1_000_000_000 * (i + 1) + 100_000 * np.arange(t, dtype=np.int64)
        store.write_scene(f"{split}-scene", ogm=probability_to_uint8(synthetic_ogm(t, GRID, rng)),
                          timestamp_us=ts, ego_pose=pose, split=split)
    return store


def _oracle_resample(frame: np.ndarray, target_from_source: np.ndarray) -> np.ndarray:
    """Independent bilinear resampling (scipy): the value at each target cell centre is
    ``frame`` read where that centre lies in the source frame, the edge cell outside it.

    :param target_from_source: <4, 4> pose of the SOURCE frame in the TARGET frame, so a target
        point q lies at inv(T) q in the source."""
    h, w = frame.shape
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    x = (cols - (w / 2 - 0.5)) * GRID.resolution
    y = ((h / 2 - 0.5) - rows) * GRID.resolution
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(x.size), np.ones(x.size)])
    src = np.linalg.inv(target_from_source) @ pts
    src_col = src[0] / GRID.resolution + (w / 2 - 0.5)
    src_row = (h / 2 - 0.5) - src[1] / GRID.resolution
    return map_coordinates(frame.astype(np.float64), [src_row, src_col], order=1,
                           mode="nearest").reshape(h, w)


def _planar(x: float, y: float, yaw: float) -> np.ndarray:
    m = np.eye(4)
    m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    m[:2, 3] = x, y
    return m


class _Spy(torch.nn.Module):
    """A grid-space baseline that keeps what it was given and returns a fixed pattern."""

    name, stochastic, inputs = "spy", False, ("ogm",)

    def __init__(self):
        super().__init__()
        self.seen: list[dict] = []
        self.returned: list[torch.Tensor] = []

    def predict(self, batch, horizon, num_samples=1):
        self.seen.append({k: v.clone() for k, v in batch.items()})
        b, p, h, w = batch["ogm"].shape
        ramp = torch.linspace(0.0, 1.0, w).expand(h, w)          # a pattern that shows a move
        out = (0.5 * batch["ogm"][:, -1:, None] + 0.5 * ramp).expand(b, 1, horizon, h, w)
        self.returned.append(out.clone())
        return out.contiguous()


def test_a_last_past_baseline_gets_resampled_past_grids_and_its_frames_are_moved_into_the_future_ego_frames(
        tmp_path, monkeypatch):
    store = _curving_store(tmp_path / "s.zarr")
    spy = _Spy()
    model = ProtocolForecaster(spy, ForecastProtocol(frame="last_past", fill="edge",
                                                     speed_scales=(0.8, 1.2)), GRID)
    scored = []
    real = evaluate_module.score_frames

    def capture(pred, truth, config, **kwargs):
        scored.append(np.array(pred))
        return real(pred, truth, config, **kwargs)

    monkeypatch.setattr(evaluate_module, "score_frames", capture)
    cfg = EvalConfig(split="test", stride=13, future=10, samples=2, agent_metrics=False,
                     is_horizons=(5, 10), acc_frame=10, batch_size=4)
    results = evaluate(model, store, cfg, progress=False)
    assert results.model.forecast_protocol["frame"] == "last_past"
    assert results.protocol.K == 2      # a deterministic model, two ego speeds: best of 2

    ds = WindowDataset(store, "test", WindowConfig(past=5, future=10, stride=13, ego_pose=True))
    assert sum(len(s["ogm"]) for s in spy.seen) == len(ds) >= 2
    seen = torch.cat([s["ogm"] for s in spy.seen]).numpy()
    returned = torch.cat(spy.returned).numpy()
    moved = np.concatenate(scored)
    scene = store.scene("test-scene")
    stored = np.asarray(scene.ogm[:]).astype(np.float32) / 255.0
    pose = np.asarray(scene.ego_pose[:], np.float64)
    stamps = np.asarray(scene.timestamp_us[:])
    for i, (_, start) in enumerate(ds.windows()):
        last = start + 4
        assert "ego_pose" not in spy.seen[0]     # the model did not ask for the poses
        for t in range(5):   # past frame t in the last past frame: G_last^-1 G_t
            want = _oracle_resample(stored[start + t], np.linalg.inv(pose[last]) @ pose[start + t])
            assert np.abs(seen[i, t] - want).mean() < 4e-3 and np.abs(seen[i, t] - want).max() < 0.05
        past = ds[i]["past"]
        for k, scale in enumerate((0.8, 1.2)):
            ego = future_poses(past["ego_pose"].astype(np.float64), stamps[start:start + 5],
                               0.1 * scale * np.arange(1, 11), "cv")
            for t in (0, 4, 9):   # returned frame t (last past frame) -> future ego frame t
                want = _oracle_resample(returned[i, 0, t], np.linalg.inv(_planar(*ego[t])))
                diff = np.abs(moved[i, k, t] - want)
                assert diff.mean() < 4e-3 and diff.max() < 0.05, (i, k, t)
        assert not np.allclose(moved[i, 0], moved[i, 1])   # the two speeds differ


def test_last_frame_under_the_compensated_frame_is_cv_warp_with_edge_fill(tmp_path):
    store = _curving_store(tmp_path / "s.zarr", splits=("test",))
    ds = WindowDataset(store, "test", WindowConfig(past=5, future=12, stride=7, ego_pose=True))
    batch = {k: torch.from_numpy(v) for k, v in ds.read_batch(range(len(ds)))["past"].items()}
    framed = create_forecaster("last-frame", grid=GRID, frame="last_past", fill="edge")
    cv = create_forecaster("cv-warp", grid=GRID, motion="cv", fill="edge")
    assert cv.fill == "edge"        # a field the constructor takes stays the model's
    assert torch.equal(framed.predict(batch, 12, 1), cv.predict(batch, 12, 1))


def test_protocol_fields_are_checked_and_described():
    _, protocol = split_config({"frame": "last_past", "speed_scales": [0.9, 1.1],
                                "sharpness": 1.5, "sharpness_end": 4.0, "hid": 3})
    assert protocol.name == "compensated" and protocol.calibration == "line"
    assert ForecastProtocol(sharpness=2.0).calibration == "constant"
    for bad in ({"frame": "world"}, {"speed_scales": [0.0]}, {"sharpness": 0.0},
                {"speed_scales": [0.9, 1.1]}):   # speeds need the last past frame
        with pytest.raises(ForecasterError):
            create_forecaster("last-frame", **bad)
    with pytest.raises(ForecasterError, match="twice"):    # cv-warp moves its own forecast
        create_forecaster("cv-warp", frame="last_past")
    lf = create_forecaster("last-frame", **PROTOCOLS["compensated"].to_config())
    assert lf.stochastic and describe_protocol(lf)["samples_vary"] == "ego speed"
    assert describe_protocol(create_forecaster("cv-warp"))["frame"] == "own"
    assert describe_protocol(create_forecaster("last-frame"))["name"] == "paper"
    assert ForecastProtocol(fill="unknown", ego_motion="ctrv").name == "paper"   # ego frame
    assert ForecastProtocol(frame="last_past", ego_motion="ctrv").name == "custom"
    for bad in ({"speed_scales": "fast"}, {"speed_scales": [1, "a"]}, {"speed_scales": 1.2}):
        with pytest.raises(ForecasterError, match="speed_scales"):
            create_forecaster("last-frame", frame="last_past", **bad)
    with pytest.raises(ForecasterError, match="--checkpoint"):
        choose_protocol("last-frame", "compensated", checkpoint="x.safetensors")
    assert choose_protocol("last-frame", "compensated")[1]["frame"] == "last_past"


def test_fewer_samples_than_speeds_spread_over_the_prior():
    from ogmbench.models.frames import SPEED_PRIOR, sample_speeds
    assert sample_speeds(SPEED_PRIOR, 10) == list(SPEED_PRIOR)
    assert sample_speeds((0.8, 1.2), 3) == [0.8, 1.2, 0.8]
    two = sample_speeds(SPEED_PRIOR, 2)
    assert two[0] < 1.0 < two[1]                     # not the two slowest
    assert 0.9 < sample_speeds(SPEED_PRIOR, 1)[0] < 1.0


def test_calibration_reads_val_only(tmp_path, monkeypatch):
    store = _curving_store(tmp_path / "s.zarr")
    model = ProtocolForecaster(create_forecaster("last-frame"), ForecastProtocol(), GRID)
    cfg = EvalConfig(split="val", stride=10, future=10, samples=1, agent_metrics=False,
                     is_horizons=(5, 10), acc_frame=10)
    rows = sweep_sharpness(model, store, cfg, [1.0, 3.0, (1.0, 4.0)])
    assert [r["sharpness"] for r in rows] == [1.0, 3.0, 1.0] and rows[0]["windows"] >= 1
    with pytest.raises(CalibrationError, match="val only"):
        sweep_sharpness(model, store, EvalConfig(split="test", future=10, is_horizons=(10,),
                                                 acc_frame=10), [1.0])
    # a loader that hands it a test window: the sweep stops at that window
    from ogmbench.evaluation import calibrate as calibrate_module
    real = calibrate_module.make_loader
    monkeypatch.setattr(calibrate_module, "make_loader",
                        lambda m, s, c: real(m, s, EvalConfig(**{**c.__dict__, "split": "test"})))
    with pytest.raises(CalibrationError, match="test-scene"):
        sweep_sharpness(model, store, cfg, [1.0])


def test_calibrate_writes_the_val_choice_and_the_evaluator_scores_it(tmp_path):
    store = _curving_store(tmp_path / "s.zarr")
    out = tmp_path / "lf.safetensors"
    cfg = EvalConfig(split="val", stride=10, future=10, samples=2, agent_metrics=False,
                     is_horizons=(5, 10), acc_frame=10)
    record = calibrate("last-frame", store.path, out, protocol="compensated",
                       candidates=[1.0, 4.0], config=cfg)
    ckpt = load_checkpoint(out, model="last-frame")
    key = "IS_5->10"
    best = min(record["sweep"], key=lambda r: r[key])
    assert record["protocol"] == "compensated" and record["split"] == "val"
    assert ckpt.config["frame"] == "last_past" and ckpt.config.get("sharpness", 1.0) == \
        best["sharpness"]
    model, _ = evaluate_module.load_forecaster("last-frame", grid=GRID, checkpoint=out)
    res = evaluate(model, store, cfg, progress=False)
    assert res.metrics.best_of_k.IS[key].mean == pytest.approx(best[key], rel=1e-9)
    with pytest.raises(Exception, match="is one of the run's inputs"):   # never over its input
        calibrate("last-frame", store.path, out, checkpoint=out, config=cfg)


def test_a_calibration_that_chose_no_sharpening_is_named_so_in_results_and_leaderboard(tmp_path):
    from ogmbench.evaluation.leaderboard import protocol_columns

    store = _curving_store(tmp_path / "s.zarr")
    cfg = EvalConfig(split="val", stride=10, future=10, samples=2, agent_metrics=False,
                     is_horizons=(5, 10), acc_frame=10)
    calibrated = tmp_path / "lf.safetensors"
    record = calibrate("last-frame", store.path, calibrated, protocol="compensated",
                       candidates=[1.0], config=cfg)
    runs = {}
    for name, checkpoint in (("calibrated", calibrated), ("plain", None)):
        model, ckpt = evaluate_module.load_forecaster(
            "last-frame", grid=GRID, checkpoint=checkpoint,
            **({} if checkpoint else {"frame": "last_past"}))
        runs[name] = evaluate_module.build_results(
            model, store, *_scored_run(model, store, cfg), cfg, checkpoint=ckpt)
    on = runs["calibrated"].model.forecast_protocol["calibrated_on"]
    assert on["split"] == "val" and on["criterion"] == record["criterion"] == "IS_5->10"
    assert protocol_columns(runs["calibrated"])["calibration"] == "none (chosen on val)"
    assert "calibrated_on" not in runs["plain"].model.forecast_protocol
    assert protocol_columns(runs["plain"])["calibration"] == "none"


def test_a_calibration_record_whose_choice_is_not_applied_says_nothing_of_the_run(tmp_path):
    """A checkpoint can carry a calibration record from before its protocol changed (LOPR's
    paper-protocol checkpoints: sharpness 8 chosen, none applied): the run then reads ``none``."""
    from ogmbench.evaluation.leaderboard import protocol_columns
    from ogmbench.models.registry import load_checkpoint, save_checkpoint

    store = _curving_store(tmp_path / "s.zarr")
    cfg = EvalConfig(split="val", stride=10, future=10, samples=2, agent_metrics=False,
                     is_horizons=(5, 10), acc_frame=10)
    calibrated = tmp_path / "lf.safetensors"
    calibrate("last-frame", store.path, calibrated, protocol="compensated", candidates=[1.0],
              config=cfg)
    ckpt = load_checkpoint(calibrated)
    stale = tmp_path / "stale.safetensors"
    model, _ = evaluate_module.load_forecaster("last-frame", grid=GRID, checkpoint=calibrated)
    record = {**ckpt.extra["calibration"], "chosen": 8.0}   # not what its config applies
    save_checkpoint(stale, getattr(model, "model", model), store.grid, config=ckpt.config,
                    extra={**ckpt.extra, "calibration": record})
    for path, on in ((calibrated, True), (stale, False)):
        model, ck = evaluate_module.load_forecaster("last-frame", grid=GRID, checkpoint=path)
        run = evaluate_module.build_results(model, store, *_scored_run(model, store, cfg), cfg,
                                            checkpoint=ck)
        assert ("calibrated_on" in run.model.forecast_protocol) is on
        assert protocol_columns(run)["calibration"] == ("none (chosen on val)" if on else "none")


def _scored_run(model, store, cfg):
    dataset, loader = evaluate_module.make_loader(model, store, cfg)
    return dataset, evaluate_module.score_batches(model, loader, len(dataset), store.grid.shape,
                                                  cfg, progress=False)


def test_training_windows_in_the_last_past_frame_follow_the_true_poses(tmp_path):
    store = _curving_store(tmp_path / "s.zarr", splits=("train",))
    ds = WindowDataset(store, "train", WindowConfig(past=5, future=8, stride=9, ego_pose=True))
    batch = LastPastFrameBatches(ds, "edge")[[0, 2]]
    scene = store.scene("train-scene")
    stored = np.asarray(scene.ogm[:]).astype(np.float32) / 255.0
    pose = np.asarray(scene.ego_pose[:], np.float64)
    for j, start in enumerate(batch["start"].tolist()):
        last = start + 4
        for t in (0, 3, 7):
            frame = start + 5 + t
            want = _oracle_resample(stored[frame], np.linalg.inv(pose[last]) @ pose[frame])
            diff = np.abs(batch["future"]["ogm"][j, t] - want)
            assert diff.mean() < 4e-3 and diff.max() < 0.05
        seen = batch["future"]["seen"][j]
        assert seen[0].mean() > seen[-1].mean() > 0.5 and not seen[-1].all()
