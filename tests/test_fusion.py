"""Temporal fusion: Dempster-Shafer rule, decay, SE(2) warp, log-odds and single-scan modes."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.ndimage import map_coordinates

from ogmbench.data.fusion import (FusionParams, OccupancyFilter, dempster_shafer_update,
                                  grid_affine, warp_bilinear)
from ogmbench.data.raycast import FREE, OCCUPIED, UNKNOWN
from ogmbench.grid import GridSpec, transform_matrix

GRID = GridSpec()
states = st.integers(0, 2 ** 32 - 1).map(
    lambda seed: np.random.default_rng(seed).integers(0, 3, GRID.shape).astype(np.uint8))


def pose(x=0.0, y=0.0, yaw=0.0):
    return transform_matrix((x, y, 0.0), (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)))


def test_first_measurement_gives_pignistic_of_its_masses():
    state = np.zeros(GRID.shape, np.uint8)
    state[10, 10], state[20, 20] = OCCUPIED, FREE
    f = OccupancyFilter(GRID)
    f.update(state, pose())
    p = f.probability()
    assert p[10, 10] == pytest.approx(0.95 + 0.025)
    assert p[20, 20] == pytest.approx(0.025)
    assert p[0, 0] == 0.5


def test_dempster_rule_by_hand():
    # prior m_O = 0.6, m_F = 0.2 decayed by 0.5 -> 0.3, 0.1; free measurement z_F = 0.95:
    # K = 0.3 * 0.95 = 0.285; m_O = 0.3 * 0.05 / 0.715; m_F = (0.1 + 0.6 * 0.95) / 0.715
    masses = np.zeros((2, 1, 1), np.float32)
    masses[:, 0, 0] = (0.6, 0.2)
    dempster_shafer_update(masses, np.array([[FREE]], np.uint8), 0.95, 0.95, 0.5)
    assert masses[0, 0, 0] == pytest.approx(0.3 * 0.05 / 0.715, rel=1e-6)
    assert masses[1, 0, 0] == pytest.approx((0.1 * 0.95 + 0.1 * 0.05 + 0.6 * 0.95) / 0.715, rel=1e-6)


@settings(max_examples=30, deadline=None)
@given(states, st.integers(1, 10))
def test_no_measurement_only_decays_toward_unknown(state, n):
    f = OccupancyFilter(GRID)
    f.update(state, pose())
    before = f.evidence.copy()
    p_prev = f.probability()
    for _ in range(n):
        f.update(np.zeros(GRID.shape, np.uint8), pose())
        p = f.probability()
        assert np.all(np.abs(p - 0.5) <= np.abs(p_prev - 0.5) + 1e-7)
        p_prev = p
    np.testing.assert_allclose(f.evidence, before * 0.9 ** n, rtol=1e-5, atol=1e-7)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(states, st.floats(-2, 2), st.floats(-2, 2), st.floats(-0.3, 0.3)),
                min_size=1, max_size=5),
       st.sampled_from(["dempster_shafer", "log_odds", "single_scan"]))
def test_probabilities_stay_in_unit_interval(steps, mode):
    f = OccupancyFilter(GRID, FusionParams(mode=mode))
    for state, x, y, yaw in steps:
        f.update(state, pose(x, y, yaw))
        p = f.probability()
        assert p.dtype == np.float32 and np.all((p >= 0) & (p <= 1))
        if mode == "dempster_shafer":
            assert np.all(f.evidence >= 0) and np.all(f.evidence.sum(0) <= 1 + 1e-6)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2 ** 32 - 1))
def test_identity_warp_is_exact(seed):
    src = np.random.default_rng(seed).uniform(0, 0.5, (2, *GRID.shape)).astype(np.float32)
    out = warp_bilinear(src, grid_affine(GRID, np.eye(3)), 0.0)
    assert np.array_equal(out, src)


def test_filter_at_same_pose_keeps_evidence_in_place():
    f = OccupancyFilter(GRID)
    state = np.zeros(GRID.shape, np.uint8)
    state[5, 7] = OCCUPIED
    f.update(state, pose(3.0, 4.0, 0.7))
    f.update(np.zeros(GRID.shape, np.uint8), pose(3.0, 4.0, 0.7))
    assert f.probability()[5, 7] == pytest.approx(0.5 + 0.9 * (0.975 - 0.5))


def test_driving_forward_moves_obstacles_toward_the_ego():
    """An obstacle 5 m ahead is 4 m ahead after the ego drives 1 m: three columns to the left."""
    f = OccupancyFilter(GRID, FusionParams(decay=1.0))
    row, col, _ = GRID.cells_from_ego(np.array([[5.1], [0.1]]))
    state = np.zeros(GRID.shape, np.uint8)
    state[row[0], col[0]] = OCCUPIED
    f.update(state, pose())
    f.update(np.zeros(GRID.shape, np.uint8), pose(x=1.0))
    p = f.probability()
    r, c = np.unravel_index(np.argmax(p), p.shape)
    assert (r, c) == (row[0], col[0] - 3)
    assert p[r, c] == pytest.approx(0.975, abs=1e-5)


def test_turning_left_moves_obstacles_to_the_right():
    """After a 90 degree left turn, what was ahead is on the ego's right (down in the image)."""
    f = OccupancyFilter(GRID, FusionParams(decay=1.0))
    row, col, _ = GRID.cells_from_ego(np.array([[5.1], [0.1]]))
    state = np.zeros(GRID.shape, np.uint8)
    state[row[0], col[0]] = OCCUPIED
    f.update(state, pose())
    f.update(np.zeros(GRID.shape, np.uint8), pose(yaw=np.pi / 2))
    p = f.probability()
    r, c = np.unravel_index(np.argmax(p), p.shape)
    expected_row, expected_col, _ = GRID.cells_from_ego(np.array([[0.1], [-5.1]]))
    assert (r, c) == (expected_row[0], expected_col[0])


@settings(max_examples=25, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-np.pi, np.pi), st.integers(0, 1000))
def test_warp_matches_scipy_map_coordinates(x, y, yaw, seed):
    src = np.random.default_rng(seed).uniform(0, 0.5, (2, *GRID.shape)).astype(np.float32)
    c, s = np.cos(yaw), np.sin(yaw)
    prev_from_cur = np.array([[c, -s, x], [s, c, y], [0, 0, 1.0]])
    out = warp_bilinear(src, grid_affine(GRID, prev_from_cur), 0.0)
    # Oracle: cell centres of the current grid in ego metres, moved into the previous frame,
    # converted to (row, col) array coordinates of the previous grid.
    xs, ys = GRID.cell_centres()
    px = c * xs - s * ys + x
    py = s * xs + c * ys + y
    col = px / GRID.resolution + GRID.width / 2 - 0.5
    row = GRID.height / 2 - 0.5 - py / GRID.resolution
    for ch in range(2):
        ref = map_coordinates(src[ch].astype(np.float64), [row, col], order=1, mode="grid-constant", cval=0.0)
        np.testing.assert_allclose(out[ch], ref, atol=1e-5)


def test_log_odds_and_single_scan_modes():
    state = np.zeros(GRID.shape, np.uint8)
    state[1, 1], state[2, 2] = OCCUPIED, FREE
    single = OccupancyFilter(GRID, FusionParams(mode="single_scan"))
    single.update(state, pose())
    single.update(np.zeros(GRID.shape, np.uint8), pose())
    assert np.all(single.probability() == 0.5)  # no memory
    lo = OccupancyFilter(GRID, FusionParams(mode="log_odds"))
    for _ in range(3):
        lo.update(state, pose())
    p = lo.probability()
    assert p[1, 1] > 0.975 and p[2, 2] < 0.025 and p[0, 0] == 0.5


def test_bad_arguments():
    with pytest.raises(ValueError, match="mode"):
        FusionParams(mode="bayes")
    f = OccupancyFilter(GRID)
    with pytest.raises(ValueError, match="state"):
        f.update(np.zeros((4, 4), np.uint8), pose())
    with pytest.raises(ValueError, match="global_from_ego"):
        f.update(np.zeros(GRID.shape, np.uint8), np.eye(3))
