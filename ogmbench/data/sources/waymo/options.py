"""What the segment reader and the map rasterizer need of the Waymo source's options (a small
picklable object, so neither needs the source itself)."""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["WaymoReadOptions"]


@dataclass(frozen=True)
class WaymoReadOptions:
    """The source options a segment is read with (see :class:`WaymoSource` for each)."""

    lasers: tuple[str, ...] = ("TOP",)
    returns: tuple[int, ...] = (1,)
    lane_half_width: float = 1.8
    clip_to_road_edges: bool = True
    close_gaps: float = 0.0
    stop_line_depth: float = 1.0
    check_crc: bool = True
