"""The map raster every source shares: layers rasterized once per scene, sampled per frame.

A scene's map layers are rasterized once, north-aligned, at the grid resolution, over the
bounding box of the ego positions plus a margin (:meth:`MapRaster.bounds`); each frame then
samples that raster at the ego grid's cell centres moved by the frame's pose (nearest cell, 0
outside the raster). One rasterization per scene instead of one per frame; the resampling shifts
edges by at most half a cell.

**Margin rule.** The raster reaches ``hypot(extent[1], extent[3]) + 4 * resolution`` beyond the
ego positions' bounding box on every side: the grid's half diagonal (the farthest a cell centre
can be from the ego, whatever the yaw) plus four cells, so no cell centre of any frame falls
outside the raster. The origin is not snapped to a multiple of the resolution.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from ogmbench.grid import GridSpec

__all__ = ["MapRaster", "MARGIN_CELLS"]

#: Cells added to the grid's half diagonal around the trajectory (see the module docstring).
MARGIN_CELLS = 4


class MapRaster:
    """Map layers rasterized in a fixed planar frame (global, or Waymo's map frame).

    ``layers[:, i, j]`` covers ``x in [x0 + j res, x0 + (j + 1) res)`` and
    ``y in [y0 + i res, y0 + (i + 1) res)`` (row 0 the southern edge); a polygon rasterizer
    fills cell (i, j) by its centre ``(x0 + (j + 0.5) res, y0 + (i + 0.5) res)``.
    """

    def __init__(self, layers: np.ndarray, x0: float, y0: float, grid: GridSpec):
        """:param layers: <np.uint8: n_layers, rows, cols> 0/1."""
        self.layers = layers
        self.x0 = float(x0)
        self.y0 = float(y0)
        self.grid = grid
        xs, ys = grid.cell_centres()
        self._cells_x, self._cells_y = np.ascontiguousarray(xs.ravel()), np.ascontiguousarray(ys.ravel())

    @staticmethod
    def bounds(positions_xy: np.ndarray, grid: GridSpec) -> tuple[float, float, int, int]:
        """``(x0, y0, rows, cols)`` of the raster that covers ego positions <n, 2> by the margin
        rule of the module docstring."""
        res = grid.resolution
        margin = np.hypot(grid.extent[1], grid.extent[3]) + MARGIN_CELLS * res
        lo = positions_xy.min(axis=0) - margin
        hi = positions_xy.max(axis=0) + margin
        cols = int(math.ceil((hi[0] - lo[0]) / res))
        rows = int(math.ceil((hi[1] - lo[1]) / res))
        return float(lo[0]), float(lo[1]), rows, cols

    def sample(self, rotation: np.ndarray, translation) -> np.ndarray:
        """<np.uint8: n_layers, H, W>: the raster at the grid's cell centres ``c`` taken to
        ``rotation @ c + translation`` (<2, 2>, <2>) in the raster's frame; 0 outside it."""
        r, t = rotation, translation
        out = np.zeros((self.layers.shape[0], self._cells_x.size), dtype=np.uint8)
        _sample_cells(self.layers, self._cells_x, self._cells_y, float(r[0, 0]), float(r[0, 1]),
                      float(r[1, 0]), float(r[1, 1]), float(t[0]), float(t[1]), self.x0, self.y0,
                      float(self.grid.resolution), out)
        return out.reshape(out.shape[0], *self.grid.shape)

    def __call__(self, global_from_ego: np.ndarray) -> np.ndarray:
        """:meth:`sample` at one ego pose <4, 4> when the raster is in the global frame: the
        grid's cells taken by the pose's x-y block (a cell at ego (x, y, 0) lands at global
        ``m[:2, :2] @ (x, y) + m[:2, 3]``)."""
        m = global_from_ego
        return self.sample(m[:2, :2], m[:2, 3])


@nb.njit(cache=True, nogil=True)
def _sample_cells(layers, cells_x, cells_y, r00, r01, r10, r11, t0, t1, x0, y0, res, out):  # pragma: no cover - numba
    """Nearest-cell lookup of every grid cell in one pass (the arithmetic of NumPy's
    ``r00 * x + r01 * y + t0`` and ``floor((gx - x0) / res)`` per element, the same bits)::

        gx = r00 * cells_x + r01 * cells_y + t0;  gy = r10 * cells_x + r11 * cells_y + t1
        col, row = floor((gx - x0) / res), floor((gy - y0) / res)
        out[:, k] = layers[:, row, col] where (row, col) lies in the raster, else left as is

    :param layers: <np.uint8: n_layers, rows, cols>; :param cells_x, cells_y: <np.float64: m>
        cell centres; :param out: <np.uint8: n_layers, m>, zeros, filled in place.
    """
    n, rows, cols = layers.shape
    for k in range(cells_x.shape[0]):
        gx = r00 * cells_x[k] + r01 * cells_y[k] + t0
        gy = r10 * cells_x[k] + r11 * cells_y[k] + t1
        col = np.floor((gx - x0) / res)
        row = np.floor((gy - y0) / res)
        if row >= 0 and row < rows and col >= 0 and col < cols:
            i, j = int(row), int(col)
            for layer in range(n):
                out[layer, k] = layers[layer, i, j]
