"""GridSpec indexing rule and frame transforms (docs/architecture.md, "Grid rule")."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pyquaternion import Quaternion

from ogmbench.grid import (GridSpec, apply_transform, invert_transform, relative_pose_se2,
                           rotation_from_quaternion, se2_from_se3, transform_matrix)

GRID = GridSpec()


def test_point_ahead_lands_right_of_centre_on_middle_row():
    row, col, inside = GRID.cells_from_ego(np.array([[5.0], [0.0]]))
    assert inside[0]
    assert row[0] == GRID.height // 2 - 1          # y = 0 is the row just above the centre line
    assert col[0] == GRID.width // 2 + 15          # 5 m / (1/3 m) = 15 cells right of centre


def test_point_left_lands_above_centre():
    row, col, _ = GRID.cells_from_ego(np.array([[0.0], [5.0]]))
    assert row[0] == GRID.height // 2 - 1 - 15     # up in the image
    assert col[0] == GRID.width // 2


def test_behind_and_right_are_left_and_down():
    row, col, _ = GRID.cells_from_ego(np.array([[-5.0], [-5.0]]))
    assert col[0] < GRID.width // 2 and row[0] > GRID.height // 2


def test_extent_and_outside():
    x_min, x_max, y_min, y_max = GRID.extent
    assert x_max == pytest.approx(128 / 2 / 3) and x_min == -x_max and y_min == -y_max
    _, _, inside = GRID.cells_from_ego(np.array([[x_max + 0.01, 0.0, x_max - 0.01],
                                                 [0.0, y_max + 0.01, y_max - 0.01]]))
    assert inside.tolist() == [False, False, True]


@given(st.integers(0, 127), st.integers(0, 127))
def test_cell_centres_round_trip(row, col):
    xy = GRID.ego_from_cells(np.array([row]), np.array([col]))
    r, c, inside = GRID.cells_from_ego(xy)
    assert inside[0] and r[0] == row and c[0] == col


def test_gridspec_rejects_bad_values():
    with pytest.raises(ValueError, match="height"):
        GridSpec(height=127)
    with pytest.raises(ValueError, match="resolution"):
        GridSpec(resolution=0.0)
    assert GridSpec.from_dict(GRID.to_dict()) == GRID


quaternions = st.tuples(*[st.floats(-1, 1) for _ in range(4)]).filter(
    lambda q: np.linalg.norm(q) > 0.1)


@given(quaternions, st.tuples(*[st.floats(-100, 100) for _ in range(3)]))
def test_transform_matrix_matches_pyquaternion(q, t):
    ours = transform_matrix(t, q)
    theirs = Quaternion(np.array(q) / np.linalg.norm(q)).transformation_matrix
    theirs[:3, 3] = t
    np.testing.assert_allclose(ours, theirs, atol=1e-12)
    np.testing.assert_allclose(invert_transform(ours) @ ours, np.eye(4), atol=1e-9)


def test_frames_compose_like_their_names():
    ego_from_sensor = transform_matrix((0.94, 0.0, 1.84), (np.sqrt(0.5), 0, 0, -np.sqrt(0.5)))
    global_from_ego = transform_matrix((100.0, 50.0, 0.0), (np.cos(0.3), 0, 0, np.sin(0.3)))
    p_sensor = np.array([[1.0], [0.0], [0.0]])  # 1 m along the sensor's x axis = ego -y
    p_ego = apply_transform(ego_from_sensor, p_sensor)
    np.testing.assert_allclose(p_ego[:, 0], [0.94, -1.0, 1.84], atol=1e-12)
    p_global = apply_transform(global_from_ego @ ego_from_sensor, p_sensor)
    np.testing.assert_allclose(p_global, apply_transform(global_from_ego, p_ego), atol=1e-12)


def test_relative_pose_se2():
    global_from_prev = transform_matrix((10.0, 0.0, 0.0), (np.cos(0.25), 0, 0, np.sin(0.25)))
    global_from_cur = global_from_prev @ transform_matrix((2.0, 1.0, 0.0), (np.cos(0.05), 0, 0, np.sin(0.05)))
    rel = relative_pose_se2(global_from_prev, global_from_cur)
    np.testing.assert_allclose(rel[:2, 2], [2.0, 1.0], atol=1e-12)
    assert np.arctan2(rel[1, 0], rel[0, 0]) == pytest.approx(0.1)
    np.testing.assert_allclose(se2_from_se3(np.eye(4)), np.eye(3))


def test_bad_quaternion_and_points():
    with pytest.raises(ValueError, match="quaternion"):
        rotation_from_quaternion([0, 0, 0])
    with pytest.raises(ValueError, match="points"):
        apply_transform(np.eye(4), np.zeros((2, 5)))
