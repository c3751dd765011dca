"""Pedestrians pass each other: no deadlocks, no overlaps, the freeze detector itself."""
import numpy as np
import pytest
from shapely.geometry import Polygon

from ogmbench.data.sim.agents import (BLOCK_FIXED, BLOCK_NONE, DT, AgentSpec, Trajectories,
                                      pedestrian_freezes)
from ogmbench.data.sim.geometry import rect_polygon
from ogmbench.data.sim.scene import make_scene


def _ped():
    return AgentSpec("pedestrian", 0.6, 0.6, 1.7, 1.2, 0.8, 1.5, 0.6, 0.5, (1, 2, 3))


def _traj(blocker_of, seconds=5.0, moving=False):
    T = int(round(seconds / DT)) + 1
    pose = np.zeros((T, 3, 3))
    pose[:, :, 0] = np.arange(3)[None]
    if moving:
        pose[:, 0, 1] = np.arange(T) * 0.05
    blocker = np.tile(np.array(blocker_of, np.int64), (T, 1))
    return Trajectories(np.arange(T) * DT, pose, np.zeros((T, 3)), np.ones((T, 3), bool), [_ped()] * 3,
                        extra={"blocker": blocker})


def test_freeze_detector_oracle():
    # 0 and 1 block each other for 5 s: both frozen; 2 waits at a curb: not frozen
    fr = _traj([1, 0, BLOCK_FIXED])
    assert sorted(i for i, _, _ in pedestrian_freezes(fr)) == [0, 1]
    # a queue ending at a curb is no freeze; neither is a cycle of someone who moves
    assert pedestrian_freezes(_traj([1, 2, BLOCK_FIXED])) == []
    assert [i for i, _, _ in pedestrian_freezes(_traj([1, 0, BLOCK_NONE], moving=True))] == [1]
    # shorter than min_seconds: none
    assert pedestrian_freezes(_traj([1, 0, BLOCK_NONE], seconds=2.0)) == []


def _assert_no_overlap(tr):
    sizes = tr.sizes()
    for k in range(0, len(tr.time), 2):
        idx = np.where(tr.present[k])[0]
        xy = tr.pose[k, idx, :2]
        r = 0.5 * np.hypot(sizes[idx, 0], sizes[idx, 1])
        d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
        for a, b in np.argwhere(np.triu(d < r[:, None] + r[None], 1)):
            pa = Polygon(rect_polygon(*tr.pose[k, idx[a], :2], sizes[idx[a], 0], sizes[idx[a], 1], tr.pose[k, idx[a], 2]))
            pb = Polygon(rect_polygon(*tr.pose[k, idx[b], :2], sizes[idx[b], 0], sizes[idx[b], 1], tr.pose[k, idx[b], 2]))
            assert pa.intersection(pb).area < 1e-6, (k, idx[a], idx[b])


# seeds 12, 13 and 15 froze pedestrian pairs before sidestepping existed (docs/simulator.md)
@pytest.mark.parametrize("seed", [12, 13, 15])
def test_pedestrians_that_froze_now_pass(seed):
    tr = make_scene(seed, 0, 20.0).traj
    assert pedestrian_freezes(tr) == []
    assert tr.guard_events == 0
    _assert_no_overlap(tr)
    # somebody actually stepped aside (the sidestep moved a box off its path)
    assert tr.extra["sidesteps"] > 0


@pytest.mark.slow   # about 10 min on the 2-core development machine
def test_no_frozen_pedestrians_over_50_seeds():
    for seed in range(50):
        tr = make_scene(seed, 0, 20.0).traj
        assert pedestrian_freezes(tr) == [], seed
        assert tr.guard_events == 0, seed
        _assert_no_overlap(tr)
