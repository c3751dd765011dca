"""Window dataset: gaps, splits, order, contents, past-only modalities and ego poses."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import SceneSpec
from torch.utils.data import BatchSampler, DataLoader, RandomSampler, SequentialSampler

from ogmbench.data.store import StoreError, probability_to_uint8, uint8_to_probability
from ogmbench.grid import GridSpec
from ogmbench.models.windows import (WindowConfig, WindowDataset, WindowError, gap_free_runs,
                                     window_starts)


def test_gap_free_runs_split_at_irregular_steps():
    ts = np.array([0, 100, 210, 300, 700, 800, 900, 1000, 1180]) * 1000
    # 110 ms and 90 ms steps are within the 25 ms tolerance; 400 ms and 180 ms are gaps.
    assert gap_free_runs(ts, 25_000) == [(0, 4), (4, 8), (8, 9)]
    assert gap_free_runs(np.zeros(0, dtype=np.int64)) == []


def test_window_starts_respect_stride_and_gaps():
    ts = np.arange(50) * 100_000
    cfg = WindowConfig(past=5, future=30)
    assert window_starts(ts, cfg).tolist() == list(range(16))
    assert window_starts(ts, WindowConfig(past=5, future=30, stride=5)).tolist() == [0, 5, 10, 15]
    gapped = ts.copy()
    gapped[20:] += 500_000  # gap between frames 19 and 20: runs of 20 and 30 frames
    assert window_starts(gapped, WindowConfig(past=5, future=10)).tolist() == \
        list(range(0, 6)) + list(range(20, 36))


def test_windows_never_span_a_gap_and_stay_in_one_scene(make_store):
    store = make_store({"a": SceneSpec(frames=80, gaps_after=(30,), jitter_us=8_000),
                        "b": SceneSpec(frames=40), "c": SceneSpec(frames=20)})
    ds = WindowDataset(store, "test", WindowConfig(past=5, future=10))
    scenes = set()
    for i in range(len(ds)):
        item = ds[i]
        ts = np.concatenate([item["past"]["timestamp_us"], item["future"]["timestamp_us"]])
        steps = np.diff(ts)
        assert np.all(np.abs(steps - 100_000) <= 25_000), (item["scene"], item["start"])
        scenes.add(item["scene"])
        full = np.asarray(store.scene(item["scene"]).timestamp_us[:])
        assert np.array_equal(ts, full[item["start"]: item["start"] + 15])
    # a: runs of 31 and 49 frames -> 17 + 35 windows; b: 26; c: 6.
    assert len(ds) == 17 + 35 + 26 + 6
    assert scenes == {"a", "b", "c"}


def test_order_is_deterministic_and_sorted(make_store):
    store = make_store({"z": SceneSpec(frames=40), "m": SceneSpec(frames=40),
                        "a": SceneSpec(frames=40)})
    one = WindowDataset(store, "test", WindowConfig(past=5, future=30, stride=2)).windows()
    two = WindowDataset(store.path, "test", WindowConfig(past=5, future=30, stride=2)).windows()
    assert one == two
    assert one == sorted(one)
    assert one[0] == ("a", 0) and one[-1] == ("z", 4)


def test_item_contents_match_the_store(make_store):
    store = make_store({"a": SceneSpec(frames=60)}, grid=GridSpec(16, 16, 1.0))
    ds = WindowDataset(store, "test", WindowConfig(past=5, future=30, stride=7))
    raw = np.asarray(store.scene("a").ogm[:])
    for i in range(len(ds)):
        item = ds[i]
        s = item["start"]
        assert item["past"]["ogm"].dtype == np.float32
        assert item["past"]["ogm"].shape == (5, 16, 16)
        assert item["future"]["ogm"].shape == (30, 16, 16)
        np.testing.assert_array_equal(item["past"]["ogm"], uint8_to_probability(raw[s:s + 5]))
        np.testing.assert_array_equal(item["future"]["ogm"], uint8_to_probability(raw[s + 5:s + 35]))
    # the chunk cache crosses 16-frame chunk edges correctly: start 7 spans chunks 0..2
    assert ds[1]["start"] == 7


def test_batches_equal_stacked_items(make_store):
    store = make_store({"a": SceneSpec(frames=50), "b": SceneSpec(frames=40)}, camera=True)
    ds = WindowDataset(store, "test", WindowConfig(past=5, future=20, camera=True))
    picks = [0, 7, 30, 36]
    batch = ds[picks]
    assert batch["scene"] == [ds[i]["scene"] for i in picks] == ["a", "a", "b", "b"]
    assert batch["start"].tolist() == [0, 7, 4, 10] and batch["index"].tolist() == picks
    for part in ("past", "future"):
        for key, value in batch[part].items():
            assert value.shape[0] == 4
            np.testing.assert_array_equal(value, np.stack([ds[i][part][key] for i in picks]))
    with pytest.raises(IndexError):
        ds[[0, len(ds)]]


def test_camera_and_map_are_past_frames_only(make_store):
    store = make_store({"a": SceneSpec(frames=50)}, camera=True, map=True)
    ds = WindowDataset(store, "test", WindowConfig(past=5, future=30, camera=True, map=True))
    for i in range(len(ds)):
        item = ds[i]
        s = item["start"]
        assert set(item["past"]) == {"ogm", "timestamp_us", "camera", "map"}
        assert set(item["future"]) == {"ogm", "timestamp_us"}  # nothing else from the future
        # pixel values encode the frame index: exactly the past frames, never a future one
        assert item["past"]["camera"][:, 0, 0, 0, 0].tolist() == list(range(s, s + 5))
        assert item["past"]["map"][:, 0, 0, 0].tolist() == list(range(s, s + 5))
    plain = WindowDataset(store, "test", WindowConfig())
    assert set(plain[0]["past"]) == {"ogm", "timestamp_us"}


def test_asking_for_a_missing_modality_is_an_error(make_store):
    store = make_store({"a": SceneSpec(frames=50)})
    with pytest.raises(StoreError, match="no camera"):
        WindowDataset(store, "test", WindowConfig(camera=True))


def test_split_filter_and_missing_split(make_store):
    store = make_store({"a": SceneSpec(frames=40, split="train"),
                        "b": SceneSpec(frames=40, split="test")})
    assert {s for s, _ in WindowDataset(store, "train").windows()} == {"a"}
    assert {s for s, _ in WindowDataset(store, "test").windows()} == {"b"}
    with pytest.raises(StoreError, match=r"no complete scene of split 'val'.*test \(1\), train \(1\)"):
        WindowDataset(store, "val")


def test_incomplete_scenes_are_ignored(make_store):
    store = make_store({"a": SceneSpec(frames=40), "b": SceneSpec(frames=40)})
    store.root["scenes"]["b"].attrs["complete"] = False  # as a crash mid-scene leaves it
    assert {s for s, _ in WindowDataset(store, "test").windows()} == {"a"}


def test_too_short_scenes_and_max_windows(make_store):
    store = make_store({"a": SceneSpec(frames=20)})
    with pytest.raises(WindowError, match="no window of 5\\+30"):
        WindowDataset(store, "test", WindowConfig())
    assert len(WindowDataset(store, "test", WindowConfig(past=5, future=5), max_windows=3)) == 3


def test_dataloader_workers_give_the_same_batches(make_store):
    store = make_store({"a": SceneSpec(frames=45), "b": SceneSpec(frames=45)})
    ds = WindowDataset(store, "test", WindowConfig(past=5, future=15, stride=3))
    serial = list(DataLoader(ds, batch_size=4))  # torch's default collate of single items
    sampler = BatchSampler(SequentialSampler(ds), 4, drop_last=False)
    parallel = list(DataLoader(ds, batch_size=None, sampler=sampler, num_workers=2))
    assert len(serial) == len(parallel) == 5  # 2 scenes x 9 windows, 4 a batch
    for a, b in zip(serial, parallel):
        assert a["scene"] == b["scene"]
        assert torch.equal(a["start"], b["start"])
        assert torch.equal(a["past"]["ogm"], b["past"]["ogm"])
        assert torch.equal(a["future"]["ogm"], b["future"]["ogm"])


def test_shuffled_and_cache_starved_reads_give_the_same_windows(make_store):
    """Full-size grids through a DataLoader, sequential, shuffled, and shuffled with a 4-chunk
    cache (almost every read misses): the same windows with the same contents. (Throughput is
    measured by ``ogmbench bench evaluation``, not asserted here.)"""
    store = make_store({f"s{i}": SceneSpec(frames=60) for i in range(2)}, grid=GridSpec())

    def read(shuffle: bool, cache_bytes: int = 1 << 30) -> dict:
        ds = WindowDataset(store, "test", WindowConfig.for_training(), cache_bytes=cache_bytes)
        order = (RandomSampler(ds, generator=torch.Generator().manual_seed(0)) if shuffle
                 else SequentialSampler(ds))
        loader = DataLoader(ds, batch_size=None, sampler=BatchSampler(order, 16, False))
        out = {}
        for batch in loader:
            for j, i in enumerate(batch["index"].tolist()):
                out[i] = (batch["past"]["ogm"][j].numpy(), batch["future"]["ogm"][j].numpy())
        return out

    seq, rnd, starved = read(False), read(True), read(True, cache_bytes=4 * 16 * 128 * 128)
    assert sorted(seq) == sorted(rnd) == sorted(starved) == list(range(2 * (60 - 20 + 1)))
    for i in seq:
        for a, b, c in zip(seq[i], rnd[i], starved[i]):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(a, c)


def test_ego_pose_is_past_only_and_in_the_last_past_frame(make_store):
    """``ego_pose`` rows are the past poses seen from the last past pose: checked against the
    4x4 inverse of the store's poses, frame by frame; read only when asked."""
    from ogmbench.grid import invert_transform, yaw_of

    store = make_store({"a": SceneSpec(frames=50)})
    rng = np.random.default_rng(3)
    poses = np.tile(np.eye(4), (50, 1, 1))
    yaw = np.cumsum(rng.uniform(-0.1, 0.1, 50))
    poses[:, 0, 0], poses[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
    poses[:, 1, 0], poses[:, 1, 1] = np.sin(yaw), np.cos(yaw)
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 1, (50, 3)), axis=0)
    store.root["scenes"]["a"]["ego_pose"][:] = poses
    ds = WindowDataset(store, "test", WindowConfig(past=5, future=30, ego_pose=True, stride=3))
    for i in range(len(ds)):
        item = ds[i]
        s = item["start"]
        got = item["past"]["ego_pose"]
        assert got.shape == (5, 3) and got.dtype == np.float32
        assert "ego_pose" not in item["future"]
        last = invert_transform(poses[s + 4])
        for j in range(5):
            rel = last @ poses[s + j]
            np.testing.assert_allclose(got[j], [rel[0, 3], rel[1, 3], yaw_of(rel)], atol=1e-5)
        assert np.all(got[-1] == 0.0)
    assert "ego_pose" not in WindowDataset(store, "test", WindowConfig())[0]["past"]
    batch = ds[[0, 1]]
    assert batch["past"]["ego_pose"].shape == (2, 5, 3)


def test_uint8_round_trip_of_window_values(make_store):
    store = make_store({"a": SceneSpec(frames=40)})
    item = WindowDataset(store, "test", WindowConfig())[0]
    np.testing.assert_array_equal(probability_to_uint8(item["past"]["ogm"]),
                                  np.asarray(store.scene("a").ogm[0:5]))


def test_future_in_the_store_encoding_is_the_stored_bytes_and_decodes_to_the_float_future(
        make_store):
    store = make_store({"a": SceneSpec(frames=45)})
    as_float = WindowDataset(store, "test", WindowConfig()).read_batch([0, 3])
    as_uint8 = WindowDataset(store, "test", WindowConfig(future_uint8=True)).read_batch([0, 3])
    raw = as_uint8["future"]["ogm"]
    assert raw.dtype == np.uint8 and as_float["future"]["ogm"].dtype == np.float32
    np.testing.assert_array_equal(raw[1], np.asarray(store.scene("a").ogm[8:38]))
    np.testing.assert_array_equal(raw.astype(np.float32) / np.float32(255),
                                  as_float["future"]["ogm"])
    np.testing.assert_array_equal(as_uint8["past"]["ogm"], as_float["past"]["ogm"])
