"""nuScenes map-expansion JSON (version 1.3) for simulated worlds.

One file per location, ``<dataroot>/maps/expansion/<location>.json``, holding every scene of that
location (each scene's world sits in its own tile, see ``scene.TILE``). Polygon layers written:
drivable_area, lane, ped_crossing, walkway, stop_line; road_segment, road_block, carpark_area and
the line layers are present and empty. The file says it is simulated (``"simulated": true``).
"""
from __future__ import annotations

import hashlib
import json
import os

import numpy as np

POLYGON_LAYERS = ("drivable_area", "lane", "ped_crossing", "walkway", "stop_line")


def token(*parts) -> str:
    """A deterministic 32-hex-digit token (the nuScenes token format) from its parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def scene_map_geometry(scene) -> dict:
    """The map polygons of one scene in the map frame, as plain lists (picklable, JSON-ready).

    :return: dict layer -> list of polygons, each a list of [x, y]; plus ``stop_line_kind`` and
        ``stop_line_crosswalks`` (indices into this scene's ped_crossing list).
    """
    w = scene.world
    off = np.asarray(scene.map_offset)
    conv = lambda polys: [np.round(np.asarray(p) + off, 3).tolist() for p in polys]
    kinds = []
    for cws in w.stop_line_crosswalks:
        ci = next((i for i, c in enumerate(w.crossings) if set(cws) & set(c.crosswalks)), 0)
        kinds.append("STOP_SIGN" if w.crossings[ci].kind == "stop" else "PED_CROSSING")
    return {"scene": scene.name, "drivable_area": conv(w.drivable), "lane": conv(w.lanes),
            "ped_crossing": conv(w.ped_crossings), "walkway": conv(w.walkways),
            "stop_line": conv(w.stop_lines), "stop_line_kind": kinds,
            "stop_line_crosswalks": [list(c) for c in w.stop_line_crosswalks]}


def build_map_json(location: str, scenes_geometry: list[dict]) -> dict:
    """The map-expansion document of one location from its scenes' geometry."""
    nodes, polygons = [], []
    doc = {"version": "1.3", "simulated": True,
           "description": f"ogmbench simulated world stored under the nuScenes location name {location}; "
                          "not the real map.",
           "polygon": polygons, "line": [], "node": nodes}
    for layer in ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway",
                  "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
                  "lane_connector"):
        doc[layer] = []
    doc["arcline_path_3"] = {}
    doc["connectivity"] = {}

    def polygon(key, pts) -> str:
        toks = []
        for k, (x, y) in enumerate(pts):
            t = token(location, key, "node", k)
            nodes.append({"token": t, "x": float(x), "y": float(y)})
            toks.append(t)
        pt = token(location, key, "polygon")
        polygons.append({"token": pt, "exterior_node_tokens": toks, "holes": []})
        return pt

    xs, ys = [0.0], [0.0]
    for g in scenes_geometry:
        sc = g["scene"]
        for p in g["drivable_area"] + g["walkway"]:
            a = np.asarray(p)
            xs.append(float(a[:, 0].max()))
            ys.append(float(a[:, 1].max()))
        doc["drivable_area"].append({"token": token(location, sc, "drivable_area"),
                                     "polygon_tokens": [polygon((sc, "da", i), p)
                                                        for i, p in enumerate(g["drivable_area"])]})
        for i, p in enumerate(g["lane"]):
            doc["lane"].append({"token": token(location, sc, "lane", i), "polygon_token": polygon((sc, "lane", i), p),
                                "lane_type": "CAR", "from_edge_line_token": None, "to_edge_line_token": None,
                                "left_lane_divider_segments": [], "right_lane_divider_segments": []})
        pc_tokens = []
        for i, p in enumerate(g["ped_crossing"]):
            t = token(location, sc, "ped_crossing", i)
            pc_tokens.append(t)
            doc["ped_crossing"].append({"token": t, "polygon_token": polygon((sc, "pc", i), p),
                                        "road_segment_token": None})
        for i, p in enumerate(g["walkway"]):
            doc["walkway"].append({"token": token(location, sc, "walkway", i),
                                   "polygon_token": polygon((sc, "walkway", i), p)})
        for i, p in enumerate(g["stop_line"]):
            kind = g["stop_line_kind"][i]
            doc["stop_line"].append({"token": token(location, sc, "stop_line", i),
                                     "polygon_token": polygon((sc, "sl", i), p), "stop_line_type": kind,
                                     "ped_crossing_tokens": ([pc_tokens[c] for c in g["stop_line_crosswalks"][i]]
                                                             if kind == "PED_CROSSING" else []),
                                     "traffic_light_tokens": [], "road_block_token": None})
    doc["canvas_edge"] = [float(np.ceil(max(xs) + 100)), float(np.ceil(max(ys) + 100))]
    return doc


def write_map_json(dataroot: str, location: str, scenes_geometry: list[dict]) -> str:
    """Write ``maps/expansion/<location>.json``; returns its path."""
    d = os.path.join(dataroot, "maps", "expansion")
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, f"{location}.json")
    with open(path, "w") as f:
        # dumps, not dump: the same text, from the C encoder (dump always takes the Python one)
        f.write(json.dumps(build_map_json(location, scenes_geometry), separators=(",", ":")))
    return path
