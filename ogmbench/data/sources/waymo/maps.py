"""Waymo ``map_features`` to map layers: the derived drivable area and stop lines, polygon fill.

Waymo has no drivable-area polygon: ``drivable_area`` is derived (lane centre lines buffered by
half a lane width, united, cut at the road edges, plus driveway polygons), see
:func:`drivable_area_polygons`; ``stop_line`` is derived from stop signs. The layers are filled
into a :class:`~ogmbench.data.sources.map_raster.MapRaster` in the map frame
(:func:`rasterize_map_features`).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ogmbench.data.sources.base import SourceError
from ogmbench.data.sources.map_raster import MapRaster
from ogmbench.grid import GridSpec

if TYPE_CHECKING:
    from ogmbench.data.sources.waymo.options import WaymoReadOptions

__all__ = ["drivable_area_polygons", "rasterize_map_features"]


def _polyline(points) -> np.ndarray:
    """<np.float64: n, 2> x, y of repeated MapPoint."""
    return np.array([(p.x, p.y) for p in points], dtype=np.float64).reshape(-1, 2)


def drivable_area_polygons(lanes: list[np.ndarray], road_edges: list[np.ndarray],
                           driveways: list[np.ndarray], lane_half_width: float,
                           clip_to_road_edges: bool = True, close_gaps: float = 0.0):
    """The derived drivable area (Waymo maps have no drivable polygon).

    1. every lane centre polyline is buffered by ``lane_half_width`` (flat caps at its ends, so
       consecutive lanes join without bulging into the crossing road);
    2. the buffers are united; with ``close_gaps > 0`` (metres) the union is closed
       morphologically (``buffer(+close_gaps).buffer(-close_gaps)``), which fills junctions whose
       lanes stop at the junction and slivers between lanes narrower than the gap;
    3. with ``clip_to_road_edges``, the union is cut along the road-edge polylines and only the
       pieces that contain a stretch of lane centre line are kept: a buffer that spills over a
       curb loses the part beyond it;
    4. driveway polygons, when present, are added.

    :param lanes, road_edges: lists of <np.float64: n, 2> polylines (map frame).
    :param driveways: list of <np.float64: n, 2> polygon rings.
    :return: a shapely (Multi)Polygon, possibly empty.
    """
    import shapely
    from shapely.geometry import LineString, Point, Polygon
    from shapely.ops import polygonize, unary_union

    lines = [LineString(p) if len(p) > 1 else Point(p[0]) for p in lanes if len(p)]
    if not lines:
        area = Polygon()
    else:
        area = unary_union([g.buffer(lane_half_width, cap_style="flat") if g.geom_type != "Point"
                            else g.buffer(lane_half_width) for g in lines])
        if close_gaps > 0:
            area = area.buffer(close_gaps).buffer(-close_gaps)
        edges = [LineString(p) for p in road_edges if len(p) > 1]
        if clip_to_road_edges and edges and not area.is_empty:
            edge_union = unary_union(edges).intersection(area.buffer(1e-6))
            if not edge_union.is_empty:
                faces = list(polygonize(unary_union([area.boundary, edge_union])))
                centre = unary_union(lines)
                keep = [f for f in faces if f.intersection(centre).length > 1e-6
                        or f.buffer(-1e-6).intersects(centre)]
                if keep:
                    area = unary_union(keep)
    rings = [Polygon(p) for p in driveways if len(p) >= 3]
    rings = [shapely.make_valid(r) for r in rings]
    if rings:
        area = unary_union([area, *rings])
    return area


def _stop_line_polygons(stop_signs, lanes_by_id: dict[int, np.ndarray], half_width: float,
                        depth: float):
    """Stop lines derived from stop signs: across each controlled lane, nearest the sign.

    A rectangle ``2 * half_width`` wide across the lane and ``depth`` long along it, centred on
    the lane polyline point nearest the sign. Signs without known lanes give nothing.
    """
    from shapely.geometry import Polygon

    polys = []
    for pos, lane_ids in stop_signs:
        for lid in lane_ids:
            lane = lanes_by_id.get(int(lid))
            if lane is None or len(lane) < 2:
                continue
            k = int(np.argmin(np.hypot(lane[:, 0] - pos[0], lane[:, 1] - pos[1])))
            a, b = lane[max(k - 1, 0)], lane[min(k + 1, len(lane) - 1)]
            d = b - a
            n = float(np.hypot(*d))
            if n < 1e-9:
                continue
            t = d / n
            nrm = np.array([-t[1], t[0]])
            c = lane[k]
            polys.append(Polygon([c + s1 * depth / 2 * t + s2 * half_width * nrm
                                  for s1, s2 in ((-1, -1), (1, -1), (1, 1), (-1, 1))]))
    return polys


def _fill(canvas: np.ndarray, geom, x0: float, y0: float, res: float) -> None:
    """Fill a shapely (Multi)Polygon into ``canvas`` (row i at y0 + (i + 0.5) res), in place."""
    import cv2

    if geom is None or geom.is_empty:
        return
    shift = 8
    scale = float(1 << shift)
    geoms = getattr(geom, "geoms", [geom])
    for g in geoms:
        if g.geom_type == "GeometryCollection" or hasattr(g, "geoms"):
            _fill(canvas, g, x0, y0, res)
            continue
        if g.geom_type != "Polygon" or g.is_empty:
            continue
        contours = []
        for ring in (g.exterior, *g.interiors):
            xy = np.asarray(ring.coords, dtype=np.float64)[:, :2]
            px = np.round(((xy[:, 0] - x0) / res - 0.5) * scale).astype(np.int64)
            py = np.round(((xy[:, 1] - y0) / res - 0.5) * scale).astype(np.int64)
            contours.append(np.stack([px, py], axis=1).astype(np.int32).reshape(-1, 1, 2))
        cv2.fillPoly(canvas, contours, 1, lineType=cv2.LINE_8, shift=shift)


def rasterize_map_features(features, centres_xy: np.ndarray, grid: GridSpec,
                           layers: tuple[str, ...], options: "WaymoReadOptions", where: str
                           ) -> MapRaster:
    """``layers`` of a segment's ``map_features`` filled into a map-frame :class:`MapRaster`
    that covers the map-frame ego positions ``centres_xy`` <n, 2> by its margin rule.

    :param options: the source's options, for ``lane_half_width``, ``clip_to_road_edges``,
        ``close_gaps`` and ``stop_line_depth``. :param where: the file, for messages.
    :raises SourceError: the trajectory spans too large an area to rasterize.
    """
    import shapely
    from shapely.geometry import Polygon

    lanes, lanes_by_id, edges, crosswalks, driveways, stops = [], {}, [], [], [], []
    for mf in features:
        kind = mf.WhichOneof("feature_data")
        if kind == "lane":
            p = _polyline(mf.lane.polyline)
            lanes.append(p)
            lanes_by_id[int(mf.id)] = p
        elif kind == "road_edge":
            edges.append(_polyline(mf.road_edge.polyline))
        elif kind == "crosswalk":
            crosswalks.append(_polyline(mf.crosswalk.polygon))
        elif kind == "driveway":
            driveways.append(_polyline(mf.driveway.polygon))
        elif kind == "stop_sign":
            stops.append(((mf.stop_sign.position.x, mf.stop_sign.position.y),
                          list(mf.stop_sign.lane)))
    res = float(grid.resolution)
    x0, y0, rows, cols = MapRaster.bounds(centres_xy, grid)
    if rows * cols * len(layers) > 64_000_000:
        raise SourceError(f"waymo: {where}: trajectory spans {rows * res:.0f} x "
                          f"{cols * res:.0f} m, too large to rasterize the map")
    world = np.zeros((len(layers), rows, cols), np.uint8)
    # only features near the raster matter (a segment's map reaches far beyond its drive)
    pad = options.lane_half_width + options.close_gaps + 2.0
    box = (x0 - pad, y0 - pad, x0 + cols * res + pad, y0 + rows * res + pad)

    def near(p: np.ndarray) -> bool:
        return bool(len(p)) and not (p[:, 0].max() < box[0] or p[:, 0].min() > box[2]
                                     or p[:, 1].max() < box[1] or p[:, 1].min() > box[3])

    lanes, edges = [p for p in lanes if near(p)], [p for p in edges if near(p)]
    crosswalks, driveways = [p for p in crosswalks if near(p)], [p for p in driveways if near(p)]
    for li, layer in enumerate(layers):
        if layer == "drivable_area":
            geom = drivable_area_polygons(lanes, edges, driveways, options.lane_half_width,
                                          options.clip_to_road_edges, options.close_gaps)
            _fill(world[li], geom, x0, y0, res)
        elif layer == "ped_crossing":
            for ring in crosswalks:
                if len(ring) >= 3:
                    _fill(world[li], shapely.make_valid(Polygon(ring)), x0, y0, res)
        elif layer == "stop_line":
            for poly in _stop_line_polygons(stops, lanes_by_id, options.lane_half_width,
                                            options.stop_line_depth):
                _fill(world[li], poly, x0, y0, res)
    return MapRaster(world, x0, y0, grid)
