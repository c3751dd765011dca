"""Physical sanity of the simulated world: motion, collisions, and what the camera shows."""
import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from ogmbench.data.sim import labels as L
from ogmbench.data.sim import camera
from ogmbench.data.sim.agents import DT
from ogmbench.data.sim.geometry import rect_polygon
from ogmbench.data.sim.scene import make_scene
from ogmbench.data.sim.scene import scene_rng
from ogmbench.data.sim.world import LAYOUTS, generate_world
from ogmbench.grid import invert_transform


@pytest.fixture(scope="module", params=LAYOUTS)
def scene(request):
    return make_scene(11, LAYOUTS.index(request.param), 10.0, layout=request.param)


def test_agent_boxes_never_interpenetrate(scene):
    tr = scene.traj
    sizes = tr.sizes()
    for k in range(0, len(tr.time), 2):
        idx = np.where(tr.present[k])[0]
        polys = [Polygon(rect_polygon(*tr.pose[k, i, :2], sizes[i, 0], sizes[i, 1], tr.pose[k, i, 2])) for i in idx]
        xy = tr.pose[k, idx, :2]
        r = 0.5 * np.hypot(sizes[idx, 0], sizes[idx, 1])
        d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
        for a, b in np.argwhere(np.triu(d < r[:, None] + r[None], 1)):
            assert polys[a].intersection(polys[b]).area < 1e-6, (k, idx[a], idx[b])
    assert tr.guard_events == 0  # IDM and right of way alone kept them apart


def test_speeds_accelerations_plausible(scene):
    tr = scene.traj
    limit = scene.world.speed_limit
    both = tr.present[1:] & tr.present[:-1]
    acc = np.diff(tr.speed, axis=0) / DT
    disp = np.hypot(*np.diff(tr.pose[:, :, :2], axis=0).transpose(2, 0, 1)) / DT
    mean_v = 0.5 * (tr.speed[1:] + tr.speed[:-1])
    moved = False
    for i, spec in enumerate(tr.specs):
        m = both[:, i]
        if not m.any():
            continue
        v = tr.speed[tr.present[:, i], i]
        assert v.min() >= 0
        vmax = 2.0 if spec.kind == "pedestrian" else 7.0 if spec.kind == "cyclist" else 1.2 * limit
        assert v.max() <= vmax, (spec.kind, v.max())
        assert np.all(acc[m, i] <= 2.0) and np.all(acc[m, i] >= -7.01), (spec.kind, acc[m, i].min())
        assert np.all(np.abs(disp[m, i] - mean_v[m, i]) < 0.6), spec.kind  # no teleports
        if spec.kind in ("car", "van", "truck", "bus", "ego"):
            fast = m & (mean_v[:, i] > 2.0)
            dyaw = (np.diff(tr.pose[:, i, 2]) + math.pi) % (2 * math.pi) - math.pi
            assert np.all(np.abs(dyaw[fast]) / DT < 1.2)  # no lateral jumps at speed
        moved |= spec.kind != "parked" and v.max() > 3
    assert moved


def _slab(o, d, c, size, yaw):
    """Independent ray/box test: (t, outward normal) or (inf, None)."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    R = np.array([[cy, sy, 0], [-sy, cy, 0], [0, 0, 1]])
    p, q = R @ (o - c), R @ d
    h = np.asarray(size) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-h - p) / q, (h - p) / q
    lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
    lo[np.isnan(lo)], hi[np.isnan(hi)] = -np.inf, np.inf
    tn, tf = lo.max(), hi.min()
    if tn > tf or tn <= 0:
        return math.inf, None
    ax = int(lo.argmax())
    n = np.zeros(3)
    n[ax] = -np.sign(q[ax])
    return tn, R.T @ n


def test_camera_pixel_colour_matches_object_hit():
    sc = make_scene(2, 0, 1.0, layout="4-way")
    cam = camera.nuscenes_cameras(160, 90, False)[0]
    g_from_ego = sc.global_from_ego(0.5)
    boxes, ego_first = sc.boxes_at(0.5)
    rgb, hit, depth, _ = camera.render(cam, g_from_ego, boxes, sc.world, exclude=ego_first)
    assert (hit >= 0).sum() > 200 and (hit == -1).sum() > 200 and (hit == -2).sum() > 50
    # rays from the recorded calibration, independent of the renderer's own
    g_from_cam = g_from_ego @ cam.ego_from_sensor
    Kinv = np.linalg.inv(cam.intrinsic)
    rng = np.random.default_rng(0)
    for v, u in zip(rng.integers(0, 90, 300), rng.integers(0, 160, 300)):
        d = g_from_cam[:3, :3] @ (Kinv @ np.array([u + 0.5, v + 0.5, 1.0]))
        d /= np.linalg.norm(d)
        o = g_from_cam[:3, 3]
        best, n_best, who = math.inf, None, -2
        for i in range(ego_first):  # brute force over every box: no culling
            t, n = _slab(o, d, boxes.centre[i], boxes.size[i], boxes.yaw[i])
            if t < best:
                best, n_best, who = t, n, i
        if d[2] < 0 and -o[2] / d[2] < best:
            best, n_best, who = -o[2] / d[2], np.array([0, 0, 1.0]), -1
        if best > 150:
            best, who = math.inf, -2
        assert hit[v, u] == who, (v, u)
        if who == -2:
            continue
        assert abs(depth[v, u] - best) < 1e-6
        if who >= 0:
            base = boxes.rgb[who].astype(float)
        else:
            p = o + best * d
            gx = int((p[0] - sc.world.ground_origin[0]) // sc.world.ground_res)
            gy = int((p[1] - sc.world.ground_origin[1]) // sc.world.ground_res)
            base = np.array(L.GROUND_RGB[sc.world.ground[gy, gx]], float)
        expect = base * (0.45 + 0.55 * max(0.0, float(n_best @ camera.SUN)))
        assert np.all(np.abs(rgb[v, u].astype(float) - expect) <= 1.0), (rgb[v, u], expect)


def test_scenes_differ_over_seeds():
    worlds = [generate_world(scene_rng(seed, 0)) for seed in range(20)]
    assert len({w.layout for w in worlds}) == 4
    assert len({w.lanes_per_direction for w in worlds}) >= 4
    assert len({round(w.speed_limit, 3) for w in worlds}) == 20
