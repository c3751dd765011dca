"""A reproducible LiDAR sweep for kernel benchmarks and self-checks (no dataset needed).

An HDL-32E-like spinning LiDAR (32 beams from -30.67 to +10.67 degrees, mounted 1.84 m above the
ground at the nuScenes LIDAR_TOP position and yaw) inside a street: flat ground, building rows on
both sides, parked and moving cars, poles. Returns are exact ray/box and ray/plane intersections
computed with NumPy; rays that hit nothing within range give no return, as on a real sensor.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ogmbench.grid import apply_transform, invert_transform, transform_matrix

# nuScenes LIDAR_TOP mounting, rounded: 0.94 m ahead of the rear axle, 1.84 m up, yawed -90°.
LIDAR_TOP_TRANSLATION = (0.94, 0.0, 1.84)
LIDAR_TOP_ROTATION = (0.7071067811865476, 0.0, 0.0, -0.7071067811865476)  # [w, x, y, z]
HDL32_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)


@dataclass
class SyntheticSweep:
    """One sweep and its ground truth.

    :param points: <np.float32: 5, n> x, y, z, intensity, ring in the SENSOR frame.
    :param is_ground: <np.bool: n> true label of each return.
    :param ego_from_sensor: <np.float64: 4, 4>.
    :param boxes: <np.float64: m, 7> obstacle boxes (cx, cy, cz, length, width, height, yaw) in the ego frame.
    """

    points: np.ndarray
    is_ground: np.ndarray
    ego_from_sensor: np.ndarray
    boxes: np.ndarray


def street_boxes(rng: np.random.Generator) -> np.ndarray:
    """Obstacles of a street scene in the ego frame: <np.float64: m, 7> (cx, cy, cz, l, w, h, yaw)."""
    boxes = []
    for side in (-1, 1):  # building rows with gaps
        x = -60.0
        while x < 60.0:
            length = rng.uniform(8, 25)
            depth = rng.uniform(8, 15)
            offset = rng.uniform(9, 13)
            height = rng.uniform(6, 20)
            boxes.append((x + length / 2, side * (offset + depth / 2), height / 2, length, depth,
                          height, 0.0))
            x += length + rng.uniform(1, 6)
    for _ in range(14):  # cars: parked along the curbs and driving in the lanes
        lane = rng.choice([-6.5, -1.8, 1.8, 6.5])
        x = rng.uniform(-40, 40)
        if abs(x) < 4 and abs(lane) < 3:
            continue  # that is where the ego is
        boxes.append((x, lane + rng.uniform(-0.3, 0.3), 0.78, 4.5, 1.85, 1.56,
                      rng.uniform(-0.1, 0.1)))
    for _ in range(10):  # poles
        boxes.append((rng.uniform(-40, 40), rng.choice([-8.5, 8.5]), 2.5, 0.3, 0.3, 5.0, 0.0))
    return np.array(boxes, dtype=np.float64)


def _ray_box_distance(origin: np.ndarray, dirs: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Entry distance of rays into an oriented box (slab method), +inf where they miss.

    :param origin: <np.float64: 3> common ray origin. :param dirs: <np.float64: 3, n> unit directions.
    """
    cx, cy, cz, length, width, height, yaw = box
    c, s = np.cos(-yaw), np.sin(-yaw)
    ox, oy = origin[0] - cx, origin[1] - cy
    o = np.array([c * ox - s * oy, s * ox + c * oy, origin[2] - cz])
    d = np.stack([c * dirs[0] - s * dirs[1], s * dirs[0] + c * dirs[1], dirs[2]])
    half = np.array([length, width, height])[:, None] / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o[:, None]) / d
        t2 = (half - o[:, None]) / d
    t_near = np.nanmax(np.minimum(t1, t2), axis=0)
    t_far = np.nanmin(np.maximum(t1, t2), axis=0)
    hit = (t_near <= t_far) & (t_far > 0)
    return np.where(hit, np.maximum(t_near, 0.0), np.inf)


def synthetic_sweep(n_points: int = 35_000, seed: int = 0, max_range: float = 70.0,
                    range_noise: float = 0.02) -> SyntheticSweep:
    """Ray-cast one street sweep with exactly ``n_points`` returns over a full revolution.

    Azimuth steps are chosen so that at least ``n_points`` rays return; the returns are then
    thinned evenly (in azimuth order) to ``n_points``.
    """
    rng = np.random.default_rng(seed)
    boxes = street_boxes(rng)
    ego_from_sensor = transform_matrix(LIDAR_TOP_TRANSLATION, LIDAR_TOP_ROTATION)
    origin = ego_from_sensor[:3, 3]
    n_az = int(np.ceil(n_points / 32 / 0.6))  # upward beams often see only sky
    while True:
        az = np.linspace(-np.pi, np.pi, n_az, endpoint=False)
        el = np.radians(HDL32_ELEVATIONS_DEG)
        az_g, el_g = np.meshgrid(az, el, indexing="ij")  # azimuth-major, like a spinning sensor
        ring = np.broadcast_to(np.arange(32), az_g.shape).ravel()
        dirs_sensor = np.stack([np.cos(el_g) * np.cos(az_g), np.cos(el_g) * np.sin(az_g),
                                np.sin(el_g)]).reshape(3, -1)
        dirs = ego_from_sensor[:3, :3] @ dirs_sensor
        dist = np.full(dirs.shape[1], np.inf)
        with np.errstate(divide="ignore"):
            t_ground = np.where(dirs[2] < 0, -origin[2] / dirs[2], np.inf)
        for box in boxes:
            dist = np.minimum(dist, _ray_box_distance(origin, dirs, box))
        is_ground = t_ground < dist
        dist = np.minimum(dist, t_ground)
        ok = dist <= max_range
        if np.count_nonzero(ok) >= n_points:
            break
        n_az = int(n_az * 1.2) + 1
    dist = dist + rng.normal(0.0, range_noise, dist.shape)
    returns = np.flatnonzero(ok)  # thin evenly to n_points, keeping the full revolution
    idx = returns[np.linspace(0, returns.size - 1, n_points).round().astype(np.int64)]
    pts_ego = origin[:, None] + dirs[:, idx] * dist[idx]
    points = np.empty((5, idx.size), dtype=np.float32)
    points[:3] = apply_transform(invert_transform(ego_from_sensor), pts_ego)
    points[3] = rng.uniform(0, 100, idx.size)
    points[4] = ring[idx]
    return SyntheticSweep(points, is_ground[idx].copy(), ego_from_sensor, boxes)
