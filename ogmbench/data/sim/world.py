"""Procedural road layouts and static structure of one simulated scene.

A :class:`World` holds everything that does not move: map polygons (the nuScenes map-expansion
layers), lane and sidewalk paths the agents follow, crossings with their stop lines, static boxes
(buildings, walls, poles, trees, parked cars) and a ground raster (road, sidewalk, markings,
terrain) that the ray caster reads for ground colour and lidarseg class.

Layouts (drawn per scene): ``straight`` and ``curved`` roads with mid-block crossings, ``4-way``
and ``T`` intersections (all-way stop). 1-3 lanes per direction, right-hand traffic.
Everything is built directly in the scene's local frame (metres, z up, ground plane z = 0).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ogmbench import libm
from ogmbench.data.sim import labels as L
from ogmbench.data.sim.geometry import (Path, arc_length, normals, offset, rect_polygon, resample,
                                        smooth_offset, strip_polygon, tangents)

LAYOUTS = ("straight", "curved", "4-way", "T")
_NO_HEIGHT = np.zeros((0, 0), np.float32)
_NO_BOUNDS = np.zeros((2, 0, 0), np.float32)
GROUND_RES = 0.2  # m per ground-raster cell: lane markings (0.15 m) stay visible in the camera


@dataclass
class Crossing:
    """A place where vehicles and pedestrians share space, guarded by a stop line.

    :param kind: ``"stop"`` (all-way stop at a junction: every vehicle stops) or ``"yield"``
        (mid-block crossing: vehicles stop only when pedestrians hold it).
    :param crosswalks: ids of the crosswalk polygons (``World.ped_crossings``) it covers.
    """

    kind: str
    crosswalks: list[int]


@dataclass
class Stop:
    """A stop line on a route and the stretch it guards.

    :param stop_s: arc length where the front bumper stops.
    :param release_s: arc length the rear bumper must pass to clear the crossing.
    :param crossing: index into ``World.crossings``.
    :param movement: junction movement id (row of ``World.movement_conflicts``) or -1.
    """

    stop_s: float
    release_s: float
    crossing: int
    movement: int = -1


@dataclass
class VehicleRoute:
    """A path a vehicle drives from entry to exit.

    :param path: the centre-line the vehicle's box centre follows.
    :param stops: stop lines along it, in order.
    :param entry: id of the entry lane (routes sharing it start at the same place), -1 if none.
    :param allowed_speed: <np.float64: n> speed cap at every path vertex from curvature
        (lateral acceleration <= 2 m/s^2), propagated backwards so vehicles brake before a turn.
    """

    path: Path
    stops: list[Stop]
    entry: int
    speed_limit: float
    allowed_speed: np.ndarray = field(repr=False, default=None)


@dataclass
class PedRoute:
    """A sidewalk walk, optionally over one crosswalk between ``enter_s`` and ``exit_s``."""

    path: Path
    crossing: int = -1
    crosswalk: int = -1
    enter_s: float = 0.0
    exit_s: float = 0.0


@dataclass
class StaticBoxes:
    """Upright oriented boxes that never move.

    :param centre: <np.float64: m, 3> box centres (z is half the height above its base).
    :param size: <np.float64: m, 3> (length, width, height).
    :param yaw: <np.float64: m>. :param label: <np.int64: m> lidarseg index.
    :param rgb: <np.uint8: m, 3> base colour. :param kind: names ("building", "tree", ...).
    """

    centre: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    label: np.ndarray
    rgb: np.ndarray
    kind: list[str]


@dataclass
class World:
    """Static part of one scene (see module docstring)."""

    layout: str
    lanes_per_direction: tuple[int, ...]
    speed_limit: float
    drivable: list[np.ndarray]          # polygons <n, 2>
    lanes: list[np.ndarray]
    lane_paths: list[np.ndarray]        # directed centre-lines, for the Waymo map
    ped_crossings: list[np.ndarray]
    walkways: list[np.ndarray]
    stop_lines: list[np.ndarray]
    stop_line_crosswalks: list[list[int]]
    road_edges: list[np.ndarray]        # polylines, for the Waymo map
    crossings: list[Crossing]
    vehicle_routes: list[VehicleRoute]
    exit_routes: list[VehicleRoute]     # outgoing lanes only, used to seed the first frame
    ped_routes: list[PedRoute]
    movement_conflicts: np.ndarray      # <bool: M, M>
    movement_crosswalks: list[set]
    statics: StaticBoxes
    parking_slots: list[tuple[float, float, float]]
    ground: np.ndarray                  # <np.uint8: H, W> ground codes (labels.GROUND_*)
    ground_origin: tuple[float, float]  # local (x, y) of ground[0, 0]'s corner; rows go +y
    ground_res: float
    ego_route: int
    ego_start_s: float
    # ground heights on the ``ground`` raster (--terrain varied), None for the plane z = 0
    height: np.ndarray | None = None
    height_bounds: np.ndarray | None = None   # terrain.tile_bounds of ``height``

    def height_raster(self) -> np.ndarray:
        """<np.float32: H, W> heights for the ray caster; <0, 0> (the plane z = 0) when flat."""
        return self.height if self.height is not None else _NO_HEIGHT

    def height_bounds_raster(self) -> np.ndarray:
        """<np.float32: 2, Ht, Wt> marching bounds of ``height``; <2, 0, 0> when flat."""
        return self.height_bounds if self.height_bounds is not None else _NO_BOUNDS


# ----------------------------------------------------------------------------------------------
# road strips
# ----------------------------------------------------------------------------------------------

@dataclass
class _Road:
    centre: np.ndarray   # <n, 2>, 1 m spacing
    n_fwd: int           # lanes driving along `centre`, on its right
    n_bwd: int
    lane_w: float
    park_r: float
    park_l: float
    sidewalk: float

    @property
    def half_r(self) -> float:
        return self.n_fwd * self.lane_w + self.park_r

    @property
    def half_l(self) -> float:
        return self.n_bwd * self.lane_w + self.park_l

    def fwd_lane(self, i: int) -> np.ndarray:
        return offset(self.centre, -(i + 0.5) * self.lane_w)

    def bwd_lane(self, i: int) -> np.ndarray:
        return offset(self.centre, (i + 0.5) * self.lane_w)[::-1]


def _speed_cap(path: Path, limit: float, a_lat: float = 2.0, b: float = 1.5) -> np.ndarray:
    """Allowed speed per path vertex: curvature cap, propagated backwards with deceleration b."""
    p = path.points
    h = np.unwrap(libm.arctan2(np.gradient(p[:, 1]), np.gradient(p[:, 0])))
    ds = np.gradient(path.s)
    kappa = np.abs(np.gradient(h)) / np.maximum(ds, 1e-6)
    kappa = np.max(np.stack([np.roll(kappa, k) for k in range(-3, 4)]), axis=0)  # peak, not mean
    cap = np.minimum(limit, np.sqrt(a_lat / np.maximum(kappa, 1e-6)))
    for k in range(len(cap) - 2, -1, -1):  # brake before the turn, not in it
        cap[k] = min(cap[k], math.sqrt(cap[k + 1] ** 2 + 2 * b * (path.s[k + 1] - path.s[k])))
    return cap


def _bezier(p0, h0, p3, h3, n=40) -> np.ndarray:
    d = 0.4 * float(libm.norm(p3 - p0))
    p1, p2 = p0 + h0 * d, p3 - h3 * d
    t = np.linspace(0, 1, n)[:, None]
    # cubes through libm (numpy's power is CPU-dispatched); squares are exact multiplications
    return libm.power(1 - t, 3.0) * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + libm.power(t, 3.0) * p3


def _dashed(poly: np.ndarray, on: float = 3.0, off: float = 6.0) -> list[np.ndarray]:
    p = resample(poly, 0.5)
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    keep = (s % (on + off)) < on
    out, cur = [], []
    for q, k in zip(p, keep):
        if k:
            cur.append(q)
        elif cur:
            if len(cur) > 1:
                out.append(np.array(cur))
            cur = []
    if len(cur) > 1:
        out.append(np.array(cur))
    return out


class _Builder:
    """Accumulates geometry while a layout is generated."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.drivable, self.lanes, self.lane_paths = [], [], []
        self.walkways, self.ped_crossings, self.stop_lines, self.stop_line_cw = [], [], [], []
        self.parking, self.road_edges = [], []
        self.white, self.yellow = [], []   # (polyline, width)
        self.zebra = []                     # polygons painted white
        self.crossings: list[Crossing] = []
        self.routes: list[VehicleRoute] = []
        self.exit_routes: list[VehicleRoute] = []
        self.ped_routes: list[PedRoute] = []
        self.movement_paths: list[tuple[np.ndarray, int]] = []  # junction part, entry id
        self.building_sides: list[tuple[np.ndarray, float, float, float]] = []  # line, lat0, t0, t1
        self.tree_lines: list[tuple[np.ndarray, np.ndarray]] = []  # points, yaw
        self.pole_lines: list[np.ndarray] = []
        self.parking_slots: list[tuple[float, float, float]] = []
        self.n_entries = 0

    def road(self, r: _Road, markings_from: float = 0.0) -> None:
        c = r.centre
        self.drivable.append(strip_polygon(c, -r.half_r, r.half_l))
        for i in range(r.n_fwd):
            self.lanes.append(strip_polygon(c, -(i + 1) * r.lane_w, -i * r.lane_w))
            self.lane_paths.append(r.fwd_lane(i))
        for i in range(r.n_bwd):
            self.lanes.append(strip_polygon(c, i * r.lane_w, (i + 1) * r.lane_w))
            self.lane_paths.append(r.bwd_lane(i))
        self.walkways.append(strip_polygon(c, -(r.half_r + r.sidewalk), -r.half_r))
        self.walkways.append(strip_polygon(c, r.half_l, r.half_l + r.sidewalk))
        self.road_edges += [offset(c, -r.half_r), offset(c, r.half_l)]
        if r.park_r:
            self.parking.append(strip_polygon(c, -r.half_r, -r.n_fwd * r.lane_w))
            self._slots(offset(c, -(r.n_fwd * r.lane_w + r.park_r / 2)), tangents(c), markings_from)
        if r.park_l:
            self.parking.append(strip_polygon(c, r.n_bwd * r.lane_w, r.half_l))
            self._slots(offset(c, r.n_bwd * r.lane_w + r.park_l / 2), -tangents(c), markings_from)
        m = c[int(markings_from):]
        if len(m) > 2:
            self.yellow += [(offset(m, 0.15), 0.12), (offset(m, -0.15), 0.12)]
            for i in range(1, r.n_fwd):
                self.white += [(d, 0.15) for d in _dashed(offset(m, -i * r.lane_w))]
            for i in range(1, r.n_bwd):
                self.white += [(d, 0.15) for d in _dashed(offset(m, i * r.lane_w))]
            self.white += [(offset(m, -r.n_fwd * r.lane_w + 0.2), 0.15),
                           (offset(m, r.n_bwd * r.lane_w - 0.2), 0.15)]
        for side, lat0 in ((-1, r.half_r + r.sidewalk), (1, r.half_l + r.sidewalk)):
            self.building_sides.append((c, side * lat0, markings_from, len(c) - 1.0))
            hw = r.half_r if side < 0 else r.half_l
            self.tree_lines.append((offset(c, side * (hw + r.sidewalk - 0.6)), c))
            self.pole_lines.append(offset(c, side * (hw + 0.35)))

    def _slots(self, line: np.ndarray, heading: np.ndarray, t0: float) -> None:
        k = int(t0) + 14
        while k < len(line) - 8:
            if self.rng.random() < 0.65:
                self.parking_slots.append((line[k, 0], line[k, 1], math.atan2(heading[k, 1], heading[k, 0])))
            k += int(6 + self.rng.integers(0, 4))

    def crosswalk(self, centre: np.ndarray, along: np.ndarray, across_half: float, width: float) -> int:
        """A zebra crossing centred at ``centre``; ``along`` is the road direction (unit)."""
        yaw = math.atan2(along[1], along[0])
        poly = rect_polygon(centre[0], centre[1], width, 2 * across_half, yaw)
        self.ped_crossings.append(poly)
        n = normals(np.stack([centre - along, centre + along]))[0]
        k = -across_half + 0.3
        while k < across_half - 0.3:  # stripes parallel to the road, 0.5 m on, 0.5 m off
            q = centre + n * (k + 0.25)
            self.zebra.append(rect_polygon(q[0], q[1], width - 0.2, 0.5, yaw))
            k += 1.0
        return len(self.ped_crossings) - 1

    def stop_line(self, p_right: np.ndarray, p_left: np.ndarray, along: np.ndarray, cws: list[int]) -> None:
        mid = (p_right + p_left) / 2
        yaw = math.atan2(along[1], along[0])
        self.stop_lines.append(rect_polygon(mid[0], mid[1], 0.5, float(libm.norm(p_left - p_right)), yaw))
        self.stop_line_cw.append(cws)

    def add_route(self, pts: np.ndarray, limit: float, stops=(), entry=-1,
                  exit_only=False) -> VehicleRoute:
        path = Path(pts)
        r = VehicleRoute(path, list(stops), entry, limit, _speed_cap(path, limit))
        (self.exit_routes if exit_only else self.routes).append(r)
        return r


# ----------------------------------------------------------------------------------------------
# layouts
# ----------------------------------------------------------------------------------------------

def _lanes(rng) -> int:
    return int(rng.choice([1, 2, 3], p=[0.4, 0.4, 0.2]))


def _road_params(rng):
    return dict(lane_w=float(rng.uniform(3.2, 3.7)), sidewalk=float(rng.uniform(3.5, 5.0)))


def _build_linear(b: _Builder, rng, curved: bool, limit: float) -> tuple[int, ...]:
    """A single road, 600 m, straight or with one constant-radius bend; 0-2 mid-block crossings."""
    phi = rng.uniform(-math.pi, math.pi)
    if curved:
        radius = rng.uniform(70, 180)
        sweep = rng.uniform(math.radians(50), math.radians(110)) * rng.choice([-1, 1])
        lead = rng.uniform(80, 220)
        arc = abs(sweep) * radius
        total = 600.0
        s = np.arange(0, total + 1, 1.0)
        hdg = np.where(s < lead, 0.0, np.where(s < lead + arc, (s - lead) / radius * np.sign(sweep), sweep))
        hdg = hdg + phi
        pts = np.cumsum(np.stack([libm.cos(hdg), libm.sin(hdg)], axis=1), axis=0)
        pts -= pts[int(lead + arc / 2)]   # bend in the middle of the scene
    else:
        t = np.arange(-300, 301, 1.0)
        pts = np.stack([t * math.cos(phi), t * math.sin(phi)], axis=1)
    n = _lanes(rng)
    n_b = n if rng.random() < 0.8 else max(1, n - 1)
    prm = _road_params(rng)
    park = 2.3 if rng.random() < 0.5 else 0.0
    r = _Road(pts, n, n_b, prm["lane_w"], park, park if rng.random() < 0.7 else 0.0, prm["sidewalk"])
    b.road(r)
    c = r.centre
    tan = tangents(c)
    # mid-block crossings, away from the ends
    cw_idx = sorted(int(k) for k in rng.choice(np.arange(150, 450, 40), size=int(rng.integers(0, 3)),
                                               replace=False))
    nrms = normals(c)
    crossing_at = []
    for k in cw_idx:
        nrm = nrms[k]
        cw = b.crosswalk(c[k] + nrm * (r.half_l - r.half_r) / 2, tan[k], (r.half_r + r.half_l) / 2, 3.0)
        b.crossings.append(Crossing("yield", [cw]))
        ci = len(b.crossings) - 1
        b.stop_line(c[k - 3] - nrm * r.n_fwd * r.lane_w, c[k - 3], tan[k], [cw])
        b.stop_line(c[k + 3], c[k + 3] + nrm * r.n_bwd * r.lane_w, -tan[k], [cw])
        crossing_at.append((k, ci))
        # pedestrians: along one sidewalk to the crossing, over, and on along the other one
        for sgn in (-1, 1):
            hw_a, hw_b = (r.half_l, r.half_r) if sgn > 0 else (r.half_r, r.half_l)
            line_a = offset(c, sgn * (hw_a + r.sidewalk / 2))
            line_b = offset(c, -sgn * (hw_b + r.sidewalk / 2))
            for d in (1, -1):
                lo, hi = (max(0, k - 60), min(len(c) - 1, k + 60))
                a = line_a[lo:k + 1] if d > 0 else line_a[k:hi + 1][::-1]
                bb = line_b[k:hi + 1] if d > 0 else line_b[lo:k + 1][::-1]
                _add_ped_crossing_route(b, a, bb, ci, cw, hw_a, hw_b, c[k], nrm * sgn)
    # vehicle routes: every lane end to end, with a stop line before each crossing
    for direction, nl in ((1, r.n_fwd), (-1, r.n_bwd)):
        for i in range(nl):
            lane = r.fwd_lane(i) if direction > 0 else r.bwd_lane(i)
            stops = []
            s_lane = arc_length(lane)  # offset lanes on a bend are longer or shorter than `c`
            for k, ci in crossing_at:
                kk = k if direction > 0 else len(c) - 1 - k   # lane vertex of the crossing
                stops.append(Stop(float(s_lane[kk - 3]), float(s_lane[kk + 3]), ci))
            stops.sort(key=lambda st: st.stop_s)
            b.add_route(lane, limit, stops=stops, entry=b.n_entries)
            b.n_entries += 1
    # sidewalk walkers on both sides, both directions
    for sgn, hw in ((-1, r.half_r), (1, r.half_l)):
        line = offset(c, sgn * (hw + r.sidewalk / 2))
        for d in (1, -1):
            p = line if d > 0 else line[::-1]
            b.ped_routes.append(PedRoute(Path(smooth_offset(p, -0.6))))
    return (r.n_fwd, r.n_bwd)


def _add_ped_crossing_route(b, a, bb, ci, cw, curb_a, curb_b, centre, nrm):
    """Join a sidewalk approach ``a`` and departure ``bb`` over a crosswalk; record the crossing s."""
    pts = np.concatenate([a, bb], axis=0)
    pts = smooth_offset(pts, -0.6)
    path = Path(pts)
    # enter/exit where the path crosses the curbs: signed lateral coordinate along `nrm`
    lat = libm.matmul(path.points - centre, nrm)
    inside = np.where((lat < curb_a + 0.3) & (lat > -curb_b - 0.3))[0]
    if len(inside) == 0:
        return
    b.ped_routes.append(PedRoute(path, ci, cw, float(path.s[inside[0]]), float(path.s[inside[-1]])))


def _build_junction(b: _Builder, rng, arms: tuple[int, ...], limit: float) -> tuple[int, ...]:
    """4-way or T intersection at the origin, all-way stop; arms 250 m, lanes per road."""
    phi = rng.uniform(-math.pi, math.pi)
    u = [np.array([math.cos(phi + k * math.pi / 2), math.sin(phi + k * math.pi / 2)]) for k in range(4)]
    prm = _road_params(rng)
    lw, sw = prm["lane_w"], prm["sidewalk"]
    n_road = {0: _lanes(rng), 1: _lanes(rng)}          # road A = arms 0/2, road B = arms 1/3
    park = {0: 2.3 if rng.random() < 0.4 else 0.0, 1: 2.3 if rng.random() < 0.4 else 0.0}
    half = {k: n_road[k] * lw + park[k] for k in (0, 1)}
    arm_len = 250.0
    D = {k: half[(k + 1) % 2] for k in range(4)}        # box edge distance along arm k
    cw_w, cw_gap = 3.0, 0.5
    stop_back = cw_gap + cw_w + 0.8                     # stop line behind the box edge
    b.crossings.append(Crossing("stop", []))
    ci = 0
    # junction box
    corners = [u[0] * D[0] + u[1] * D[1], -u[0] * D[2] + u[1] * D[1], -u[0] * D[2] - u[1] * D[3],
               u[0] * D[0] - u[1] * D[3]]
    b.drivable.append(np.array(corners))
    roads = {}
    cw_of_arm = {}
    for k in arms:
        t = np.arange(0.0, arm_len + 1, 1.0)[:, None]
        centre = u[k] * D[k] + t * u[k]
        n = n_road[k % 2]
        r = _Road(centre, n, n, lw, park[k % 2], park[k % 2], sw)
        roads[k] = r
        b.road(r, markings_from=stop_back + 0.6)
        cwc = u[k] * (D[k] + cw_gap + cw_w / 2)
        cw_of_arm[k] = b.crosswalk(cwc, u[k], half[k % 2], cw_w)
        b.crossings[ci].crosswalks.append(cw_of_arm[k])
        nrm = np.array([-u[k][1], u[k][0]])
        base = u[k] * (D[k] + stop_back)
        b.stop_line(base, base + nrm * n * lw, -u[k], [cw_of_arm[k]])
    # corner walkway patches where an arm is missing (T): sidewalk runs across the box side
    for k in range(4):
        if k not in arms:
            nrm = np.array([-u[k][1], u[k][0]])
            c0 = u[k] * (D[k] + sw / 2)
            b.walkways.append(rect_polygon(c0[0], c0[1], sw, 2 * (D[(k + 1) % 4] + sw),
                                           math.atan2(u[k][1], u[k][0])))
            b.road_edges.append(np.array([u[k] * D[k] + nrm * D[(k + 1) % 4], u[k] * D[k] - nrm * D[(k + 1) % 4]]))
    # vehicle movements
    mv = 0
    for k in arms:
        r = roads[k]
        n = r.n_bwd
        for i in range(n):
            inc = r.bwd_lane(i)                    # ends at the box edge, heading -u[k]
            entry = b.n_entries
            b.n_entries += 1
            for turn, m in (("straight", (k + 2) % 4), ("right", (k + 1) % 4), ("left", (k + 3) % 4)):
                if m not in arms:
                    continue
                ro = roads[m]
                if turn == "straight":
                    j = min(i, ro.n_fwd - 1)
                elif turn == "right":
                    if i != n - 1:
                        continue
                    j = ro.n_fwd - 1
                else:
                    if i != 0:
                        continue
                    j = 0
                out = ro.fwd_lane(j)
                conn = _bezier(inc[-1], -u[k], out[0], u[m])
                pts = np.concatenate([inc, conn[1:-1], out])
                s_inc = float(np.sum(np.linalg.norm(np.diff(inc, axis=0), axis=1)))
                s_conn = float(np.sum(np.linalg.norm(np.diff(conn, axis=0), axis=1)))
                b.add_route(pts, limit, stops=[Stop(s_inc - stop_back, s_inc + s_conn + cw_gap + cw_w, ci, mv)],
                            entry=entry)
                b.movement_paths.append((np.concatenate([inc[-int(stop_back) - 1:], conn, out[:int(stop_back) + 1]]),
                                         entry, {cw_of_arm[k], cw_of_arm[m]}))
                mv += 1
        for j in range(r.n_fwd):
            b.add_route(r.fwd_lane(j), limit, exit_only=True)
    # pedestrians: around each block corner, and over each arm's crosswalk
    for k in arms:
        r = roads[k]
        nrm = np.array([-u[k][1], u[k][0]])
        side_l = offset(r.centre, r.half_l + sw / 2)   # left of outward = +nrm
        side_r = offset(r.centre, -(r.half_r + sw / 2))
        # around the corner to the next arm (CCW) on the left side
        m = (k + 1) % 4
        if m in arms:
            other = offset(roads[m].centre, -(roads[m].half_r + sw / 2))
            corner = np.concatenate([side_l[::-1], other[1:]])
        else:  # T: the sidewalk runs straight past the missing arm
            o = roads[(k + 2) % 4]
            corner = np.concatenate([side_l[::-1], offset(o.centre, -(o.half_r + sw / 2))[1:]])
        for p in (corner, corner[::-1]):
            b.ped_routes.append(PedRoute(Path(smooth_offset(p, -0.6))))
        # crossers over arm k's crosswalk
        tc = int(round(cw_gap + cw_w / 2))
        cw_centre = u[k] * (D[k] + cw_gap + cw_w / 2)
        for a_side, b_side, curb_a, curb_b, sgn in ((side_l, side_r, r.half_l, r.half_r, 1),
                                                    (side_r, side_l, r.half_r, r.half_l, -1)):
            a = a_side[tc:][::-1]
            bb = b_side[tc:]
            a = np.concatenate([a[:-1], [cw_centre + sgn * nrm * (curb_a + sw / 2)]])
            bb = np.concatenate([[cw_centre - sgn * nrm * (curb_b + sw / 2)], bb[1:]])
            _add_ped_crossing_route(b, a[-150:], bb[:150], ci, cw_of_arm[k], curb_a, curb_b, cw_centre, sgn * nrm)
    return tuple(n_road[k % 2] for k in arms)


# ----------------------------------------------------------------------------------------------
# rasters and static structure
# ----------------------------------------------------------------------------------------------

class _Raster:
    def __init__(self, polys: list[np.ndarray], res: float, margin: float = 60.0):
        allp = np.concatenate(polys)
        lo = allp.min(axis=0) - margin
        hi = allp.max(axis=0) + margin
        self.origin = (float(lo[0]), float(lo[1]))
        self.res = res
        self.shape = (int(math.ceil((hi[1] - lo[1]) / res)), int(math.ceil((hi[0] - lo[0]) / res)))

    def px(self, poly: np.ndarray) -> np.ndarray:
        # 4 fractional bits (cv2 shift) so polygon edges land within 1/16 cell
        q = (poly - np.array(self.origin)) / self.res * 16.0
        return np.round(q).astype(np.int32).reshape(-1, 1, 2)

    def fill(self, img, polys, value):
        for p in polys:
            cv2.fillPoly(img, [self.px(p)], int(value), lineType=cv2.LINE_8, shift=4)

    def lines(self, img, lines, value):
        for p, w in lines:
            th = max(1, int(round(w / self.res)))
            cv2.polylines(img, [self.px(p)], False, int(value), thickness=th, lineType=cv2.LINE_8, shift=4)


def _free(raster: _Raster, occ: np.ndarray, poly: np.ndarray) -> bool:
    """Whether an outline covers only free cells of ``occ``."""
    m = np.zeros(occ.shape, np.uint8)
    q = raster.px(poly)
    x0, y0 = np.clip(q[:, 0, :].min(axis=0) // 16 - 1, 0, None)
    x1, y1 = q[:, 0, :].max(axis=0) // 16 + 2
    if x1 >= occ.shape[1] or y1 >= occ.shape[0]:
        return False
    cv2.fillPoly(m, [q], 1, shift=4)
    return not np.any(occ[y0:y1, x0:x1] & m[y0:y1, x0:x1])


def _statics(b: _Builder, rng, raster: _Raster, occ: np.ndarray):
    cen, size, yaw, lab, rgb, kind = [], [], [], [], [], []

    def add(cx, cy, l, w, h, z0, y, label, colour, name):
        cen.append((cx, cy, z0 + h / 2))
        size.append((l, w, h))
        yaw.append(y)
        lab.append(label)
        rgb.append(colour)
        kind.append(name)

    no_go = b.ped_crossings + b.stop_lines
    def near_crossing(x, y, r=6.0):
        return any(np.min(np.hypot(p[:, 0] - x, p[:, 1] - y)) < r for p in no_go)

    # buildings along each road side, with gaps (driveways) and walls in some gaps
    for centre, lat, t0, t1 in b.building_sides:
        side = 1 if lat > 0 else -1
        nrm = normals(centre) * side
        tan = tangents(centre)
        t = t0 + rng.uniform(0, 6)
        while t < t1 - 8:
            k = int(t)
            front = float(rng.uniform(8, 30))
            depth = float(rng.uniform(8, 20))
            setback = float(rng.uniform(0.5, 4.0))
            kc = min(int(t + front / 2), len(centre) - 1)
            h = float(rng.choice([rng.uniform(4, 9), rng.uniform(9, 25)], p=[0.6, 0.4]))
            c = centre[kc] + nrm[kc] * (abs(lat) + setback + depth / 2)
            y = math.atan2(tan[kc, 1], tan[kc, 0])
            poly = rect_polygon(c[0], c[1], front, depth, y)
            if _free(raster, occ, poly):
                grey = int(rng.integers(120, 200))
                tint = rng.integers(-25, 25, size=3)
                add(c[0], c[1], front, depth, h, 0.0, y, L.MANMADE,
                    tuple(int(np.clip(grey + d, 0, 255)) for d in tint), "building")
                raster.fill(occ, [poly], 1)
            gap = float(rng.choice([rng.uniform(0, 3), rng.uniform(4, 12)], p=[0.6, 0.4]))
            if gap > 5 and rng.random() < 0.4:  # a wall along the frontage in a wide gap
                kw = min(int(t + front + gap / 2), len(centre) - 1)
                cwall = centre[kw] + nrm[kw] * (abs(lat) + 1.0)
                yw = math.atan2(tan[kw, 1], tan[kw, 0])
                poly = rect_polygon(cwall[0], cwall[1], gap - 1.0, 0.3, yw)
                if _free(raster, occ, poly):
                    add(cwall[0], cwall[1], gap - 1.0, 0.3, float(rng.uniform(1.2, 2.4)), 0.0, yw,
                        L.MANMADE, (170, 160, 150), "wall")
                    raster.fill(occ, [poly], 1)
            t += front + gap
    # trees at the outer edge of sidewalks, poles at the curb
    for line, centre in b.tree_lines:
        k = int(rng.integers(3, 12))
        while k < len(line) - 3:
            x, y = line[k]
            if rng.random() < 0.55 and not near_crossing(x, y):
                crown = float(rng.uniform(2.5, 4.5))
                a = float(rng.uniform(0, math.pi))
                add(x, y, 0.35, 0.35, 2.4, 0.0, a, L.VEGETATION, (110, 85, 60), "tree_trunk")
                add(x, y, crown, crown, float(rng.uniform(2.0, 4.0)), 2.3, a, L.VEGETATION,
                    (int(rng.integers(40, 80)), int(rng.integers(100, 150)), int(rng.integers(30, 60))), "tree_crown")
            k += int(rng.integers(8, 16))
    for line in b.pole_lines:
        k = int(rng.integers(5, 30))
        while k < len(line) - 3:
            x, y = line[k]
            if not near_crossing(x, y):
                add(x, y, 0.25, 0.25, float(rng.uniform(5.5, 8.0)), 0.0, 0.0, L.MANMADE, (120, 120, 125), "pole")
            k += int(rng.integers(25, 40))
    if not cen:
        add(1e4, 1e4, 1, 1, 1, 0, 0, L.MANMADE, (128, 128, 128), "pole")
    return StaticBoxes(np.array(cen, float), np.array(size, float), np.array(yaw, float),
                       np.array(lab, np.int64), np.array(rgb, np.uint8), kind)


def _conflicts(b: _Builder) -> tuple[np.ndarray, list[set]]:
    """Junction movements that come within 3 m of each other (and do not share an entry lane)."""
    m = len(b.movement_paths)
    out = np.zeros((m, m), bool)
    pts = [resample(p, 1.0) for p, _, _ in b.movement_paths]
    for i in range(m):
        for j in range(i + 1, m):
            if b.movement_paths[i][1] == b.movement_paths[j][1]:
                continue
            d = np.min(np.linalg.norm(pts[i][:, None] - pts[j][None], axis=2))
            out[i, j] = out[j, i] = d < 3.0
    return out, [cw for _, _, cw in b.movement_paths]


def generate_world(rng: np.random.Generator, layout: str | None = None) -> World:
    """Draw one scene's static world.

    :param rng: the scene's generator (the only source of randomness).
    :param layout: force a layout (one of :data:`LAYOUTS`); drawn uniformly when None.
    """
    layout = layout or str(rng.choice(LAYOUTS))
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; choose from {LAYOUTS}")
    b = _Builder(rng)
    limit = float(rng.uniform(10.0, 15.0))
    if layout in ("straight", "curved"):
        lanes = _build_linear(b, rng, layout == "curved", limit)
    else:
        lanes = _build_junction(b, rng, (0, 1, 2, 3) if layout == "4-way" else (0, 1, 2), limit)
    raster = _Raster(b.drivable + b.walkways, GROUND_RES)
    ground = np.zeros(raster.shape, np.uint8)
    raster.fill(ground, b.walkways, L.GROUND_SIDEWALK)
    raster.fill(ground, b.drivable, L.GROUND_ROAD)
    raster.fill(ground, b.parking, L.GROUND_PARKING)
    raster.lines(ground, b.white, L.GROUND_WHITE)
    raster.lines(ground, b.yellow, L.GROUND_YELLOW)
    raster.fill(ground, b.zebra, L.GROUND_WHITE)
    raster.fill(ground, b.stop_lines, L.GROUND_WHITE)
    occ = (ground != L.GROUND_TERRAIN).astype(np.uint8)
    statics = _statics(b, rng, raster, occ)
    conflicts, mv_cw = _conflicts(b)
    # the ego's route: an entry route; start 30-110 m before its stop line (or anywhere on a road)
    entries = [i for i, r in enumerate(b.routes) if r.entry >= 0]
    ego_route = int(rng.choice(entries))
    r = b.routes[ego_route]
    if r.stops and layout in ("4-way", "T"):
        start = max(10.0, r.stops[0].stop_s - float(rng.uniform(30, 110)))
    else:
        start = float(rng.uniform(40, 120))
    return World(layout=layout, lanes_per_direction=lanes, speed_limit=limit, drivable=b.drivable,
                 lanes=b.lanes, lane_paths=b.lane_paths, ped_crossings=b.ped_crossings,
                 walkways=b.walkways, stop_lines=b.stop_lines, stop_line_crosswalks=b.stop_line_cw,
                 road_edges=b.road_edges, crossings=b.crossings, vehicle_routes=b.routes,
                 exit_routes=b.exit_routes, ped_routes=b.ped_routes, movement_conflicts=conflicts,
                 movement_crosswalks=mv_cw, statics=statics, parking_slots=b.parking_slots,
                 ground=ground, ground_origin=raster.origin, ground_res=raster.res,
                 ego_route=ego_route, ego_start_s=start)
