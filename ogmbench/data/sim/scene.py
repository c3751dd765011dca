"""One simulated scene: its world, its agents' trajectories, and the box sets sensors see.

The world and the traffic depend only on (seed, scene index), never on the output format, so the
same scene written as nuScenes and as Waymo shows the same drive.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ogmbench import libm
from ogmbench.data.sim import labels as L
from ogmbench.data.sim.agents import EGO_CENTRE_AHEAD_OF_REAR_AXLE, Trajectories, simulate_traffic
from ogmbench.data.sim.lidar import yaw_quaternion
from ogmbench.data.sim.rays import BoxScene
from ogmbench.data.sim.terrain import (TERRAINS, generate_height, heights_at, terrain_rng,
                                       tile_bounds)
from ogmbench.data.sim.world import World, generate_world
from ogmbench.grid import transform_matrix

LOCATIONS = ("boston-seaport", "singapore-onenorth", "singapore-queenstown", "singapore-hollandvillage")
TILE = 1000.0  # m between scene worlds that share one location's map
# ego body for the sensors (m): lower body, cabin (narrower, shorter, offset back from the centre)
EGO_BODY_HEIGHT, EGO_CABIN_HEIGHT, EGO_CABIN_LENGTH, EGO_CABIN_WIDTH, EGO_CABIN_OFFSET = 0.95, 1.45, 2.0, 1.1, -0.2


@dataclass
class SceneSim:
    """A scene ready for the writers.

    :param map_offset: (x, y) added to local coordinates to get the map ("global") frame, so every
        scene of a location has its own patch of that location's map.
    """

    seed: int
    index: int
    name: str
    location: str
    world: World
    traj: Trajectories
    map_offset: tuple[float, float]
    # --terrain varied: the drawn terrain parameters and each agent's ground clearance (m)
    terrain: dict | None = None
    clearance: np.ndarray | None = None

    def ground_height(self, x, y) -> np.ndarray:
        """<np.float64: n> ground heights at local (x, y) (<n> each); zeros on flat ground."""
        x = np.atleast_1d(np.asarray(x, dtype=np.float64))
        y = np.atleast_1d(np.asarray(y, dtype=np.float64))
        w = self.world
        if w.height is None:
            return np.zeros(x.shape)
        return heights_at(w.height, w.ground_origin[0], w.ground_origin[1], w.ground_res, x, y)

    def agent_base(self, t: float) -> np.ndarray:
        """<np.float64: n_agents> ground height under each agent's centre at t (zeros when flat;
        index 0 is the ego's box centre)."""
        pose, _, _ = self.traj.interpolate(t)
        return self.ground_height(pose[:, 0], pose[:, 1])

    def ego_yaw_xy(self, t: float) -> tuple[float, float, float]:
        """(x, y, yaw) of the ego frame origin (rear axle) in the local frame at time t."""
        pose, _, _ = self.traj.interpolate(t)
        x, y, yaw = pose[0]
        return (x - EGO_CENTRE_AHEAD_OF_REAR_AXLE * math.cos(yaw),
                y - EGO_CENTRE_AHEAD_OF_REAR_AXLE * math.sin(yaw), yaw)

    def global_from_ego(self, t: float, local: bool = True) -> np.ndarray:
        """<np.float64: 4, 4>; ``local=False`` gives the map frame (the writers' "global")."""
        x, y, yaw = self.ego_yaw_xy(t)
        # the ego stays level (yaw only); on terrain its frame sits on the ground under its box centre
        z = 0.0 if self.terrain is None else float(self.agent_base(t)[0])
        if not local:
            x, y = x + self.map_offset[0], y + self.map_offset[1]
        return transform_matrix((x, y, z), yaw_quaternion(yaw))

    def boxes_at(self, t: float) -> tuple[BoxScene, int]:
        """Statics, the agents present at t and the ego body (the last two boxes; the index of the
        first of them is returned, for ``exclude``)."""
        st = self.world.statics
        pose, _, present = self.traj.interpolate(t)
        specs = self.traj.specs
        idx = [i for i in range(1, len(specs)) if present[i]]
        size = np.array([[specs[i].length, specs[i].width, specs[i].height] for i in idx] or np.zeros((0, 3)))
        centre = np.zeros((len(idx), 3))
        if idx:
            centre[:, :2] = pose[idx, :2]
            centre[:, 2] = size[:, 2] / 2
        base_ego = 0.0
        if self.terrain is not None:
            base = self.agent_base(t)
            base_ego = float(base[0])
            if idx:
                # vehicles ride ``clearance`` above the ground under their centre: the box is the
                # body only, from base + clearance to base + height
                clr = self.clearance[idx]
                size[:, 2] = size[:, 2] - clr
                centre[:, 2] = base[idx] + clr + size[:, 2] / 2
        yaw = pose[idx, 2] if idx else np.zeros(0)
        lab = np.array([L.INDEX[L.KINDS[specs[i].kind][0]] for i in idx], np.int64)
        rgb = np.array([specs[i].rgb for i in idx], np.uint8).reshape(-1, 3)
        # the ego body as lidar sees it: lower body and a narrower cabin, so the lowest beams
        # clear the roof to the sides (as they do on the nuScenes car) and hit the bonnet ahead
        e = specs[0]
        c, s_ = math.cos(pose[0, 2]), math.sin(pose[0, 2])
        cab = pose[0, :2] + EGO_CABIN_OFFSET * np.array([c, s_])
        ego_c = np.array([[pose[0, 0], pose[0, 1], EGO_BODY_HEIGHT / 2],
                          [cab[0], cab[1], EGO_CABIN_HEIGHT / 2]])
        if self.terrain is not None:
            ego_c[:, 2] += base_ego
        ego_size = np.array([[e.length, e.width, EGO_BODY_HEIGHT], [EGO_CABIN_LENGTH, EGO_CABIN_WIDTH, EGO_CABIN_HEIGHT]])
        boxes = BoxScene(np.concatenate([st.centre, centre, ego_c]),
                         np.concatenate([st.size, size, ego_size]),
                         np.concatenate([st.yaw, yaw, [pose[0, 2]] * 2]),
                         np.concatenate([st.label, lab, [L.EGO] * 2]),
                         np.concatenate([st.rgb, rgb, np.array([e.rgb] * 2, np.uint8)]),
                         np.concatenate([np.full(len(st.yaw), -1), idx, [0, 0]]).astype(np.int64))
        return boxes, len(boxes.yaw) - 2


def scene_rng(seed: int, index: int) -> np.random.Generator:
    """The one generator of scene ``index`` under ``seed`` (independent of all other scenes)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), 0x51D]))


VEHICLE_KINDS = ("car", "van", "truck", "bus", "parked")


def make_scene(seed: int, index: int, seconds: float, layout: str | None = None,
               terrain: str = "flat") -> SceneSim:
    """Generate the world and simulate the traffic of one scene.

    :param terrain: "flat" (the plane z = 0) or "varied" (:mod:`ogmbench.data.sim.terrain`; the same
        roads, statics and traffic as "flat", on relief drawn from a generator of its own).
    """
    if terrain not in TERRAINS:
        raise ValueError(f"unknown terrain {terrain!r}; choose from {TERRAINS}")
    rng = scene_rng(seed, index)
    world = generate_world(rng, layout)
    traj = simulate_traffic(world, rng, seconds)
    terrain_params = clearance = None
    if terrain == "varied":
        t_rng = terrain_rng(seed, index)
        height, terrain_params = generate_height(t_rng, world.ground, world.ground_origin, world.ground_res)
        world.height = height
        world.height_bounds = tile_bounds(height, world.ground_res)
        _seat_statics(world)
        clearance = np.array([float(t_rng.uniform(0.15, 0.30)) if s.kind in VEHICLE_KINDS and i > 0 else 0.0
                              for i, s in enumerate(traj.specs)])
    location = LOCATIONS[index % len(LOCATIONS)]
    tile = index // len(LOCATIONS)
    # scenes of one location tile its map in a row of 1 km cells, all coordinates positive
    offset = (TILE * (1.5 + tile), TILE * 1.5)
    return SceneSim(seed, index, f"scene-sim{seed % 100000:05d}-{index:04d}", location, world, traj, offset,
                    terrain_params, clearance)


def _seat_statics(world: World) -> None:
    """Lower every static box onto the terrain: its base 5 cm below the lowest ground under its
    footprint (corners and centre), so none floats; the ground hides what is sunk."""
    st = world.statics
    c, s = libm.cos(st.yaw), libm.sin(st.yaw)
    xs, ys = [st.centre[:, 0]], [st.centre[:, 1]]
    for a in (-0.5, 0.5):
        for b in (-0.5, 0.5):
            xs.append(st.centre[:, 0] + c * a * st.size[:, 0] - s * b * st.size[:, 1])
            ys.append(st.centre[:, 1] + s * a * st.size[:, 0] + c * b * st.size[:, 1])
    h = heights_at(world.height, world.ground_origin[0], world.ground_origin[1], world.ground_res,
                   np.concatenate(xs), np.concatenate(ys)).reshape(5, -1)
    st.centre[:, 2] += h.min(axis=0) - 0.05
