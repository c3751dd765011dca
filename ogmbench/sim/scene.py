"""One simulated scene: its world, its agents' trajectories, and the box sets sensors see.

The world and the traffic depend only on (seed, scene index), never on the output format, so the
same scene written as nuScenes and as Waymo shows the same drive.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ogmbench.grid import transform_matrix
from ogmbench.sim import labels as L
from ogmbench.sim.agents import EGO_CENTRE_AHEAD_OF_REAR_AXLE, Trajectories, simulate_traffic
from ogmbench.sim.raycast import BoxScene
from ogmbench.sim.sensors import yaw_quaternion
from ogmbench.sim.world import World, generate_world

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

    def ego_yaw_xy(self, t: float) -> tuple[float, float, float]:
        """(x, y, yaw) of the ego frame origin (rear axle) in the local frame at time t."""
        pose, _, _ = self.traj.interpolate(t)
        x, y, yaw = pose[0]
        return (x - EGO_CENTRE_AHEAD_OF_REAR_AXLE * math.cos(yaw),
                y - EGO_CENTRE_AHEAD_OF_REAR_AXLE * math.sin(yaw), yaw)

    def global_from_ego(self, t: float, local: bool = True) -> np.ndarray:
        """<np.float64: 4, 4>; ``local=False`` gives the map frame (the writers' "global")."""
        x, y, yaw = self.ego_yaw_xy(t)
        if not local:
            x, y = x + self.map_offset[0], y + self.map_offset[1]
        return transform_matrix((x, y, 0.0), yaw_quaternion(yaw))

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


def make_scene(seed: int, index: int, seconds: float, layout: str | None = None) -> SceneSim:
    """Generate the world and simulate the traffic of one scene."""
    rng = scene_rng(seed, index)
    world = generate_world(rng, layout)
    traj = simulate_traffic(world, rng, seconds)
    location = LOCATIONS[index % len(LOCATIONS)]
    tile = index // len(LOCATIONS)
    # scenes of one location tile its map in a row of 1 km cells, all coordinates positive
    offset = (TILE * (1.5 + tile), TILE * 1.5)
    return SceneSim(seed, index, f"scene-sim{seed % 100000:05d}-{index:04d}", location, world, traj, offset)
