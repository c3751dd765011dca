"""LOPR in the last past frame (``frame="last_past"``): the windows' frames are resampled so
that the static world stands still, and the forecast is moved back into the future ego frames."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ogmbench.data.store import OgmStore, probability_to_uint8
from ogmbench.grid import GridSpec
from lopr.autoencoder import VAE
from lopr.config import AutoencoderConfig
from lopr.data import LastPastFrameWindows, latent_stats
from lopr.latents import encode_store, load_latents

TINY_AE = dict(base_channels=4, latent_size=4, patch=1, channel_mults=(1, 2, 4, 4), blocks=1,
               full_res_blocks=False, attn_resolutions=(8,), mid_attention=True,
               disc_channels=4, disc_layers=2, disc_scales=1)
TINY_PREDICTOR = {"d_embed": 32, "d_ff": 32, "z_stoch": 8, "quadrants": 2, "n_dec": 1,
                  "n_heads": 2, "n_enc": 1}


def _wall_store(path, speed_cells: float = 1.0) -> OgmStore:
    """Ego driving straight along x at ``speed_cells`` cells a frame past a wall across the
    road; every frame ego-centric (the wall slides back), rasterised on a free background."""
    grid = GridSpec(32, 32, 1.0)
    store = OgmStore.create(path, source="synthetic-test", grid=grid)
    frames, poses = [], []
    for i in range(40):
        x = speed_cells * grid.resolution * i
        ogm = np.full(grid.shape, 0.1, np.float32)
        col = int(math.floor(30.0 - x + 16.0))  # the wall at world x = 30 m: the cell holding it
        if 0 <= col < 32:
            ogm[6:26, col] = 0.95
        frames.append(ogm)
        pose = np.eye(4)
        pose[0, 3] = x
        poses.append(pose)
    ts = 1_000_000_000 + 100_000 * np.arange(40, dtype=np.int64)
    store.write_scene("drive", ogm=probability_to_uint8(np.stack(frames)), timestamp_us=ts,
                      ego_pose=np.stack(poses), split="train")
    return store


def _wall_col(grid_p: np.ndarray) -> float:
    w = np.where(grid_p > 0.6, grid_p, 0.0)
    return float((w.sum(axis=0) * np.arange(grid_p.shape[1])).sum() / w.sum())


def test_resampled_windows_hold_the_static_world_still_and_encode_the_last_frame_as_is(tmp_path):
    store = _wall_store(tmp_path / "s.zarr")
    vae = VAE(AutoencoderConfig(in_channels=1, latent_channels=8, **TINY_AE)).eval()
    root = encode_store(store, {"ogm": vae}, "0" * 64, log=lambda *_: None)
    latents = load_latents(root, ["drive"])
    stats = latent_stats(latents, ["ogm"])
    with torch.no_grad():
        ds = LastPastFrameWindows(store, vae, latents, 5, 10, ["ogm"], stats, "edge", stride=4)
    assert len(ds) == len(range(0, 40 - 15 + 1, 4))
    checked = 0
    for i, (scene, start) in enumerate(ds.index):
        last = start + 4
        # the last past frame is its own frame: its latent is the per-frame latent
        np.testing.assert_allclose(ds.ogm[i, 4], latents[scene]["ogm"][last], atol=1e-5)
        truth = ds.truth(store, [i])[0]                       # (10, H, W) future, resampled
        stored = np.asarray(store.scene(scene).ogm[last]).astype(np.float32) / 255.0
        seen = 0
        for t in range(10):
            in_view = [(np.asarray(store.scene(scene).ogm[j]) > 150).any() for j in (last, last + 1 + t)]
            if all(in_view):  # the wall is in view of both frames
                assert abs(_wall_col(truth[t]) - _wall_col(stored)) < 0.5, (start, t)
                seen += 1
        checked += seen
    assert checked >= 20  # the wall was compared in that many (window, frame) pairs
    batch = ds[[0, 1]]
    assert batch["past"]["ogm"].shape == (2, 5, 8, 4, 4) and batch["future"].shape == (2, 10, 8, 4, 4)


@pytest.mark.parametrize("speed", [1.0, 1.5])
def test_seen_cells_are_those_each_future_frame_covers_and_batches_carry_them(tmp_path, speed):
    """The ego drives ``speed`` cells a frame along +x: future frame t (1-based) covers the
    last past frame's columns c >= speed * t (those behind it are out of its view; at 1.5 a
    cell half a cell outside is interpolated with the outside, so it is not seen)."""
    store = _wall_store(tmp_path / "s.zarr", speed_cells=speed)
    vae = VAE(AutoencoderConfig(in_channels=1, latent_channels=8, **TINY_AE)).eval()
    root = encode_store(store, {"ogm": vae}, "0" * 64, log=lambda *_: None)
    latents = load_latents(root, ["drive"])
    with torch.no_grad():
        ds = LastPastFrameWindows(store, vae, latents, 5, 6, ["ogm"], latent_stats(latents, ["ogm"]),
                                  "edge", stride=7)
    seen = ds.seen([0, 1])
    assert seen.shape == (2, 6, 32, 32) and seen.dtype == bool
    cols = np.arange(32)
    for t in range(1, 7):
        want = np.broadcast_to(cols >= speed * t, (2, 32, 32))
        np.testing.assert_array_equal(seen[:, t - 1], want, err_msg=f"frame {t}")
    assert "truth" not in ds[[0]]
    batch = ds.with_truth()[[1, 0]]
    np.testing.assert_array_equal(batch["seen"].numpy(), seen[::-1])
    np.testing.assert_array_equal(batch["truth"].numpy(), ds.truth(store, [1, 0]))


def _model(frame: str, **kw):
    """lopr-det (tiny), under ``frame`` (the shared protocol path of ``ogmbench.models.frames``)."""
    from ogmbench.models.registry import create_forecaster
    torch.manual_seed(0)
    ae = dict(in_channels=1, latent_channels=8, **TINY_AE)
    return create_forecaster("lopr-det", grid=GridSpec(32, 32, 1.0), ogm_autoencoder=ae,
                             predictor={**TINY_PREDICTOR, "inputs": ["ogm"]}, frame=frame,
                             **kw).eval()


def test_standing_ego_gives_the_paper_frame_forecast_and_moving_ego_moves_it():
    ego, mc = _model("ego"), _model("last_past")
    mc.load_state_dict(ego.state_dict())
    assert ego.inputs == ("ogm",) and mc.inputs == ("ogm", "ego_pose")
    rng = np.random.default_rng(0)
    ogm = torch.from_numpy(rng.random((2, 5, 32, 32), dtype=np.float32))
    ts = (torch.arange(5, dtype=torch.int64) * 100_000).repeat(2, 1)
    standing = {"ogm": ogm, "ego_pose": torch.zeros(2, 5, 3), "timestamp_us": ts}
    torch.testing.assert_close(mc.predict(standing, 6), ego.predict(standing, 6))
    # driving 1 cell a frame along x: the past frames move into the last one and frame t of the
    # forecast is the last-past-frame forecast moved t cells back (whole cells: exact)
    moving = dict(standing, ego_pose=torch.tensor([[-1.0 * (4 - i), 0.0, 0.0] for i in range(5)]
                                                  ).repeat(2, 1, 1))
    inside = mc.model_batch(moving)["ogm"]
    torch.testing.assert_close(inside[:, -1], ogm[:, -1])
    torch.testing.assert_close(inside[:, 0, :, :28], ogm[:, 0, :, 4:])  # 4 frames back: 4 cells
    fixed = torch.from_numpy(rng.random((2, 1, 6, 32, 32), dtype=np.float32))
    moved = mc.finish(fixed, moving, 1, 1.0)
    for t in range(1, 7):
        torch.testing.assert_close(moved[:, 0, t - 1, :, :32 - t], fixed[:, 0, t - 1, :, t:])
        # edge fill: the columns that came into view repeat the last column
        torch.testing.assert_close(moved[:, 0, t - 1, :, 32 - t:],
                                   fixed[:, 0, t - 1, :, -1:].expand(-1, -1, t))
    pred = mc.predict(moving, 6)
    assert pred.shape == (2, 1, 6, 32, 32) and 0.0 <= float(pred.min()) <= float(pred.max()) <= 1.0
