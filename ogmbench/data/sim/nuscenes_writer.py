"""Write simulated scenes as a nuScenes dataroot that ``nuscenes.nuscenes.NuScenes`` loads.

Layout (nuScenes v1.0 with nuScenes-lidarseg)::

    <dataroot>/<version>/{category,attribute,visibility,instance,sensor,calibrated_sensor,
                          ego_pose,log,scene,sample,sample_data,sample_annotation,map,lidarseg}.json
    <dataroot>/<version>/splits.json          custom splits sim_train / sim_val / sim_test
    <dataroot>/<version>/ogmbench_sim.json    how it was made (seed, config, simulator)
    <dataroot>/samples/<CHANNEL>/...          key frames (2 Hz)
    <dataroot>/sweeps/<CHANNEL>/...           the rest (LIDAR_TOP 20 Hz, cameras 12 Hz)
    <dataroot>/lidarseg/<version>/<sample_data_token>_lidarseg.bin   uint8 per point, every lidar file
    <dataroot>/maps/<token>.png               tiny placeholder raster of the map table
    <dataroot>/maps/expansion/<location>.json map expansion v1.3

:func:`write_scene` runs in a worker per scene and returns its table records;
:func:`write_tables` merges them in the parent.
"""
from __future__ import annotations

import json
import math
import os

import cv2
import numpy as np

from ogmbench.data.sim import labels as L
from ogmbench.data.sim import camera, lidar
from ogmbench.data.sim.map_expansion import scene_map_geometry, token, write_map_json
from ogmbench.data.sim.scene import LOCATIONS, SceneSim

LIDAR_HZ, CAMERA_HZ, SAMPLE_HZ = 20, 12, 2
ANNOTATION_RANGE = 60.0  # m from the ego, as nuScenes annotates within its sensors' reach
SPLIT_NAMES = ("sim_train", "sim_val", "sim_test")


def split_of(index: int) -> str:
    """Deterministic split of scene ``index``: of every 8 scenes, 6 train, 1 val, 1 test."""
    return {6: "sim_val", 7: "sim_test"}.get(index % 8, "sim_train")


def scene_start_us(seed: int, index: int) -> int:
    """First timestamp (microseconds) of a scene: distinct per scene, fixed by (seed, index)."""
    return 1_600_000_000_000_000 + (seed % 1000) * 86_400_000_000 + index * 3_600_000_000


def _visibility(n_points: int) -> str:
    return "4" if n_points >= 40 else "3" if n_points >= 10 else "2" if n_points >= 3 else "1"


def write_scene(sc: SceneSim, dataroot: str, version: str, seconds: float, cam_size=(800, 450),
                all_cameras: bool = False, progress=None) -> dict:
    """Render and write one scene's files; return its table records (lists per table name)."""
    seed, idx = sc.seed, sc.index
    tok = lambda *p: token("ogmbench-sim", seed, idx, *p)
    logname = f"sim-s{seed}-{idx:04d}"
    t0 = scene_start_us(seed, idx)
    n_samples = int(round(seconds * SAMPLE_HZ)) + 1
    duration = (n_samples - 1) / SAMPLE_HZ
    rng = np.random.default_rng(np.random.SeedSequence([seed, idx, 0x11DA7]))
    T = {k: [] for k in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                         "sample_annotation", "instance", "lidarseg")}
    log_tok = tok("log")
    os.makedirs(os.path.join(dataroot, "lidarseg", version), exist_ok=True)
    T["log"].append({"token": log_tok, "logfile": logname, "vehicle": "ogmbench-sim-ego",
                     "date_captured": "2020-09-13", "location": sc.location})
    sample_toks = [tok("sample", k) for k in range(n_samples)]
    for k in range(n_samples):
        T["sample"].append({"token": sample_toks[k], "timestamp": t0 + k * 1_000_000 // SAMPLE_HZ,
                            "scene_token": tok("scene"), "prev": sample_toks[k - 1] if k else "",
                            "next": sample_toks[k + 1] if k + 1 < n_samples else ""})
    cams = camera.nuscenes_cameras(cam_size[0], cam_size[1], all_cameras)
    channels = [(lidar.HDL32E.name, lidar.HDL32E, LIDAR_HZ)] + [(c.channel, c, CAMERA_HZ) for c in cams]
    for ch, spec, _ in channels:
        T["calibrated_sensor"].append({
            "token": tok("cs", ch), "sensor_token": token("ogmbench-sim", "sensor", ch),
            "translation": [float(v) for v in spec.translation], "rotation": [float(v) for v in spec.rotation],
            "camera_intrinsic": spec.intrinsic.tolist() if isinstance(spec, camera.CameraSpec) else []})
    ann_counts: dict[int, list[str]] = {}
    for ch, spec, hz in channels:
        n = int(round(duration * hz)) + 1
        per_sample = hz // SAMPLE_HZ
        sd_toks = [tok("sd", ch, k) for k in range(n)]
        for k in range(n):
            t = k / hz
            ts = t0 + int(round(k * 1_000_000 / hz))
            key = k % per_sample == 0
            sample_i = min(int(math.ceil(k / per_sample)), n_samples - 1)
            folder = "samples" if key else "sweeps"
            ext = "pcd.bin" if ch == "LIDAR_TOP" else "jpg"
            fname = f"{folder}/{ch}/{logname}__{ch}__{ts}.{ext}"
            os.makedirs(os.path.join(dataroot, folder, ch), exist_ok=True)
            g_from_ego_local = sc.global_from_ego(t)
            boxes, ego_box = sc.boxes_at(t)
            if ch == "LIDAR_TOP":
                ret = lidar.nuscenes_sweep(spec, g_from_ego_local, boxes, sc.world, rng)
                ret.points.tofile(os.path.join(dataroot, fname))
                seg = f"lidarseg/{version}/{sd_toks[k]}_lidarseg.bin"
                ret.label.astype(np.uint8).tofile(os.path.join(dataroot, seg))
                # the devkit finds a sweep's labels by its sample_data token (lidarseg.token ==
                # sample_data_token in the real dataset)
                T["lidarseg"].append({"token": sd_toks[k], "sample_data_token": sd_toks[k], "filename": seg})
                width = height = 0
                if key:
                    _annotate(sc, T, tok, sample_i, t, ret, ann_counts)
            else:
                rgb, _, _, _ = camera.render(spec, g_from_ego_local, boxes, sc.world, exclude=ego_box)
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
                with open(os.path.join(dataroot, fname), "wb") as f:
                    f.write(buf.tobytes())
                width, height = spec.width, spec.height
            g = sc.global_from_ego(t, local=False)
            T["ego_pose"].append({"token": sd_toks[k], "timestamp": ts,
                                  "translation": [float(g[0, 3]), float(g[1, 3]), float(g[2, 3])],
                                  "rotation": lidar.yaw_quaternion(math.atan2(g[1, 0], g[0, 0]))})
            T["sample_data"].append({
                "token": sd_toks[k], "sample_token": sample_toks[sample_i], "ego_pose_token": sd_toks[k],
                "calibrated_sensor_token": tok("cs", ch), "timestamp": ts,
                "fileformat": "pcd" if ch == "LIDAR_TOP" else "jpg", "is_key_frame": bool(key),
                "height": height, "width": width, "filename": fname,
                "prev": sd_toks[k - 1] if k else "", "next": sd_toks[k + 1] if k + 1 < n else ""})
            if progress is not None:
                progress()
    _link_instances(sc, T, tok, ann_counts)
    T["scene"].append({"token": tok("scene"), "log_token": log_tok, "nbr_samples": n_samples,
                       "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                       "name": sc.name,
                       "description": f"ogmbench simulated scene (seed {seed}, index {idx}): layout "
                                      f"{sc.world.layout}, lanes {list(sc.world.lanes_per_direction)}; "
                                      f"split {split_of(idx)}; simulated world under the name {sc.location}"})
    T["_map"] = scene_map_geometry(sc)
    T["_meta"] = {"scene": sc.name, "layout": sc.world.layout, "location": sc.location,
                  "split": split_of(idx), "guard_events": sc.traj.guard_events}
    return T


def _annotate(sc: SceneSim, T: dict, tok, sample_i: int, t: float, ret: lidar.LidarReturn, ann_counts) -> None:
    pose, speed, present = sc.traj.interpolate(t)
    ego = pose[0]
    counts = np.bincount(ret.instance[ret.instance >= 0], minlength=len(sc.traj.specs))
    off = sc.map_offset
    base = sc.agent_base(t)  # zeros on flat ground
    for i in range(1, len(sc.traj.specs)):
        if not present[i] or counts[i] == 0 or math.hypot(*(pose[i, :2] - ego[:2])) > ANNOTATION_RANGE:
            continue
        spec = sc.traj.specs[i]
        _, _, moving_attr, still_attr = L.KINDS[spec.kind]
        attr = moving_attr if speed[i] > 0.3 else still_attr
        a_tok = tok("ann", i, sample_i)
        T["sample_annotation"].append({
            "token": a_tok, "sample_token": tok("sample", sample_i), "instance_token": tok("instance", i),
            "visibility_token": _visibility(int(counts[i])), "attribute_tokens": [token("ogmbench-sim", "attribute", attr)],
            "translation": [float(pose[i, 0] + off[0]), float(pose[i, 1] + off[1]), float(base[i]) + spec.height / 2],
            "size": [spec.width, spec.length, spec.height], "rotation": lidar.yaw_quaternion(float(pose[i, 2])),
            "prev": "", "next": "", "num_lidar_pts": int(counts[i]), "num_radar_pts": 0})
        ann_counts.setdefault(i, []).append(a_tok)


def _link_instances(sc: SceneSim, T: dict, tok, ann_counts) -> None:
    by_tok = {a["token"]: a for a in T["sample_annotation"]}
    for i, toks in sorted(ann_counts.items()):
        for a, b in zip(toks[:-1], toks[1:]):
            by_tok[a]["next"] = b
            by_tok[b]["prev"] = a
        cat = L.KINDS[sc.traj.specs[i].kind][0]
        T["instance"].append({"token": tok("instance", i), "category_token": token("ogmbench-sim", "category", cat),
                              "nbr_annotations": len(toks), "first_annotation_token": toks[0],
                              "last_annotation_token": toks[-1]})


def static_tables(channels: list[str]) -> dict:
    """Tables that do not depend on the scenes: category, attribute, visibility, sensor."""
    cat = [{"token": token("ogmbench-sim", "category", n), "name": n, "description": d, "index": i}
           for i, (n, d) in enumerate(L.LIDARSEG_CATEGORIES)]
    attr = [{"token": token("ogmbench-sim", "attribute", n), "name": n, "description": d} for n, d in L.ATTRIBUTES]
    vis = [{"token": str(i + 1), "level": lvl, "description": f"visibility of whole object is between {lvl}"}
           for i, lvl in enumerate(["v0-40", "v40-60", "v60-80", "v80-100"])]
    sensor = [{"token": token("ogmbench-sim", "sensor", ch), "channel": ch,
               "modality": "lidar" if ch.startswith("LIDAR") else "camera"} for ch in channels]
    return {"category": cat, "attribute": attr, "visibility": vis, "sensor": sensor}


def write_tables(dataroot: str, version: str, per_scene: list[dict], channels: list[str], meta: dict) -> None:
    """Merge the scenes' records, write all tables, the map table and the map expansion files."""
    tables = static_tables(channels)
    for name in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                 "sample_annotation", "instance", "lidarseg"):
        tables[name] = [r for T in per_scene for r in T[name]]
    by_loc: dict[str, list[str]] = {}
    for T in per_scene:
        by_loc.setdefault(T["log"][0]["location"], []).append(T["log"][0]["token"])
    os.makedirs(os.path.join(dataroot, "maps"), exist_ok=True)
    tables["map"] = []
    png = cv2.imencode(".png", np.zeros((8, 8), np.uint8))[1].tobytes()
    for loc in sorted(by_loc):
        mtok = token("ogmbench-sim", "map", loc)
        fname = f"maps/{mtok}.png"
        with open(os.path.join(dataroot, fname), "wb") as f:
            f.write(png)
        tables["map"].append({"token": mtok, "log_tokens": by_loc[loc], "category": "semantic_prior",
                              "filename": fname})
        write_map_json(dataroot, loc, [T["_map"] for T in per_scene if T["log"][0]["location"] == loc])
    for loc in LOCATIONS:  # every location the devkit knows, so tools that load them all work
        if loc not in by_loc:
            write_map_json(dataroot, loc, [])  # a valid map without polygons
    vdir = os.path.join(dataroot, version)
    os.makedirs(vdir, exist_ok=True)
    for name, recs in tables.items():
        with open(os.path.join(vdir, f"{name}.json"), "w") as f:
            json.dump(recs, f, indent=0, separators=(",", ":"))
    splits = {s: [T["_meta"]["scene"] for T in per_scene if T["_meta"]["split"] == s] for s in SPLIT_NAMES}
    with open(os.path.join(vdir, "splits.json"), "w") as f:
        json.dump(splits, f, indent=1)
    with open(os.path.join(vdir, "ogmbench_sim.json"), "w") as f:
        json.dump({**meta, "scenes": [T["_meta"] for T in per_scene]}, f, indent=1, sort_keys=True)
