"""Moving agents: vehicles with IDM car-following, stop lines and turns; pedestrians on sidewalks
and crosswalks; cyclists; and the ego vehicle's route with a varying speed profile.

Every agent follows a fixed path (a route of the :class:`~ogmbench.data.sim.world.World`) by arc
length ``s``. Each 50 ms step:

1. crossings hand out right of way (all-way stop at junctions, yield at mid-block crossings:
   a vehicle holding a crossing excludes pedestrians from its crosswalks and vice versa, and
   conflicting junction movements exclude each other);
2. every agent finds the nearest obstacle along its own path ahead (another agent's box that its
   swept width would touch, an unreleased stop line, the end of the ego's path) and applies the
   Intelligent Driver Model (Treiber et al. 2000) acceleration towards its desired speed, capped
   by the path's curvature speed;
3. a last geometric guard undoes any move that would make two boxes overlap (counted in
   ``Trajectories.guard_events``; it should stay near zero, the tests watch it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from ogmbench.data.sim.geometry import Path, obb_overlaps_many
from ogmbench.data.sim.world import PedRoute, VehicleRoute, World

DT = 0.05  # s: the LIDAR_TOP rate; cameras and the 10 Hz Waymo frames interpolate/subsample


# pedestrians passing each other (see TrafficSim._sidestep)
PED_SIDESTEP_GAP = 2.5     # m: a pedestrian this close ahead on one's path makes one step aside
PED_SIDESTEP_MAX = 0.7     # m off the path: stays on a 3.5-5 m sidewalk / crosswalk
PED_SIDESTEP_SPEED = 0.5   # m/s sideways
PED_SIDESTEP_HOLD = 2.0    # s the side is kept after the other one stops blocking
# what held an agent back in a step (Trajectories.extra["blocker"]; >= 0: that agent)
BLOCK_NONE, BLOCK_FIXED, BLOCK_GUARD = -1, -2, -3


@dataclass
class AgentSpec:
    """Body and driver of one agent. Sizes in metres; IDM parameters (v0 m/s, a, b m/s^2, T s, s0 m)."""

    kind: str
    length: float
    width: float
    height: float
    v0: float
    a: float
    b: float
    T: float
    s0: float
    rgb: tuple[int, int, int]


def draw_spec(rng: np.random.Generator, kind: str, limit: float) -> AgentSpec:
    """Sample the body and driver of an agent of ``kind``."""
    u = rng.uniform
    colour = tuple(int(c) for c in rng.integers(30, 230, size=3))
    if kind == "car":
        return AgentSpec(kind, u(4.2, 4.9), u(1.8, 2.0), u(1.45, 1.7), limit * u(0.85, 1.15), 1.6, 2.0,
                         u(1.1, 1.6), 2.0, colour)
    if kind == "van":
        return AgentSpec(kind, u(5.0, 5.6), u(2.0, 2.1), u(2.0, 2.5), limit * u(0.8, 1.05), 1.3, 2.0,
                         u(1.3, 1.7), 2.0, colour)
    if kind == "truck":
        return AgentSpec(kind, u(7.0, 10.0), u(2.4, 2.5), u(3.0, 3.8), limit * u(0.7, 0.95), 1.0, 1.6,
                         u(1.6, 2.0), 2.5, colour)
    if kind == "bus":
        return AgentSpec(kind, u(11.0, 12.5), 2.5, u(3.1, 3.3), limit * u(0.7, 0.9), 1.0, 1.6, 1.8, 2.5,
                         (200, 60, 40))
    if kind == "cyclist":
        return AgentSpec(kind, 1.8, 0.65, 1.75, u(4.0, 6.5), 1.0, 2.0, 1.0, 1.5, colour)
    if kind == "pedestrian":
        return AgentSpec(kind, u(0.5, 0.7), u(0.5, 0.7), u(1.6, 1.9), u(1.0, 1.6), 0.8, 1.5, 0.6, 0.5,
                         colour)
    if kind == "parked":
        return AgentSpec(kind, u(4.2, 4.8), u(1.8, 2.0), u(1.45, 1.7), 0.0, 0.0, 0.0, 0.0, 0.0, colour)
    raise ValueError(kind)


EGO_SPEC = AgentSpec("ego", 4.08, 1.73, 1.56, 10.0, 1.6, 2.0, 1.3, 2.0, (235, 235, 240))
EGO_CENTRE_AHEAD_OF_REAR_AXLE = 1.29  # m: Renault Zoe box centre relative to the ego frame origin


@dataclass
class _Agent:
    idx: int
    spec: AgentSpec
    route: VehicleRoute | PedRoute | None
    s: float
    v: float
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)   # x, y, yaw of the box centre
    stop_i: int = 0          # next stop on a VehicleRoute
    granted: bool = False    # holds the crossing of its next stop / its crosswalk
    wait_since: float = -1.0
    done: bool = False       # pedestrians: crossing behind them
    active: bool = True
    lat: float = 0.0         # pedestrians: sidestep, metres left of the path (+) or right (-)
    lat_goal: float = 0.0
    lat_for: int = -1        # the pedestrian it steps aside for
    lat_hold_until: float = -1.0  # keep the sidestep until then (s), so it lasts while passing
    is_ped: bool = field(init=False)

    def __post_init__(self):
        self.is_ped = self.spec.kind == "pedestrian"


@dataclass
class Trajectories:
    """Everything that moved, sampled every :data:`DT` seconds from t = 0.

    :param time: <np.float64: T> seconds. :param pose: <np.float64: T, N, 3> (x, y, yaw) of box
        centres in the local world frame. :param speed: <np.float64: T, N> m/s along the heading.
    :param present: <bool: T, N> whether agent n exists at step t. Agent 0 is the ego.
    ``extra["blocker"]`` <np.int64: T, N>: what held agent n back in the step from t to t + 1
    (another agent's index, or BLOCK_NONE / BLOCK_FIXED: stop line, curb, route end / BLOCK_GUARD).
    :param specs: N agent specs (``kind`` "ego", "car", "van", "truck", "bus", "cyclist",
        "pedestrian", "parked").
    """

    time: np.ndarray
    pose: np.ndarray
    speed: np.ndarray
    present: np.ndarray
    specs: list[AgentSpec]
    guard_events: int = 0
    ego_stops: int = 0
    extra: dict = field(default_factory=dict)

    def sizes(self) -> np.ndarray:
        """<np.float64: N, 3> (length, width, height)."""
        return np.array([[s.length, s.width, s.height] for s in self.specs], dtype=np.float64)

    def interpolate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pose <N, 3>, speed <N>, present <N>) at time t (linear; yaw along the short arc)."""
        f = t / DT
        k = int(min(max(math.floor(f), 0), len(self.time) - 2))
        w = min(max(f - k, 0.0), 1.0)
        p0, p1 = self.pose[k], self.pose[k + 1]
        dyaw = (p1[:, 2] - p0[:, 2] + math.pi) % (2 * math.pi) - math.pi
        pose = np.stack([p0[:, 0] + w * (p1[:, 0] - p0[:, 0]), p0[:, 1] + w * (p1[:, 1] - p0[:, 1]),
                         p0[:, 2] + w * dyaw], axis=1)
        speed = self.speed[k] + w * (self.speed[k + 1] - self.speed[k])
        present = self.present[k] & self.present[k + 1] if 0 < w < 1 else self.present[k + int(round(w))]
        return pose, speed, present


class _Ego:
    """The ego's speed plan: target speeds changing every 4-8 s, and optional stop events."""

    def __init__(self, rng, limit: float, seconds: float):
        self.changes = []
        t = 0.0
        while t < seconds + 10:
            self.changes.append((t, limit * float(rng.uniform(0.5, 1.05))))
            t += float(rng.uniform(4, 8))
        self.stop_at = float(rng.uniform(3, max(3.5, seconds - 5))) if rng.random() < 0.35 else None
        self.stop_for = float(rng.uniform(2, 5))
        self.stop_s = None
        self.stopped_since = None
        self.starts_standing = rng.random() < 0.3

    def target(self, t: float) -> float:
        v = self.changes[0][1]
        for tc, vc in self.changes:
            if tc <= t:
                v = vc
        return v


@nb.njit(cache=True)
def first_touch_on_paths(boxes, active, agent, s_from, n_samples, spacing, lat, margin_sq, reach,
                         path, points, heading, path_start, path_count, path_ds, path_length):
    """The first other agent's box each querying agent's path sweep touches.

    Querying agent q (row ``agent[q]`` of ``boxes``) samples its path ``path[q]`` at arc lengths
    ``s_k = s_from[q] + k * spacing[q]``, k = 0 .. n_samples[q] - 1, keeping those with
    s_k <= path_length[path[q]] + 5; a sample is the path's position at s_k (:meth:`Path.xy`)
    or, where ``lat[q]`` != 0, that position moved ``lat[q]`` to the left of the path's heading
    there (:meth:`Path.pose`). Sample k touches box j when the squared distance from it to j's
    rectangle is < ``margin_sq[q]``; only boxes with ``active[j]``, j != agent[q] and centres
    less than ``reach[q]`` apart (``np.hypot``) are tested. The arithmetic is that of the numpy
    version (``TrafficSim._leaders`` before this kernel), operation for operation.

    :param boxes: <np.float64: n, 5> (x, y, yaw, length, width). :param active: <bool: n>.
    :param agent, n_samples, path: <np.int64: Q>. :param s_from, spacing, lat, margin_sq, reach:
        <np.float64: Q>. :param points: <np.float64: P, 2> the vertices of every path, path p's
        ``points[path_start[p]:path_start[p] + path_count[p]]``; ``heading`` <np.float64: P> their
        headings; ``path_ds``, ``path_length`` <np.float64: n_paths> vertex spacing and length.
    :return: (first <np.int64: Q> the first touching sample k, -1 where none touches or no
        box is a candidate; leader <np.int64: Q> the lowest-numbered box touched by sample k).
    """
    n = boxes.shape[0]
    Q = agent.shape[0]
    first = np.full(Q, -1, np.int64)
    leader = np.full(Q, -1, np.int64)
    cos_b = np.empty(n)
    sin_b = np.empty(n)
    for j in range(n):
        cos_b[j] = math.cos(boxes[j, 2])
        sin_b[j] = math.sin(boxes[j, 2])
    cand = np.empty(n, np.int64)
    for q in range(Q):
        i = agent[q]
        m = 0
        for j in range(n):
            if active[j] and j != i and math.hypot(boxes[i, 0] - boxes[j, 0], boxes[i, 1] - boxes[j, 1]) < reach[q]:
                cand[m] = j
                m += 1
        if m == 0:
            continue
        p = path[q]
        p0 = path_start[p]
        hi = path_count[p] - 1.0
        ds = path_ds[p]
        for k in range(n_samples[q]):
            s = s_from[q] + k * spacing[q]
            if not s <= path_length[p] + 5.0:
                break  # samples only grow along the path
            f = min(max(s / ds, 0.0), hi)
            v = min(int(f), path_count[p] - 2)
            w = f - v
            x = points[p0 + v, 0] * (1 - w) + points[p0 + v + 1, 0] * w
            y = points[p0 + v, 1] * (1 - w) + points[p0 + v + 1, 1] * w
            if lat[q] != 0.0:
                h = heading[p0 + v] * (1 - w) + heading[p0 + v + 1] * w
                h = (h + math.pi) % (2 * math.pi) - math.pi
                x = x - lat[q] * math.sin(h)
                y = y + lat[q] * math.cos(h)
            for r in range(m):
                j = cand[r]
                c = cos_b[j]
                sn = sin_b[j]
                dx = x - boxes[j, 0]
                dy = y - boxes[j, 1]
                lx = max(abs(c * dx + sn * dy) - boxes[j, 3] / 2, 0.0)
                ly = max(abs(-sn * dx + c * dy) - boxes[j, 4] / 2, 0.0)
                if lx * lx + ly * ly < margin_sq[q]:
                    first[q] = k
                    leader[q] = j
                    break
            if first[q] >= 0:
                break
    return first, leader


class _PathTable:
    """Every path agents follow, packed for :func:`first_touch_on_paths` (vertices of all paths
    in one array; a path's number is its order of first use)."""

    def __init__(self):
        self.number: dict[int, int] = {}
        self.paths: list[Path] = []
        self.arrays = None

    def index(self, path: Path) -> int:
        k = self.number.get(id(path))
        if k is None:
            k = self.number[id(path)] = len(self.paths)
            self.paths.append(path)
            self.arrays = None
        return k

    def packed(self):
        """(points, heading, start, count, ds, length) as the kernel wants them."""
        if self.arrays is None:
            count = np.array([len(p.points) for p in self.paths], np.int64)
            start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
            self.arrays = (np.ascontiguousarray(np.concatenate([p.points for p in self.paths])),
                           np.concatenate([p._heading for p in self.paths]), start, count,
                           np.array([p.ds for p in self.paths]), np.array([p.length for p in self.paths]))
        return self.arrays


class TrafficSim:
    """One scene's agents (see the module docstring)."""

    def __init__(self, world: World, rng: np.random.Generator, seconds: float):
        self.w = world
        self.rng = rng
        self.seconds = seconds
        self.t = 0.0
        self.agents: list[_Agent] = []
        self.specs: list[AgentSpec] = []
        limit = world.speed_limit
        self.ego_plan = _Ego(rng, limit, seconds)
        ego_route = world.vehicle_routes[world.ego_route]
        v_e = 0.0 if self.ego_plan.starts_standing else 0.8 * self.ego_plan.target(0.0)
        self._add(EGO_SPEC, ego_route, world.ego_start_s, v_e)
        # scene-level traffic: rates per entry lane and per sidewalk route
        junction = world.layout in ("4-way", "T")
        self.veh_rate = float(rng.uniform(0.02, 0.07) if junction else rng.uniform(0.03, 0.12))
        self.ped_rate = float(rng.uniform(0.01, 0.06))
        self.cross_share = 0.3  # pedestrians that cross are rarer than those walking along
        self.kind_p = dict(car=0.66, van=0.12, truck=0.08, bus=0.04, cyclist=0.10)
        self.guard_events = 0
        self.guard_max_speed = 0.0  # fastest speed (m/s) an agent had when the guard stopped it
        self.sidesteps = 0  # lateral steps pedestrians took away from their paths
        self._paths = _PathTable()
        self._seed_population()

    # -- population ---------------------------------------------------------------------------
    def _kind(self) -> str:
        k = list(self.kind_p)
        return str(self.rng.choice(k, p=np.array([self.kind_p[x] for x in k])))

    def _add(self, spec: AgentSpec, route, s: float, v: float) -> _Agent:
        a = _Agent(len(self.agents), spec, route, s, v)
        if route is not None:
            x, y, h = route.path.pose(s)
            a.pose = (float(x), float(y), float(h))
        self.agents.append(a)
        self.specs.append(spec)
        return a

    @staticmethod
    def _place(a: _Agent, s: float) -> tuple[float, float, float]:
        """Box centre (x, y, yaw) of ``a`` at arc length ``s``, shifted by its sidestep."""
        x, y, h = a.route.path.pose_at(s)
        x, y, h = float(x), float(y), float(h)
        if a.lat != 0.0:
            x, y = x - a.lat * math.sin(h), y + a.lat * math.cos(h)
        return x, y, h

    def _fits(self, spec: AgentSpec, pose, clearance: float = 1.0) -> bool:
        box = np.array([pose[0], pose[1], pose[2], spec.length + 2 * clearance, spec.width + 2 * clearance])
        for b in self.agents:
            if not b.active:
                continue
            if math.hypot(b.pose[0] - pose[0], b.pose[1] - pose[1]) > 20:
                continue
            other = np.array([b.pose[0], b.pose[1], b.pose[2], b.spec.length, b.spec.width])
            if obb_overlaps_many(np.stack([box, other])):
                return False
        return True

    def _seed_population(self) -> None:
        w, rng = self.w, self.rng
        limit = w.speed_limit
        for x, y, yaw in w.parking_slots:
            spec = draw_spec(rng, "parked", limit)
            if self._fits(spec, (x, y, yaw), 0.2):
                a = self._add(spec, None, 0.0, 0.0)
                a.pose = (x, y, yaw)
        by_entry: dict[int, list[VehicleRoute]] = {}
        for r in w.vehicle_routes:
            by_entry.setdefault(r.entry, []).append(r)
        for routes in list(by_entry.values()) + [[r] for r in w.exit_routes]:
            r0 = routes[0]
            s = float(rng.exponential(25.0))
            mean_gap = 1.0 / max(self.veh_rate, 1e-3) * 0.8 * limit * 0.35
            while s < r0.path.length - 15:
                route = routes[int(rng.integers(len(routes)))]
                spec = draw_spec(rng, self._kind(), limit)
                gap_stop = (route.stops[0].stop_s - s - spec.length / 2) if route.stops else 1e9
                if gap_stop < -spec.length:  # past the stop line: only exit routes start there
                    break
                v = min(0.8 * spec.v0, math.sqrt(2 * 1.2 * max(0.0, gap_stop - 1.0)))
                x, y, h = route.path.pose(s)
                if self._fits(spec, (float(x), float(y), float(h)), 2.0 + v * spec.T):
                    self._add(spec, route, s, v)
                s += spec.length + spec.s0 + float(rng.exponential(mean_gap)) + 8.0
        for pr in w.ped_routes:
            s = float(rng.exponential(30.0))
            while s < pr.path.length - 5:
                if pr.crossing >= 0 and s > pr.enter_s - 3:
                    break
                spec = draw_spec(rng, "pedestrian", limit)
                x, y, h = pr.path.pose(s)
                if self._fits(spec, (float(x), float(y), float(h)), 0.5):
                    self._add(spec, pr, s, spec.v0 * 0.9)
                rate = self.ped_rate * (self.cross_share if pr.crossing >= 0 else 1.0)
                s += float(rng.exponential(1.0 / max(rate, 1e-3) * 1.2)) + 2.0

    def _spawn(self) -> None:
        rng, w = self.rng, self.w
        entries: dict[int, list[VehicleRoute]] = {}
        for r in w.vehicle_routes:
            if r.entry >= 0:
                entries.setdefault(r.entry, []).append(r)
        for routes in entries.values():
            if rng.random() < self.veh_rate * DT:
                route = routes[int(rng.integers(len(routes)))]
                spec = draw_spec(rng, self._kind(), w.speed_limit)
                x, y, h = route.path.pose(spec.length / 2 + 1)
                if self._fits(spec, (float(x), float(y), float(h)), 12.0):
                    self._add(spec, route, spec.length / 2 + 1, 0.7 * spec.v0)
        for pr in w.ped_routes:
            rate = self.ped_rate * (self.cross_share if pr.crossing >= 0 else 1.0)
            if rng.random() < rate * DT * 0.5:
                spec = draw_spec(rng, "pedestrian", w.speed_limit)
                x, y, h = pr.path.pose(1.0)
                if self._fits(spec, (float(x), float(y), float(h)), 1.0):
                    self._add(spec, pr, 1.0, spec.v0)

    # -- right of way -------------------------------------------------------------------------
    def _crosswalks_of(self, a: _Agent) -> set:
        st = a.route.stops[a.stop_i]
        if st.movement >= 0:
            return self.w.movement_crosswalks[st.movement]
        return set(self.w.crossings[st.crossing].crosswalks)

    def _right_of_way(self) -> None:
        w = self.w
        veh_hold = [a for a in self.agents if a.active and not a.is_ped and a.granted]
        ped_hold = [a for a in self.agents if a.active and a.is_ped and a.granted]
        # release
        for a in veh_hold:
            st = a.route.stops[a.stop_i]
            if a.s - a.spec.length / 2 > st.release_s:
                a.granted = False
                a.stop_i += 1
                a.wait_since = -1.0
        for a in ped_hold:
            if a.s - a.spec.length / 2 > a.route.exit_s:
                a.granted = False
                a.done = True
        veh_hold = [a for a in veh_hold if a.granted]
        ped_hold = [a for a in ped_hold if a.granted]
        busy_cw = {a.route.crosswalk for a in ped_hold}
        # vehicle requests, oldest waiter first
        requests = []
        for a in self.agents:
            if not a.active or a.is_ped or a.route is None or a.granted or a.stop_i >= len(a.route.stops):
                continue
            st = a.route.stops[a.stop_i]
            gap = st.stop_s - (a.s + a.spec.length / 2)
            kind = w.crossings[st.crossing].kind
            if kind == "stop":
                if gap < 1.5 and a.v < 0.3:
                    if a.wait_since < 0:
                        a.wait_since = self.t
                    if self.t - a.wait_since >= 0.5:
                        requests.append(a)
            elif gap < 40 + 2 * a.v:
                if gap < 1.5 and a.v < 0.3 and a.wait_since < 0:
                    a.wait_since = self.t
                requests.append(a)
        requests.sort(key=lambda a: (a.wait_since if a.wait_since >= 0 else self.t, a.idx))
        blocked_crossings = set()
        for a in requests:
            st = a.route.stops[a.stop_i]
            if st.crossing in blocked_crossings:
                continue
            ok = not (self._crosswalks_of(a) & busy_cw)
            if ok and st.movement >= 0:
                for h in veh_hold:
                    hs = h.route.stops[h.stop_i]
                    if hs.crossing == st.crossing and hs.movement >= 0 and w.movement_conflicts[st.movement, hs.movement]:
                        ok = False
                        break
            if ok:
                a.granted = True
                veh_hold.append(a)
            elif a.wait_since >= 0 and self.t - a.wait_since > 5.0:
                blocked_crossings.add(st.crossing)  # long waiter: nobody jumps the queue
        # pedestrians at the curb
        veh_cw = set()
        for h in veh_hold:
            veh_cw |= self._crosswalks_of(h)
        for a in requests:
            if not a.granted and a.wait_since >= 0 and self.t - a.wait_since > 4.0:
                veh_cw |= self._crosswalks_of(a)
        for a in self.agents:
            if not (a.active and a.is_ped) or a.granted or a.done or a.route.crossing < 0:
                continue
            if a.s + a.spec.length / 2 >= a.route.enter_s - 1.0 and a.route.crosswalk not in veh_cw:
                a.granted = True

    # -- motion -------------------------------------------------------------------------------
    def _boxes(self) -> np.ndarray:
        return np.array([[a.pose[0], a.pose[1], a.pose[2], a.spec.length, a.spec.width] for a in self.agents])

    def _obstacle(self, a: _Agent) -> tuple[float, float]:
        """(gap to the nearest fixed obstacle along the path, its speed 0)."""
        gap = math.inf
        r = a.route
        front = a.s + a.spec.length / 2
        if a.is_ped:
            if r.crossing >= 0 and not a.granted and not a.done:
                gap = r.enter_s - front + a.spec.s0 - 0.5
        else:
            if a.stop_i < len(r.stops) and not a.granted:
                # IDM halts s0 short of an obstacle: put the virtual one s0 past the line
                gap = r.stops[a.stop_i].stop_s - front + a.spec.s0 - 0.3
            if a.idx == 0:
                gap = min(gap, r.path.length - 2.0 - front)
                if self.ego_plan.stop_s is not None:
                    gap = min(gap, self.ego_plan.stop_s - front + a.spec.s0 - 0.3)
        if gap < -0.5:  # already past it (should not happen); ignore rather than freeze
            return math.inf, 0.0
        return max(gap, 0.05), 0.0

    def _leaders(self, boxes: np.ndarray, active: np.ndarray) -> dict[int, tuple[float, float, int]]:
        out = {}
        query = [a for a in self.agents if a.active and a.route is not None]
        Q = len(query)
        agent, n_samples, path = np.empty(Q, np.int64), np.empty(Q, np.int64), np.empty(Q, np.int64)
        s_from, spacing, lat, margin_sq, reach = (np.empty(Q) for _ in range(5))
        starts = []
        for q, a in enumerate(query):
            step = 0.5 if a.is_ped else 1.0
            look = (6.0 if a.is_ped else 12.0) + a.v * 3.0 + a.v ** 2 / (2 * max(a.spec.b, 0.5))
            # pedestrians sweep from their centre: on a turn, a neighbour beside the body counts
            start = 0.0 if a.is_ped else a.spec.length / 2
            # pedestrians turn on the spot and pass at angles: sweep their whole footprint circle
            margin = (math.hypot(a.spec.length, a.spec.width) / 2 + 0.1) if a.is_ped else a.spec.width / 2 + 0.35
            agent[q], path[q] = a.idx, self._paths.index(a.route.path)
            s_from[q], spacing[q], lat[q] = a.s + start, step, a.lat
            n_samples[q] = max(0, math.ceil(look / step))   # len(np.arange(0.0, look, step))
            margin_sq[q], reach[q] = margin * margin, look + 8.0
            starts.append(start)
        if Q:
            first, leader = first_touch_on_paths(boxes, active, agent, s_from, n_samples, spacing, lat,
                                                 margin_sq, reach, path, *self._paths.packed())
            for q, a in enumerate(query):
                if first[q] < 0:
                    continue
                j = int(leader[q])
                b = self.agents[j]
                vl = max(0.0, b.v * math.cos(b.pose[2] - a.pose[2]))
                out[a.idx] = (max(float(first[q] * spacing[q]) + starts[q] - a.spec.length / 2, 0.0), vl, j)
        # mutual blocking (crossing paths): the one nearer the conflict goes first, unless a stop
        # line or curb holds it anyway (then the other keeps waiting behind it)
        for i in list(out):
            if i not in out:
                continue
            g, _, j = out[i]
            if j in out and out[j][2] == i:
                first = i if (g, i) < (out[j][0], j) else j
                if self.agents[i].is_ped and self.agents[j].is_ped:
                    # close together, going first must not walk into the other: the nearer one
                    # goes if its next steps are clear, else the other one, else both sidestep
                    second = j if first == i else i
                    for k, o in ((first, second), (second, first)):
                        if k == second and self.agents[first].v > 0.1:
                            break  # the first one is braking: the other waits until it stands
                        if self._clear_ahead(self.agents[k], self.agents[o]):
                            out.pop(k)
                            break
                    continue
                if self._obstacle(self.agents[first])[0] > out[first][0] + 0.5:
                    out.pop(first)
        return out

    def _sidestep(self, a: _Agent, leader, gap: float, boxes: np.ndarray, active: np.ndarray) -> None:
        """Pedestrians pass each other: blocked by a pedestrian close ahead, step aside (away
        from it; head-on, to the right), hold the side while passing, then return to the path.

        The lateral step is taken only where the moved box stays clear of every other agent, so
        a sidestep never needs the guard.
        """
        if leader is not None and gap <= leader[0] and leader[0] < PED_SIDESTEP_GAP and self.agents[leader[2]].is_ped:
            b = self.agents[leader[2]]
            h = a.pose[2]
            side_b = -(b.pose[0] - a.pose[0]) * math.sin(h) + (b.pose[1] - a.pose[1]) * math.cos(h)
            if self.t > a.lat_hold_until or a.lat_for != b.idx:  # pick a side once per encounter
                a.lat_goal = -PED_SIDESTEP_MAX if side_b > -0.15 else PED_SIDESTEP_MAX
                a.lat_for = b.idx
            a.lat_hold_until = self.t + PED_SIDESTEP_HOLD
        elif self.t > a.lat_hold_until:
            a.lat_goal = 0.0
        if a.lat == a.lat_goal:
            return
        step = PED_SIDESTEP_SPEED * DT
        lat = a.lat + min(max(a.lat_goal - a.lat, -step), step)
        old_lat, a.lat = a.lat, lat
        cand = self._place(a, a.s)
        near = [j for j in np.where(active)[0]
                if j != a.idx and abs(boxes[j, 0] - cand[0]) < 4 and abs(boxes[j, 1] - cand[1]) < 4]
        if near:
            # refuse a step into a box it is not already in contact with (margin 2 cm)
            now = {q for p, q in obb_overlaps_many(np.concatenate([boxes[a.idx:a.idx + 1], boxes[near]]), 0.02) if p == 0}
            test = np.concatenate([[[cand[0], cand[1], cand[2], a.spec.length, a.spec.width]], boxes[near]])
            after = {q for p, q in obb_overlaps_many(test, margin=0.02) if p == 0}
            if after - now or (after and not self._separates(cand, a, [near[q - 1] for q in after], boxes)):
                a.lat = old_lat  # no room on that side now
                return
        a.pose = cand
        boxes[a.idx, :3] = cand
        if a.lat_goal != 0.0:
            self.sidesteps += 1

    def _separates(self, cand, a: _Agent, others: list[int], boxes: np.ndarray) -> bool:
        """Whether moving ``a``'s centre to ``cand`` takes it no nearer to any of ``others``."""
        for j in others:
            d0 = math.hypot(boxes[j, 0] - a.pose[0], boxes[j, 1] - a.pose[1])
            d1 = math.hypot(boxes[j, 0] - cand[0], boxes[j, 1] - cand[1])
            if d1 < d0:
                return False
        return True

    def _clear_ahead(self, a: _Agent, other: _Agent) -> bool:
        """Whether pedestrian ``a`` walking on stays clear of ``other`` up to where it could stop
        after the next step (braking 3 m/s^2)."""
        v = a.v + a.spec.a * DT
        ds = v * DT + v * v / (2 * 3.0) + 0.05
        for s in a.s + np.linspace(ds / 4, ds, 4):
            x, y, h = self._place(a, s)
            test = np.array([[x, y, h, a.spec.length, a.spec.width],
                             [other.pose[0], other.pose[1], other.pose[2], other.spec.length, other.spec.width]])
            if obb_overlaps_many(test, margin=0.02):
                return False
        return True

    def step(self) -> None:
        self._spawn()
        self._right_of_way()
        ego = self.agents[0]
        plan = self.ego_plan
        if plan.stop_at is not None and plan.stop_s is None and self.t >= plan.stop_at:
            plan.stop_s = ego.s + ego.spec.length / 2 + max(ego.v ** 2 / (2 * 2.0), 1.0)
        if plan.stop_s is not None and ego.v < 0.1 and ego.s + ego.spec.length / 2 > plan.stop_s - 1.5:
            plan.stopped_since = self.t if plan.stopped_since is None else plan.stopped_since
            if self.t - plan.stopped_since > plan.stop_for:
                plan.stop_s, plan.stop_at = None, None
        boxes = self._boxes()
        active = np.array([a.active for a in self.agents])
        leaders = self._leaders(boxes, active)
        self.blocker = np.full(len(self.agents), BLOCK_NONE, np.int64)
        lat_before = {a.idx: a.lat for a in self.agents}
        new_state = {}
        for a in self.agents:
            if not a.active or a.route is None:
                continue
            sp = a.spec
            v0 = sp.v0
            if a.idx == 0:
                v0 = plan.target(self.t)
            if not a.is_ped:
                v0 = min(v0, float(np.interp(a.s, a.route.path.s, a.route.allowed_speed)))
            v0 = max(v0, 0.5)
            gap, vl = self._obstacle(a)
            self.blocker[a.idx] = BLOCK_FIXED if math.isfinite(gap) else BLOCK_NONE
            if a.idx in leaders and leaders[a.idx][0] < gap:
                gap, vl = leaders[a.idx][0], leaders[a.idx][1]
                self.blocker[a.idx] = leaders[a.idx][2]
            if a.is_ped:
                self._sidestep(a, leaders.get(a.idx), gap, boxes, active)
            v = a.v
            acc = sp.a * (1 - (v / v0) ** 4)
            if math.isfinite(gap):
                s_star = sp.s0 + max(0.0, v * sp.T + v * (v - vl) / (2 * math.sqrt(sp.a * sp.b)))
                acc -= sp.a * (s_star / max(gap, 0.05)) ** 2
            acc = min(max(acc, -(3.0 if a.is_ped else 7.0)), sp.a)
            v_new = max(0.0, v + acc * DT)
            ds = 0.5 * (v + v_new) * DT
            if a.lat != 0.0:  # walk at v along the shifted line: inside a turn it is shorter
                ds /= max(0.5, 1.0 - a.lat * a.route.path.curvature(a.s))
            new_state[a.idx] = (a.s + ds, v_new)
        # apply, then undo moves that would overlap (the guard)
        old = {i: (self.agents[i].s, self.agents[i].v, self.agents[i].pose, lat_before[i]) for i in new_state}
        for i, (s, v) in new_state.items():
            a = self.agents[i]
            a.s, a.v = s, v
            a.pose = self._place(a, s)
        for _ in range(10):
            act = [a.idx for a in self.agents if a.active]
            pairs = obb_overlaps_many(self._boxes()[act])
            if not pairs:
                break
            for p, q in pairs:
                for k in (act[p], act[q]):
                    if k in old:
                        a = self.agents[k]
                        if (a.s, a.pose) != (old[k][0], old[k][2]):
                            self.guard_events += 1
                            self.guard_max_speed = max(self.guard_max_speed, old[k][1])
                        a.s, a.pose = old[k][0], old[k][2]
                        a.lat = old[k][3]
                        a.v = 0.0
                        self.blocker[k] = BLOCK_GUARD
        # despawn at the end of the path
        for a in self.agents:
            if a.active and a.route is not None and a.idx != 0 and a.s > a.route.path.length - a.spec.length / 2 - 0.5:
                a.active = False
        self.t += DT

    def run(self) -> Trajectories:
        """Simulate ``seconds`` and return every agent's trajectory."""
        n_steps = int(round(self.seconds / DT)) + 1
        poses, speeds, present, blockers = [], [], [], []
        ego_stops, was_moving = 0, self.agents[0].v >= 0.1  # a standing start is not a stop
        for k in range(n_steps):
            poses.append([a.pose for a in self.agents])
            speeds.append([a.v for a in self.agents])
            present.append([a.active for a in self.agents])
            ego_v = self.agents[0].v
            if was_moving and ego_v < 0.1:
                ego_stops += 1
            was_moving = ego_v > 0.5 if not was_moving else ego_v >= 0.1
            if k < n_steps - 1:
                self.step()
                blockers.append(self.blocker)
        n = len(self.agents)
        T = n_steps
        pose = np.zeros((T, n, 3))
        speed = np.zeros((T, n))
        pres = np.zeros((T, n), bool)
        blocker = np.full((T, n), BLOCK_NONE, np.int64)
        for k, b in enumerate(blockers):
            blocker[k, :len(b)] = b
        for k in range(T):
            m = len(poses[k])
            pose[k, :m] = poses[k]
            speed[k, :m] = speeds[k]
            pres[k, :m] = present[k]
        # agents not yet spawned keep their first pose (not present); after despawn, their last
        for i in range(n):
            idx = np.where(pres[:, i])[0]
            if len(idx):
                pose[:idx[0], i] = pose[idx[0], i]
                pose[idx[-1] + 1:, i] = pose[idx[-1], i]
        return Trajectories(np.arange(T) * DT, pose, speed, pres, list(self.specs),
                            guard_events=self.guard_events, ego_stops=ego_stops,
                            extra={"guard_max_speed": self.guard_max_speed, "blocker": blocker,
                                   "sidesteps": self.sidesteps})


def simulate_traffic(world: World, rng: np.random.Generator, seconds: float) -> Trajectories:
    """Run the agents of ``world`` for ``seconds`` (t = 0 is the scene's first sample)."""
    return TrafficSim(world, rng, seconds).run()



def pedestrian_freezes(traj: Trajectories, min_seconds: float = 3.0) -> list[tuple[int, float, float]]:
    """Pedestrians stuck in a deadlock: standing still (box moved < 5 mm in a step) for at least
    ``min_seconds`` in a row while what holds them back is no stop: following
    ``extra["blocker"]`` from agent to agent ends in a cycle or at a guard stop, not at a curb or
    stop line (BLOCK_FIXED) nor at an agent free to go (BLOCK_NONE). Waiting at the curb, or
    queueing behind someone who waits there, is not a freeze.

    :return: (agent index, start time s, duration s) per freeze.
    """
    blocker = traj.extra["blocker"]
    T = blocker.shape[0]
    disp = np.hypot(*np.diff(traj.pose[:, :, :2], axis=0).transpose(2, 0, 1))
    still = traj.present[:-1] & traj.present[1:] & (disp < 0.005)      # <T-1, N>
    out = []
    for i, spec in enumerate(traj.specs):
        if spec.kind != "pedestrian":
            continue
        run = 0
        for k in range(T):
            stuck = False
            if k < T - 1 and still[k, i]:
                j, seen = i, set()
                while j >= 0 and j not in seen:
                    seen.add(j)
                    j = int(blocker[k, j])
                stuck = j >= 0 or j == BLOCK_GUARD   # j >= 0: back at an agent already seen
            if stuck:
                run += 1
                continue
            if run * DT >= min_seconds:
                out.append((i, (k - run) * DT, run * DT))
            run = 0
    return out
