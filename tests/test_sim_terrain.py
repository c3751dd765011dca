"""--terrain varied: the height raster, the ray march against it, and what the writers record."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ogmbench.data.sim import labels as L
from ogmbench.data.sim.scene import make_scene
from ogmbench.data.sim.terrain import (generate_height, heights_at, march_ground, terrain_rng,
                                       tile_bounds)


def _brute_hit(height, res, o, d, t_max, dt=1e-3):
    """Oracle: the first sample along the ray (every dt) that is at or below the ground."""
    t = np.arange(0.0, t_max, dt)
    x, y, z = o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]
    below = z - heights_at(height, 0.0, 0.0, res, x, y) <= 0
    return t[np.argmax(below)] if below.any() else np.inf


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), az=st.floats(-math.pi, math.pi), el=st.floats(-0.5, 0.05),
       oz=st.floats(0.5, 2.5))
def test_march_finds_the_first_crossing(seed, az, el, oz):
    rng = np.random.default_rng(seed)
    # a rough raster with a 0.2 m step (a curb) across it, finer than the tile bounds assume
    height = rng.normal(0, 0.05, (60, 60)).astype(np.float32)
    height[:, 30:] += 0.2
    res = 0.2
    bounds = tile_bounds(height, res)
    o = np.array([6.0, 6.0, oz + float(height[30, 30])])
    d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    t, *_ = march_ground(height, bounds, float(bounds[1].max()), 0.0, 0.0, res, o[0], o[1], o[2],
                         d[0], d[1], d[2], 20.0, 0.05)
    ref = _brute_hit(height, res, o, d, 20.0)
    if np.isinf(ref):
        assert np.isinf(t) or t > 20.0 - 1e-3
    else:
        assert abs(t - ref) < 2e-3


def test_varied_scene_has_relief_curbs_and_the_same_traffic():
    flat = make_scene(5, 1, 2.0)
    sc = make_scene(5, 1, 2.0, terrain="varied")
    # the terrain has a generator of its own: roads, statics (x, y) and traffic are unchanged
    np.testing.assert_array_equal(flat.traj.pose, sc.traj.pose)
    np.testing.assert_array_equal(flat.world.statics.centre[:, :2], sc.world.statics.centre[:, :2])
    h, g = sc.world.height, sc.world.ground
    assert flat.world.height is None and h.shape == g.shape
    p = sc.terrain
    assert abs(p["grade"]) + p["grade_wave"] <= 0.08 + 1e-9 and 0.10 <= p["curb"] <= 0.20
    # a curb: where road meets sidewalk along a row, the sidewalk stands 10-20 cm above the road
    road = (g != L.GROUND_TERRAIN) & (g != L.GROUND_SIDEWALK)
    side = g == L.GROUND_SIDEWALK
    r, c = np.nonzero(road[:, :-1] & side[:, 1:])
    step = h[r, c + 1] - h[r, c]
    assert np.median(step) == pytest.approx(p["curb"], abs=0.03)
    # vehicles ride 15-30 cm up; pedestrians and the ego stand on the ground
    veh = [i for i, s in enumerate(sc.traj.specs) if i > 0 and s.kind in ("car", "van", "truck", "bus", "parked")]
    assert veh and np.all((sc.clearance[veh] >= 0.15) & (sc.clearance[veh] <= 0.30)) and sc.clearance[0] == 0
    # the ego frame sits on the ground under the ego
    g_from_ego = sc.global_from_ego(0.0)
    assert g_from_ego[2, 3] == pytest.approx(sc.agent_base(0.0)[0])


def test_terrain_generation_is_seeded():
    sc = make_scene(2, 0, 1.0)
    a, pa = generate_height(terrain_rng(2, 0), sc.world.ground, sc.world.ground_origin, sc.world.ground_res)
    b, pb = generate_height(terrain_rng(2, 0), sc.world.ground, sc.world.ground_origin, sc.world.ground_res)
    c, _ = generate_height(terrain_rng(2, 1), sc.world.ground, sc.world.ground_origin, sc.world.ground_res)
    assert pa == pb and np.array_equal(a, b) and not np.array_equal(a, c)


def test_lidar_ground_returns_lie_on_the_terrain():
    from ogmbench.data.sim import lidar

    sc = make_scene(4, 0, 1.0, terrain="varied")
    boxes, _ = sc.boxes_at(0.0)
    g = sc.global_from_ego(0.0) @ lidar.HDL32E.ego_from_sensor
    ret = lidar.nuscenes_sweep(lidar.HDL32E, sc.global_from_ego(0.0), boxes, sc.world, np.random.default_rng(0))
    world = ret.points[:, :3].astype(np.float64) @ g[:3, :3].T + g[:3, 3]
    ground = np.isin(ret.label, L.GROUND_CLASSES)
    w = sc.world
    h = heights_at(w.height, w.ground_origin[0], w.ground_origin[1], w.ground_res, world[ground, 0], world[ground, 1])
    # range noise is 2 cm along the beam: the vertical error is at most that (plus rounding)
    assert ground.sum() > 5000
    assert np.quantile(np.abs(world[ground, 2] - h), 0.999) < 0.1
    # the relief is seen: ground returns span more than a flat road's few centimetres
    assert np.ptp(world[ground, 2]) > 0.3


def test_cli_terrain_option(tmp_path):
    from click.testing import CliRunner

    from ogmbench.cli.main import main
    from ogmbench.data.sim.run import SimConfig, SimulationError

    res = CliRunner().invoke(main, ["simulate", "--out", str(tmp_path / "o"), "--terrain", "hilly"])
    assert res.exit_code == 2 and "hilly" in res.output and "Traceback" not in res.output
    with pytest.raises(SimulationError, match="--terrain"):
        SimConfig(out=str(tmp_path / "o"), terrain="hilly").validate()
    res = CliRunner().invoke(main, ["simulate", "--out", str(tmp_path / "v"), "--terrain", "varied", "--scenes", "1",
                                    "--seconds", "1", "--workers", "1", "--camera-size", "16x16", "--no-progress"])
    assert res.exit_code == 0, res.output
    import json
    meta = json.loads((tmp_path / "v" / ".ogmbench_sim.json").read_text())
    assert meta["config"]["terrain"] == "varied"
