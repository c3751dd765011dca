"""build-grids on simulated nuScenes: what the grids show, against the simulator's ground truth."""
from __future__ import annotations

import numpy as np
import pytest

from ogmbench.data.sources.nuscenes import NuScenesSource, load_nuscenes
from ogmbench.data.store import OgmStore, uint8_to_probability
from ogmbench.grid import GridSpec, invert_transform, transform_matrix

GRID = GridSpec()


def footprint_mask(grid: GridSpec, ego_from_box: np.ndarray, length: float, width: float,
                   margin: float = 0.0) -> np.ndarray:
    """Cells whose centre lies inside a box footprint (ego frame), <np.bool: H, W>."""
    xs, ys = grid.cell_centres()
    box_from_ego = invert_transform(ego_from_box)
    bx = box_from_ego[0, 0] * xs + box_from_ego[0, 1] * ys + box_from_ego[0, 3]
    by = box_from_ego[1, 0] * xs + box_from_ego[1, 1] * ys + box_from_ego[1, 3]
    return (np.abs(bx) <= length / 2 + margin) & (np.abs(by) <= width / 2 + margin)


def visible_box_cells(grid: GridSpec, boxes, sensor_xy, step_deg: float = 0.05) -> list[np.ndarray]:
    """Per box, the cells where a 2-D ray from the sensor first meets that box's outline before
    any other box: where a LiDAR must see the box (<np.bool: H, W> each).

    Rays every ``step_deg`` all round; ray/rectangle entry by the slab method in each box frame.
    """
    az = np.radians(np.arange(0.0, 360.0, step_deg))
    dirs = np.stack([np.cos(az), np.sin(az)])
    entry = np.full((len(boxes), az.size), np.inf)
    for k, (ego_from_box, length, width, *_rest) in enumerate(boxes):
        box_from_ego = invert_transform(ego_from_box)
        o = box_from_ego[:2, :2] @ np.asarray(sensor_xy) + box_from_ego[:2, 3]
        d = box_from_ego[:2, :2] @ dirs
        half = np.array([length / 2, width / 2])[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - o[:, None]) / d
            t2 = (half - o[:, None]) / d
        t_near = np.nanmax(np.minimum(t1, t2), axis=0)
        t_far = np.nanmin(np.maximum(t1, t2), axis=0)
        hit = (t_near <= t_far) & (t_near > 0)
        entry[k, hit] = t_near[hit]
    first = np.argmin(entry, axis=0)
    out = []
    for k in range(len(boxes)):
        rays = (first == k) & np.isfinite(entry[k])
        t = entry[k, rays] + 1e-4  # just inside the outline
        pts = np.asarray(sensor_xy)[:, None] + dirs[:, rays] * t
        row, col, inside = grid.cells_from_ego(pts)
        mask = np.zeros(grid.shape, bool)
        mask[row[inside], col[inside]] = True
        out.append(mask)
    return out


def key_frame_boxes(nusc, scene_name):
    """Per key frame of the scene: (lidar timestamp, global_from_ego, [(ego_from_box, l, w, h, category)])."""
    scene = next(s for s in nusc.scene if s["name"] == scene_name)
    token = scene["first_sample_token"]
    while token:
        sample = nusc.get("sample", token)
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        global_from_ego = transform_matrix(pose["translation"], pose["rotation"])
        boxes = []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            if ann["num_lidar_pts"] < 5:
                continue
            ego_from_box = invert_transform(global_from_ego) @ transform_matrix(
                ann["translation"], ann["rotation"])
            w, l, h = ann["size"]
            category = nusc.get("instance", ann["instance_token"])["category_token"]
            boxes.append((ego_from_box, l, w, h, nusc.get("category", category)["name"]))
        yield sd["timestamp"], global_from_ego, boxes
        token = sample["next"]


@pytest.fixture(scope="module")
def built(sim_nuscenes_root, sim_nuscenes_store):
    nusc = load_nuscenes(str(sim_nuscenes_root), "v1.0-mini")
    return nusc, OgmStore.open(sim_nuscenes_store)


def frame_at(scene, timestamp_us):
    stamps = scene.timestamp_us[:]
    k = int(np.argmin(np.abs(stamps - timestamp_us)))
    assert abs(stamps[k] - timestamp_us) < 1000, "key frame not emitted"
    return k


def test_store_layout_and_attrs(built, sim_nuscenes_root):
    nusc, store = built
    names = store.scene_names()
    assert len(names) == 2
    attrs = store.attrs
    assert attrs["grid"] == GRID.to_dict() and attrs["build"]["fusion"]["mode"] == "dempster_shafer"
    assert attrs["build"]["cameras"] == ["CAM_FRONT"]
    for name in names:
        scene = store.scene(name)
        t = scene.num_frames
        sweeps = NuScenesSource(str(sim_nuscenes_root), "v1.0-mini").open_scene(
            next(i for i in NuScenesSource(str(sim_nuscenes_root), "v1.0-mini").scenes() if i.name == name)).sweeps()
        span_us = sweeps[-1].timestamp_us - sweeps[0].timestamp_us
        assert t == round(span_us / 100_000) + 1  # 10 Hz from the first sweep to the last
        assert scene.ogm.shape == (t, 128, 128) and scene.ogm.dtype == np.uint8
        assert scene.camera.shape == (t, 1, 3, 128, 128)
        assert scene.map.shape == (t, 3, 128, 128)
        assert np.all(np.abs(np.diff(scene.timestamp_us[:]) - 100_000) <= 25_000)


def test_agent_boxes_in_line_of_sight_are_occupied(built):
    nusc, store = built
    hit, total = 0, 0
    for name in store.scene_names():
        scene = store.scene(name)
        for stamp, _, boxes in key_frame_boxes(nusc, name):
            p = uint8_to_probability(scene.ogm[frame_at(scene, stamp)])
            for visible in visible_box_cells(GRID, boxes, (0.94, 0.0)):
                total += visible.sum()
                hit += (p[visible] >= 0.85).sum()
    assert total > 100, "the scenes should show agents"
    print(f"line-of-sight agent box cells occupied: {hit}/{total} = {hit / total:.3f}")
    assert hit / total >= 0.90


def test_road_ahead_is_free_and_behind_a_large_box_is_unknown(built):
    nusc, store = built
    ahead_free, ahead_total, behind_unknown, behind_total = 0, 0, 0, 0
    xs, ys = GRID.cell_centres()
    for name in store.scene_names():
        scene = store.scene(name)
        for stamp, _, boxes in key_frame_boxes(nusc, name):
            p = uint8_to_probability(scene.ogm[frame_at(scene, stamp)])
            agents = np.any([footprint_mask(GRID, b, l, w, margin=1.0) for b, l, w, _, _ in boxes]
                            or [np.zeros(GRID.shape, bool)], axis=0)
            lane = (xs > 4.0) & (xs < 12.0) & (np.abs(ys) < 1.0) & ~agents
            ahead_total += lane.sum()
            ahead_free += (p[lane] < 0.2).sum()
            for b, l, w, h, _ in boxes:
                if l < 4.0 or h < 1.4:
                    continue
                # Cells 1-3 m further along the sensor's rays through the box centre.
                centre = b[:2, 3]
                d = np.hypot(*centre)
                if d < 4 or d > 15:
                    continue
                direction = centre / d
                far = d + max(l, w) / 2
                behind = np.zeros(GRID.shape, bool)
                for s in np.linspace(far + 1.0, far + 3.0, 7):
                    for off in np.linspace(-0.3, 0.3, 3):
                        pt = direction * s + off * np.array([-direction[1], direction[0]])
                        r, c, inside = GRID.cells_from_ego(pt[:, None])
                        if inside[0]:
                            behind[r[0], c[0]] = True
                behind &= ~agents
                behind_total += behind.sum()
                behind_unknown += ((p[behind] >= 0.2) & (p[behind] < 0.85)).sum()
    print(f"road ahead free: {ahead_free}/{ahead_total}; behind large boxes unknown: "
          f"{behind_unknown}/{behind_total}")
    assert ahead_total > 50 and ahead_free / ahead_total >= 0.9
    assert behind_total > 10 and behind_unknown / behind_total >= 0.7


def test_map_drivable_area_lies_under_free_road_cells(built, sim_nuscenes_root):
    """Free OGM cells where the lidar saw drivable surface (lidarseg) are drivable in the map."""
    nusc, store = built
    from nuscenes.utils.data_classes import LidarPointCloud

    index = {c["name"]: c["index"] for c in nusc.category}
    agree, total = 0, 0
    for name in store.scene_names():
        scene = store.scene(name)
        for stamp, _, _ in key_frame_boxes(nusc, name):
            k = frame_at(scene, stamp)
            sd = next(s for s in nusc.sample_data if s["timestamp"] == stamp and "LIDAR" in s["filename"])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pts = LidarPointCloud.from_file(str(sim_nuscenes_root / sd["filename"])).points
            seg = nusc.get("lidarseg", nusc.field2token("lidarseg", "sample_data_token", sd["token"])[0])
            labels = np.fromfile(str(sim_nuscenes_root / seg["filename"]), dtype=np.uint8)
            ego = transform_matrix(cs["translation"], cs["rotation"])[:3, :3] @ pts[:3] + np.array(cs["translation"])[:, None]
            road = labels == index["flat.driveable_surface"]
            r, c, inside = GRID.cells_from_ego(ego[:2, road])
            cells = np.zeros(GRID.shape, bool)
            cells[r[inside], c[inside]] = True
            p = uint8_to_probability(scene.ogm[k])
            cells &= p < 0.2
            drivable = scene.map[k, 0] > 0
            total += cells.sum()
            agree += (cells & drivable).sum()
    print(f"free road cells on the map's drivable area: {agree}/{total} = {agree / total:.3f}")
    assert total > 500 and agree / total >= 0.9


def test_splits_follow_the_documented_rule(built):
    from ogmbench.data.sources.base import hash_split

    _, store = built
    for name in store.scene_names():
        assert store.scene(name).split == hash_split(name)


def test_bench_ground_against_lidarseg(sim_nuscenes_root):
    from click.testing import CliRunner

    from ogmbench.cli.main import main

    out = CliRunner().invoke(main, ["bench", "ground", "--dataroot", str(sim_nuscenes_root),
                                    "--json"])
    assert out.exit_code == 0, out.output
    import json

    g = json.loads(out.output)["ground"]["given"]
    s = g["methods"]["ogmbench"]["all"]
    assert g["sweeps"] > 100 and s["ground_points"] + s["nonground_points"] > 1_000_000
    assert s["nonground_precision"] > 0.97 and s["nonground_recall"] > 0.85
    assert s["ground_recall"] > 0.97


def test_nuscenes_and_waymo_builds_of_one_world_agree(sim_nuscenes_store, sim_waymo_root, tmp_path):
    """The same simulated world written in both formats gives the same grids: one geometry."""
    from ogmbench.data.build import BuildConfig
    from ogmbench.data.build_store import build_store
    from ogmbench.evaluation.metrics import image_similarity
    from ogmbench.data.sources.waymo import WaymoSource

    waymo_store = tmp_path / "waymo.zarr"
    build_store(WaymoSource(str(sim_waymo_root)), waymo_store, BuildConfig(cameras=("FRONT",)),
                workers=1, progress=False)
    a, b = OgmStore.open(sim_nuscenes_store), OgmStore.open(waymo_store)
    assert a.scene_names() == b.scene_names()
    for name in a.scene_names():
        sa, sb = a.scene(name), b.scene(name)
        ta, tb = sa.timestamp_us[:], sb.timestamp_us[:]
        match = np.array([int(np.argmin(np.abs(tb - t))) for t in ta])
        assert np.all(np.abs(tb[match] - ta) < 1000)
        pa = uint8_to_probability(sa.ogm[:])
        pb = uint8_to_probability(sb.ogm[:])[match]
        # Skip the first second while the fused grids fill up.
        same = image_similarity(pa[10:], pb[10:]).mean()
        shifted = image_similarity(pa[10:-10], pb[20:]).mean()  # 1 s apart: what a mismatch costs
        print(f"{name}: IS nuScenes vs Waymo build, same time {same:.2f}; 1 s apart {shifted:.2f}")
        assert same < 3.0 and same < 0.25 * shifted


def test_map_raster_matches_a_direct_devkit_call_per_frame(sim_nuscenes_root):
    """One get_map_mask per scene, sampled per frame == get_map_mask(patch_angle=yaw) per frame."""
    from ogmbench.grid import yaw_of
    from ogmbench.data.sources.nuscenes import load_map

    source = NuScenesSource(str(sim_nuscenes_root), "v1.0-mini")
    layers = ("drivable_area", "ped_crossing", "stop_line")
    for info in source.scenes():
        reader = source.open_scene(info)
        raster = reader.map_rasterizer(GRID, layers)
        nusc_map = load_map(str(sim_nuscenes_root), info.location)
        sweeps = reader.sweeps()
        for sweep in sweeps[:: max(len(sweeps) // 4, 1)]:
            pose = sweep.global_from_ego
            extent = GRID.height * GRID.resolution
            direct = nusc_map.get_map_mask((pose[0, 3], pose[1, 3], extent, extent),
                                           np.degrees(yaw_of(pose)), list(layers),
                                           canvas_size=GRID.shape)[:, ::-1]  # rows: +y is up
            ours = raster(pose)
            assert direct[0].mean() > 0.1  # the ego drives on the drivable area
            assert (ours == direct).mean() >= 0.98


def test_a_store_recorded_with_the_old_origin_height_default_still_resumes():
    """Before, the record showed GroundParams' 1.84 where the height came from ego_from_sensor:
    that is not another option. A real other height (ground_origin_height) still is."""
    import copy

    from ogmbench.data.build import BuildConfig

    from ogmbench.data.build_store import option_differences
    from ogmbench.data.occupancy import OccupancyParams

    wanted = {"build": BuildConfig().to_attrs()}
    assert wanted["build"]["occupancy"]["ground"]["origin_height"] == "ego_from_sensor"
    old = copy.deepcopy(wanted)
    old["build"]["occupancy"]["ground"]["origin_height"] = 1.84
    assert option_differences(old, wanted) == []
    fixed = {"build": BuildConfig(occupancy=OccupancyParams(ground_origin_height=1.5)).to_attrs()}
    assert option_differences(old, fixed) != []
