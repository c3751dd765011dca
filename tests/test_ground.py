"""Ground segmentation: flat streets, slopes, curbs, obstacles; and the per-sweep pipeline."""
import numpy as np
import pytest

from ogmbench.bench.synthetic import synthetic_sweep
from ogmbench.data.ground import GroundParams, segment_ground
from ogmbench.data.occupancy import OccupancyParams, sweep_measurement
from ogmbench.data.raycast import OCCUPIED, UNKNOWN


def ring_cloud(height_fn, n_az=720, ranges=np.arange(3.0, 40.0, 0.5), origin_height=1.84):
    """Ground returns on concentric rings, z from height_fn(x, y), in a frame origin_height up."""
    az = np.linspace(-np.pi, np.pi, n_az, endpoint=False)
    a, r = np.meshgrid(az, ranges)
    x, y = r * np.cos(a), r * np.sin(a)
    return np.stack([x.ravel(), y.ravel(), height_fn(x, y).ravel() - origin_height])


@pytest.mark.parametrize("seed", range(3))
def test_street_sweep_precision_recall(seed):
    sweep = synthetic_sweep(n_points=35_000, seed=seed)
    found = segment_ground(sweep.points, GroundParams(origin_height=1.84))
    obstacle = ~sweep.is_ground
    tp = np.count_nonzero(obstacle & ~found)
    assert tp / np.count_nonzero(~found) > 0.97          # non-ground precision
    assert tp / np.count_nonzero(obstacle) > 0.88        # non-ground recall
    assert np.count_nonzero(sweep.is_ground & found) / np.count_nonzero(sweep.is_ground) > 0.99


def test_slope_is_ground():
    cloud = ring_cloud(lambda x, y: 0.08 * x)  # an 8 % ramp, up ahead and down behind
    assert segment_ground(cloud).mean() > 0.99


def test_curb_is_ground_but_car_is_not():
    curb = lambda x, y: np.where(y > 6.0, 0.15, 0.0)  # noqa: E731  sidewalk 15 cm up
    cloud = ring_cloud(curb)
    assert segment_ground(cloud).mean() > 0.99
    # A car side 8 m ahead: points from 0.3 m to 1.5 m above the road.
    zs = np.linspace(0.3, 1.5, 20)
    ys = np.linspace(-1.0, 1.0, 30)
    yy, zz = np.meshgrid(ys, zs)
    car = np.stack([np.full(yy.size, 8.0), yy.ravel(), zz.ravel() - 1.84])
    labels = segment_ground(np.concatenate([cloud, car], axis=1))
    assert not labels[cloud.shape[1]:].any()


def test_wall_with_hidden_base_after_occluded_gap_is_not_ground():
    # Road up to 10 m, nothing between 10 and 25 m (occluded), then a wall whose lowest visible
    # point is 1 m up: the capped slope allowance must not accept it as ground.
    road = ring_cloud(lambda x, y: 0 * x, ranges=np.arange(3.0, 10.0, 0.5))
    # a wall is vertical: rings on it from 1.0 to 2.5 m (a lone raised ring would be a terrace)
    wall = np.concatenate([ring_cloud(lambda x, y, h=h: h + 0 * x, ranges=np.array([25.0]))
                           for h in (1.0, 1.5, 2.0, 2.5)], axis=1)
    labels = segment_ground(np.concatenate([road, wall], axis=1))
    assert labels[:road.shape[1]].all() and not labels[road.shape[1]:].any()


def test_empty_and_bad_input():
    assert segment_ground(np.zeros((3, 0))).shape == (0,)
    with pytest.raises(ValueError, match="points"):
        segment_ground(np.zeros((2, 10)))
    with pytest.raises(ValueError, match="NaN"):
        segment_ground(np.array([[np.nan], [0.0], [0.0]]))


def test_sweep_measurement_drops_and_counts_nonfinite_points():
    sweep = synthetic_sweep(n_points=5_000, seed=0)
    dirty = sweep.points.copy()
    dirty[0, :7] = np.nan
    dirty[2, 7:10] = np.inf
    state_dirty, stats = sweep_measurement(dirty, sweep.ego_from_sensor)
    assert stats.n_nonfinite == 10 and stats.n_points == 5_000
    clean_state, _ = sweep_measurement(sweep.points[:, 10:], sweep.ego_from_sensor)
    np.testing.assert_array_equal(state_dirty, clean_state)


def test_sweep_measurement_close_returns_are_the_ego_body():
    sweep = synthetic_sweep(n_points=5_000, seed=0)
    body = np.array([[0.3, -0.4], [0.2, 0.5], [0.0, -0.2], [0, 0], [0, 0]], dtype=np.float32)
    pts = np.concatenate([sweep.points, body], axis=1)
    _, stats = sweep_measurement(pts, sweep.ego_from_sensor)
    assert stats.n_close == 2


def test_sweep_measurement_empty_cloud_and_bad_arguments():
    state, stats = sweep_measurement(np.zeros((5, 0), np.float32), np.eye(4))
    assert np.all(state == UNKNOWN) and stats.n_points == 0
    params = OccupancyParams()
    with pytest.raises(ValueError, match="points_sensor"):
        sweep_measurement(np.zeros((2, 4)), np.eye(4), params=params)
    with pytest.raises(ValueError, match="points_sensor"):
        sweep_measurement(np.zeros((3, 4), dtype=complex), np.eye(4))
    with pytest.raises(ValueError, match="ego_from_sensor"):
        sweep_measurement(np.zeros((3, 4)), np.eye(3))


def test_sweep_measurement_sees_the_synthetic_cars():
    sweep = synthetic_sweep(n_points=35_000, seed=0)
    state, stats = sweep_measurement(sweep.points, sweep.ego_from_sensor)
    assert stats.n_ground > 10_000
    assert (state == OCCUPIED).sum() > 100


@pytest.mark.parametrize("grade", [0.08, -0.08])
def test_curb_is_not_an_obstacle_but_a_car_side_is_on_a_grade_at_40m(grade):
    # an 8 % grade (up or down ahead), a 15 cm curb to a sidewalk at y > 6 m
    surface = lambda x, y: grade * x + np.where(y > 6.0, 0.15, 0.0)  # noqa: E731
    cloud = ring_cloud(surface, ranges=np.arange(3.0, 60.0, 0.5))
    # a car's side 40 m ahead: 0.2 m clearance, body up to 1.5 m above the road there
    zs = np.linspace(0.2, 1.5, 12)
    ys = np.linspace(-1.0, 1.0, 20)
    yy, zz = np.meshgrid(ys, zs)
    car = np.stack([np.full(yy.size, 40.0), yy.ravel(), zz.ravel() + grade * 40.0 - 1.84])
    keep = ~((np.abs(cloud[0] - 41.0) < 1.2) & (np.abs(cloud[1]) < 1.0))  # road hidden by the car
    labels = segment_ground(np.concatenate([cloud[:, keep], car], axis=1))
    ground, found_car = labels[:keep.sum()], labels[keep.sum():]
    on_curb = (cloud[1, keep] > 5.5) & (cloud[1, keep] < 7.0) & (np.hypot(cloud[0, keep], cloud[1, keep]) > 30)
    assert ground[on_curb].mean() > 0.99 and ground.mean() > 0.99
    assert not found_car.any()


def test_wall_seen_past_an_occlusion_by_its_lowest_ring_alone_is_not_ground():
    # Road up to 10 m, nothing between 10 and 38 m (occluded), then a wall of which only one ring
    # 1.7 m up and two rings above 6.5 m are visible (a tree hides its middle): that lowest ring
    # is alone in its column, so not vertical; a rise that large is not the road's.
    road = ring_cloud(lambda x, y: 0 * x, ranges=np.arange(3.0, 10.0, 0.5))
    wall = np.concatenate([ring_cloud(lambda x, y, h=h: h + 0 * x, ranges=np.array([38.0]))
                           for h in (1.7, 6.8, 7.6)], axis=1)
    labels = segment_ground(np.concatenate([road, wall], axis=1))
    assert labels[:road.shape[1]].all() and not labels[road.shape[1]:].any()
