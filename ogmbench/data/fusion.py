"""Temporal fusion of per-sweep measurements into an occupancy grid that moves with the ego.

Default (docs/kernels.md, "Temporal fusion"): Dempster–Shafer evidence on the frame {occupied, free}. Per sweep:

1. warp the previous masses into the current ego frame (SE(2), bilinear, outside -> unknown);
2. decay them toward unknown: ``m_O <- min(alpha m_O, 1 - m_F)``, ``m_F <- min(alpha m_F, 1 - m_O)``;
3. combine with the sweep's measurement masses (``occupied_mass`` at occupied cells,
   ``free_mass`` at free cells, nothing elsewhere) by Dempster's rule;
4. output the pignistic probability ``p = m_O + (1 - m_O - m_F) / 2``.

Options: ``mode="log_odds"`` (Bayesian log-odds with the same decay, clamped) and
``mode="single_scan"`` (no memory: the measurement alone).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from ogmbench import libm
from ogmbench.grid import GridSpec, relative_pose_se2
from ogmbench.validation import as_transform

MODES = ("dempster_shafer", "log_odds", "single_scan")


@dataclass(frozen=True)
class FusionParams:
    """Options of :class:`OccupancyFilter`.

    :param occupied_mass: evidence for "occupied" of an occupied measurement cell.
    :param free_mass: evidence for "free" of a free measurement cell.
    :param decay: alpha per sweep applied to old evidence (masses, or log-odds in that mode).
    :param logodds_limit: clamp of |log-odds| in log-odds mode.
    :param conflict_reset: Dempster-Shafer mode: conflict above which a cell forgets its old
        evidence and takes the measurement; 1.0 disables it (pure Dempster's rule).
    """

    mode: str = "dempster_shafer"
    occupied_mass: float = 0.95
    free_mass: float = 0.95
    decay: float = 0.9
    logodds_limit: float = 6.0
    conflict_reset: float = 0.5

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"fusion mode must be one of {MODES}, got {self.mode!r}")
        for name in ("occupied_mass", "free_mass"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in (0, 1)")
        if not 0.0 <= self.decay <= 1.0:
            raise ValueError("decay must be in [0, 1]")
        if not 0.0 < self.conflict_reset <= 1.0:
            raise ValueError("conflict_reset must be in (0, 1]")


# --------------------------------------------------------------------------------------------
# Kernels
# --------------------------------------------------------------------------------------------

def grid_affine(grid: GridSpec, prev_from_cur: np.ndarray) -> np.ndarray:
    """2x3 map from current-grid continuous coordinates (u, v) to previous-grid ones.

    ``u = x / res + W/2``, ``v = y / res + H/2``; built so that the identity pose gives the
    identity map exactly (no floating-point residue), which makes an identity warp exact.
    """
    r = prev_from_cur[:2, :2]
    t = prev_from_cur[:2, 2] / grid.resolution
    cu, cv = grid.width / 2, grid.height / 2
    a = np.empty((2, 3))
    a[:, :2] = r
    a[0, 2] = t[0] + cu - (r[0, 0] * cu + r[0, 1] * cv)
    a[1, 2] = t[1] + cv - (r[1, 0] * cu + r[1, 1] * cv)
    return a


@nb.njit(cache=True)
def warp_bilinear(src, affine, fill):
    """Resample grids into a moved frame.

    For every target cell (row, col), its centre (u, v) = (col + 0.5, H - row - 0.5) maps to
    (u', v') = affine @ (u, v, 1) in the source; the value is the bilinear interpolation of the
    source cell centres around (u', v'), with ``fill`` for any neighbour outside the source.
    Like ``scipy.ndimage.map_coordinates(order=1, cval=fill)`` per channel.

    :param src: <np.float32: C, H, W>.
    :return: <np.float32: C, H, W>.
    """
    c_n, h, w = src.shape
    out = np.empty_like(src)
    for row in range(h):
        v = h - row - 0.5
        for col in range(w):
            u = col + 0.5
            fu = affine[0, 0] * u + affine[0, 1] * v + affine[0, 2] - 0.5
            fv = affine[1, 0] * u + affine[1, 1] * v + affine[1, 2] - 0.5
            i0 = int(np.floor(fu))
            j0 = int(np.floor(fv))
            wx = fu - i0
            wy = fv - j0
            # Source rows of the two neighbour centres (v index j -> row h - 1 - j).
            r0 = h - 1 - j0
            r1 = r0 - 1
            if 0 <= i0 and i0 + 1 < w and 1 <= r0 and r0 < h:  # all four inside: fast path
                w00 = (1.0 - wx) * (1.0 - wy)
                w10 = wx * (1.0 - wy)
                w01 = (1.0 - wx) * wy
                w11 = wx * wy
                for c in range(c_n):
                    out[c, row, col] = (w00 * src[c, r0, i0] + w10 * src[c, r0, i0 + 1]
                                        + w01 * src[c, r1, i0] + w11 * src[c, r1, i0 + 1])
                continue
            for c in range(c_n):
                acc = 0.0
                for dj in range(2):
                    wj = wy if dj == 1 else 1.0 - wy
                    if wj == 0.0:
                        continue
                    r = r0 - dj
                    for di in range(2):
                        wi = wx if di == 1 else 1.0 - wx
                        if wi == 0.0:
                            continue
                        i = i0 + di
                        if 0 <= i < w and 0 <= r < h:
                            acc += wi * wj * src[c, r, i]
                        else:
                            acc += wi * wj * fill
                out[c, row, col] = acc
    return out


@nb.njit(cache=True)
def dempster_shafer_update(masses, state, occupied_mass, free_mass, decay, conflict_reset=1.0):
    """Decay the masses and combine them with one measurement by Dempster's rule, in place.

    ``masses[0]`` = m_O, ``masses[1]`` = m_F (unknown = 1 - m_O - m_F), first decayed to
    ``min(decay m_O, 1 - m_F)`` and ``min(decay m_F, 1 - m_O)``. With the measurement
    (z_O, z_F) = (occupied_mass, 0) at OCCUPIED cells, (0, free_mass) at FREE cells and (0, 0)
    elsewhere, and conflict K = m_O z_F + m_F z_O::

        m_O' = (m_O z_O + m_O z_U + m_U z_O) / (1 - K)
        m_F' = (m_F z_F + m_F z_U + m_U z_F) / (1 - K)

    except where K > ``conflict_reset``: there (m_O', m_F') = (z_O, z_F).
    """
    h, w = state.shape
    for r in range(h):
        for c in range(w):
            m_o = masses[0, r, c]
            m_f = masses[1, r, c]
            d_o = min(decay * m_o, 1.0 - m_f)
            d_f = min(decay * m_f, 1.0 - m_o)
            s = state[r, c]
            if s == 0:
                masses[0, r, c] = d_o
                masses[1, r, c] = d_f
                continue
            z_o = occupied_mass if s == 2 else 0.0
            z_f = free_mass if s == 1 else 0.0
            z_u = 1.0 - z_o - z_f
            d_u = 1.0 - d_o - d_f
            conflict = d_o * z_f + d_f * z_o
            norm = 1.0 - conflict
            if conflict > conflict_reset or norm <= 1e-12:  # motion (or total conflict)
                masses[0, r, c] = z_o
                masses[1, r, c] = z_f
                continue
            masses[0, r, c] = (d_o * z_o + d_o * z_u + d_u * z_o) / norm
            masses[1, r, c] = (d_f * z_f + d_f * z_u + d_u * z_f) / norm


@nb.njit(cache=True)
def log_odds_update(logodds, state, occupied_logodds, free_logodds, decay, limit):
    """``l <- clip(decay * l + z, -limit, limit)`` with z the measurement's log-odds, in place."""
    h, w = state.shape
    for r in range(h):
        for c in range(w):
            value = decay * logodds[0, r, c]
            s = state[r, c]
            if s == 2:
                value += occupied_logodds
            elif s == 1:
                value += free_logodds
            logodds[0, r, c] = min(max(value, -limit), limit)


@nb.njit(cache=True)
def pignistic_probability(masses):
    """``m_O + 0.5 (1 - m_O - m_F)`` clipped to [0, 1], as <np.float32: H, W>."""
    _, h, w = masses.shape
    out = np.empty((h, w), dtype=np.float32)
    for r in range(h):
        for c in range(w):
            p = masses[0, r, c] + 0.5 * (1.0 - masses[0, r, c] - masses[1, r, c])
            out[r, c] = min(max(p, 0.0), 1.0)
    return out


# --------------------------------------------------------------------------------------------
# The filter
# --------------------------------------------------------------------------------------------

class OccupancyFilter:
    """Fuses the measurement grids of consecutive sweeps of one scene.

    Usage::

        f = OccupancyFilter(grid, FusionParams())
        for sweep in scene:
            f.update(state, global_from_ego)     # state from ray_cast_sweep
            p = f.probability()                  # <np.float32: H, W>
    """

    def __init__(self, grid: GridSpec = GridSpec(), params: FusionParams = FusionParams()):
        self.grid = grid
        self.params = params
        if params.mode == "log_odds":
            p_occ = 0.5 + 0.5 * params.occupied_mass  # pignistic value of one measurement
            p_free = 0.5 - 0.5 * params.free_mass
            self._z_occ = math.log(p_occ / (1 - p_occ))
            self._z_free = math.log(p_free / (1 - p_free))
        self.reset()

    def reset(self) -> None:
        """Forget everything: all cells unknown."""
        channels = 1 if self.params.mode == "log_odds" else 2
        self.evidence = np.zeros((channels, *self.grid.shape), dtype=np.float32)
        self.global_from_ego: np.ndarray | None = None

    def warp_to(self, global_from_ego: np.ndarray) -> None:
        """Move the evidence into the ego frame ``global_from_ego`` (no decay, no measurement)."""
        global_from_ego = as_transform(global_from_ego, "global_from_ego")
        if self.global_from_ego is not None and self.params.mode != "single_scan":
            prev_from_cur = relative_pose_se2(self.global_from_ego, global_from_ego)
            if not np.array_equal(prev_from_cur, np.eye(3)):
                affine = grid_affine(self.grid, prev_from_cur)
                self.evidence = warp_bilinear(self.evidence, affine, 0.0)
        self.global_from_ego = global_from_ego

    def update(self, state: np.ndarray, global_from_ego: np.ndarray) -> None:
        """Add one sweep's measurement grid taken at ego pose ``global_from_ego``.

        :param state: <np.uint8: H, W> from :func:`ogmbench.data.raycast.ray_cast_sweep`.
        :param global_from_ego: <np.float64: 4, 4> ego pose of the sweep.
        """
        if state.shape != self.grid.shape or state.dtype != np.uint8:
            raise ValueError(f"state must be uint8 {self.grid.shape}, got {state.dtype} {state.shape}")
        self.warp_to(global_from_ego)
        p = self.params
        if p.mode == "dempster_shafer":
            dempster_shafer_update(self.evidence, state, p.occupied_mass, p.free_mass, p.decay,
                                   p.conflict_reset)
        elif p.mode == "log_odds":
            log_odds_update(self.evidence, state, self._z_occ, self._z_free, p.decay,
                            p.logodds_limit)
        else:
            self.evidence[:] = 0.0
            dempster_shafer_update(self.evidence, state, p.occupied_mass, p.free_mass, 0.0)

    def probability(self) -> np.ndarray:
        """Occupancy probability of every cell, <np.float32: H, W> in [0, 1]."""
        if self.params.mode == "log_odds":
            return (1.0 / (1.0 + libm.exp(-self.evidence[0]))).astype(np.float32)
        return pignistic_probability(self.evidence)
