"""10 Hz frame emission from sweeps at the sensor's rate."""
import numpy as np
from hypothesis import given, strategies as st

from ogmbench.data.build import frame_schedule


def test_20hz_sweeps_emit_every_other_sweep():
    ts = np.arange(0, 2_000_000, 50_000) + 123  # 20 Hz for 2 s
    idx = frame_schedule(ts, 100_000)
    assert idx.tolist() == list(range(0, 40, 2))


def test_jittered_sweeps_pick_the_nearest():
    ts = np.array([0, 48_000, 103_000, 149_000, 197_000, 251_000])
    assert frame_schedule(ts, 100_000).tolist() == [0, 2, 4]


def test_gap_keeps_one_frame_and_leaves_a_timestamp_gap():
    ts = np.array([0, 50_000, 100_000, 600_000, 650_000, 700_000])
    idx = frame_schedule(ts, 100_000)
    assert idx.tolist() == [0, 2, 3, 5]  # 200..500 ms all map to the sweep at 600 ms once
    assert np.diff(ts[idx]).max() == 500_000


@given(st.lists(st.integers(1, 200_000), min_size=1, max_size=60))
def test_schedule_is_sorted_unique_and_nearest(steps):
    ts = np.cumsum([0] + steps)
    idx = frame_schedule(ts, 100_000)
    assert np.all(np.diff(idx) > 0) and idx[0] == 0
    targets = np.arange(ts[0], ts[-1] + 1, 100_000)
    for t in targets:
        best = np.abs(ts - t).min()
        assert np.any(np.abs(ts[idx] - t) == best)  # each target's nearest sweep is emitted


def test_empty():
    assert frame_schedule(np.array([], dtype=np.int64), 100_000).size == 0
