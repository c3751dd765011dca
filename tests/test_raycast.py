"""Inverse sensor model: properties from docs/kernels.md and an independent traversal oracle."""
import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from ogmbench.bench.synthetic import synthetic_sweep
from ogmbench.data.raycast import (FREE, OCCUPIED, UNKNOWN, RayCastParams, mark_hits,
                                   ray_cast_sweep, trace_rays, trace_rays_naive)
from ogmbench.grid import GridSpec, apply_transform

GRID = GridSpec(height=32, width=32, resolution=0.5)   # small, so rays often leave the grid


def segment_cells(grid, start_xy, end_xy):
    """Cells whose interior the segment crosses, in order from the start (independent oracle).

    Computes every parameter t in (0, 1) where the segment crosses a grid line, sorts them and
    takes the cell of each sub-segment's midpoint: no stepping logic shared with the kernel.
    """
    (x0, y0), (x1, y1) = start_xy, end_xy
    u0, v0 = x0 / grid.resolution + grid.width / 2, y0 / grid.resolution + grid.height / 2
    u1, v1 = x1 / grid.resolution + grid.width / 2, y1 / grid.resolution + grid.height / 2
    ts = [0.0, 1.0]
    for a0, a1 in ((u0, u1), (v0, v1)):
        if a1 != a0:
            lo, hi = sorted((a0, a1))
            for k in range(int(np.floor(lo)) + 1, int(np.ceil(hi))):
                ts.append((k - a0) / (a1 - a0))
    ts = sorted(ts)
    # Exact corner crossings and rays along grid lines are measure-zero ties that any traversal
    # breaks by convention; the oracle does not model conventions, so such cases are skipped.
    assume(all(tb - ta > 1e-9 for ta, tb in zip(ts[:-1], ts[1:])))  # also catches a return on a grid line
    cells = []
    for ta, tb in zip(ts[:-1], ts[1:]):
        tm = (ta + tb) / 2
        u, v = u0 + tm * (u1 - u0), v0 + tm * (v1 - v0)
        if 0 <= u < grid.width and 0 <= v < grid.height:
            cell = (grid.height - 1 - int(np.floor(v)), int(np.floor(u)))
            if not cells or cells[-1] != cell:
                cells.append(cell)
        elif cells:
            break  # left the grid
    return cells


def oracle_state(grid, points, is_ground, sensor):
    """docs/kernels.md's rule written out with the oracle traversal: hits first, then each ray's prefix."""
    state = np.zeros(grid.shape, np.uint8)
    rows, cols, inside = grid.cells_from_ego(points[:2])
    for r, c, ins, g in zip(rows, cols, inside, is_ground):
        if ins and not g:
            state[r, c] = OCCUPIED
    for i in range(points.shape[1]):
        cells = segment_cells(grid, sensor, points[:2, i])
        end = (rows[i], cols[i]) if inside[i] else None
        for cell in cells:
            if state[cell] == OCCUPIED:
                break
            if cell == end and not is_ground[i]:
                break
            state[cell] = FREE
    return state


def off_grid_lines(x, res=GRID.resolution):
    return abs(x / res - round(x / res)) > 1e-6


coord = st.floats(-12, 12, allow_nan=False, width=64).filter(off_grid_lines)
clouds = st.lists(st.tuples(coord, coord, st.booleans()), min_size=0, max_size=40)
sensors = st.tuples(st.floats(-3, 3).filter(off_grid_lines), st.floats(-3, 3).filter(off_grid_lines))


def as_arrays(cloud):
    if not cloud:
        return np.zeros((2, 0)), np.zeros(0, bool)
    pts = np.array([[x, y] for x, y, _ in cloud]).T
    return pts, np.array([g for _, _, g in cloud])


@settings(max_examples=300, deadline=None)
@given(clouds, sensors)
def test_matches_oracle(cloud, sensor):
    pts, ground = as_arrays(cloud)
    state = ray_cast_sweep(pts, ground, sensor, GRID)
    np.testing.assert_array_equal(state, oracle_state(GRID, pts, ground, sensor))


@settings(max_examples=200, deadline=None)
@given(clouds, sensors)
def test_every_nonground_hit_inside_is_occupied(cloud, sensor):
    pts, ground = as_arrays(cloud)
    state = ray_cast_sweep(pts, ground, sensor, GRID)
    rows, cols, inside = GRID.cells_from_ego(pts)
    keep = inside & ~ground
    assert np.all(state[rows[keep], cols[keep]] == OCCUPIED)


@settings(max_examples=200, deadline=None)
@given(clouds, sensors)
def test_cells_before_first_occupied_are_free(cloud, sensor):
    pts, ground = as_arrays(cloud)
    state = ray_cast_sweep(pts, ground, sensor, GRID)
    for i in range(pts.shape[1]):
        for cell in segment_cells(GRID, sensor, pts[:, i]):
            if state[cell] == OCCUPIED:
                break
            assert state[cell] == FREE


@settings(max_examples=200, deadline=None)
@given(sensors.map(lambda s: s[0]), sensors.map(lambda s: s[1]), st.floats(0, 2 * np.pi),
       st.floats(0.25, 0.75))
def test_cells_behind_an_occupied_cell_stay_unknown(sx, sy, azimuth, frac):
    """A ground ray through another return's cell stops there; the cells behind stay unknown."""
    sensor = np.array([sx, sy])
    far = sensor + 6.0 * np.array([np.cos(azimuth), np.sin(azimuth)])
    blocker = sensor + frac * (far - sensor)
    pts = np.stack([blocker, far], axis=1)
    state = ray_cast_sweep(pts, np.array([False, True]), sensor, GRID)
    path = segment_cells(GRID, sensor, far)
    b_row, b_col, _ = GRID.cells_from_ego(blocker[:, None])
    blocked_at = path.index((b_row[0], b_col[0]))
    assert all(state[c] == FREE for c in path[:blocked_at])
    assert state[path[blocked_at]] == OCCUPIED
    assert all(state[c] == UNKNOWN for c in path[blocked_at + 1:])


def test_ground_ray_frees_its_end_cell():
    state = ray_cast_sweep(np.array([[3.0], [0.2]]), np.array([True]), (0.1, 0.1), GRID)
    row, col, _ = GRID.cells_from_ego(np.array([[3.0], [0.2]]))
    assert state[row[0], col[0]] == FREE


SECTOR_SPLITS = [(1024, 1024), (512, 4096), (64, 16384)]   # (longest-ray sectors, depth sectors)


@pytest.mark.parametrize("sectors", SECTOR_SPLITS)
@pytest.mark.parametrize("seed", range(4))
def test_pruned_walk_equals_full_walk_on_street_sweeps(seed, sectors):
    grid = GridSpec()
    sweep = synthetic_sweep(n_points=20_000, seed=seed)
    pts = apply_transform(sweep.ego_from_sensor, sweep.points[:3].astype(np.float64))
    for sensor in (sweep.ego_from_sensor[:2, 3], np.array([1.21, -0.43])):
        u = pts[0] / grid.resolution + 64
        v = pts[1] / grid.resolution + 64
        su, sv = sensor / grid.resolution + 64
        fast = np.zeros(grid.shape, np.uint8)
        mark_hits(u, v, sweep.is_ground, fast)
        naive = fast.copy()
        trace_rays(u, v, sweep.is_ground, su, sv, fast, *sectors)
        trace_rays_naive(u, v, sweep.is_ground, su, sv, naive)
        np.testing.assert_array_equal(fast, naive)
        assert (fast == FREE).sum() > 1000 and (fast == OCCUPIED).sum() > 50


@pytest.mark.parametrize("sectors", SECTOR_SPLITS)
def test_pruned_walk_equals_full_walk_with_the_sensor_on_a_grid_line(sectors):
    """nuScenes' LIDAR_TOP sits at y = 0, so the sensor lies on a grid line (v a whole number).
    Rays just below the -u direction (where the pseudo-angle is cut) then meet cells whose top
    edge lies on the cut; such a cell must bound its sectors below the cut, else the pruned walk
    starts past it and frees cells behind an obstacle. Clouds behind the sensor, around -u."""
    for seed in range(300):
        rng = np.random.default_rng(seed)
        su, sv = rng.uniform(40, 90), float(rng.integers(40, 90))
        r, a = rng.uniform(3, 60, 400), np.pi + rng.normal(0, 0.08, 400)
        u, v = su + r * np.cos(a), sv + r * np.sin(a)
        ground = rng.random(400) < 0.5
        fast = np.zeros((128, 128), np.uint8)
        mark_hits(u, v, ground, fast)
        naive = fast.copy()
        trace_rays(u, v, ground, su, sv, fast, *sectors)
        trace_rays_naive(u, v, ground, su, sv, naive)
        np.testing.assert_array_equal(fast, naive, err_msg=f"seed {seed}")


def test_empty_cloud_is_unknown_except_options():
    empty = np.zeros((3, 0))
    none = np.zeros(0, bool)
    assert np.all(ray_cast_sweep(empty, none, (0, 0), GRID) == UNKNOWN)
    footprint = RayCastParams(ego_footprint=(-1.0, 3.5, -1.0, 1.0))
    state = ray_cast_sweep(empty, none, (0, 0), GRID, footprint)
    x, y = GRID.cell_centres()
    inside = (x >= -1) & (x <= 3.5) & (y >= -1) & (y <= 1)
    assert np.all(state[inside] == OCCUPIED) and np.all(state[~inside] == UNKNOWN)
    edge = ray_cast_sweep(empty, none, (0, 0), GRID, RayCastParams(free_to_edge_sectors=720))
    assert (edge == FREE).mean() > 0.9  # open sky all round: free out to the edge


def test_free_to_edge_only_where_no_return():
    # One wall of returns ahead; the rest of the circle is open.
    ys = np.linspace(-3, 3, 200)
    pts = np.stack([np.full_like(ys, 5.0), ys])
    params = RayCastParams(free_to_edge_sectors=360)
    state = ray_cast_sweep(pts, np.zeros(200, bool), (0, 0), GRID, params)
    row, col, _ = GRID.cells_from_ego(np.array([[7.0], [0.0]]))  # behind the wall
    assert state[row[0], col[0]] == UNKNOWN
    row, col, _ = GRID.cells_from_ego(np.array([[-7.0], [0.0]]))  # open side
    assert state[row[0], col[0]] == FREE


@pytest.mark.parametrize("bad, match", [
    (np.zeros((1, 4)), "points_ego"),
    (np.array([["a", "b"], ["c", "d"]]), "points_ego"),
    (np.array([[np.nan], [0.0]]), "points_ego"),
])
def test_bad_points_raise_value_error(bad, match):
    with pytest.raises(ValueError, match=match):
        ray_cast_sweep(bad, np.zeros(bad.shape[1], bool), (0, 0), GRID)


def test_bad_mask_and_sensor_raise_value_error():
    pts = np.zeros((2, 3))
    with pytest.raises(ValueError, match="is_ground"):
        ray_cast_sweep(pts, np.zeros(2, bool), (0, 0), GRID)
    with pytest.raises(ValueError, match="sensor_xy"):
        ray_cast_sweep(pts, np.zeros(3, bool), (100.0, 0), GRID)
    with pytest.raises(ValueError, match="sensor_xy"):
        ray_cast_sweep(pts, np.zeros(3, bool), (np.nan, 0), GRID)
