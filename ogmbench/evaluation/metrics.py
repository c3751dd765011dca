"""The benchmark's metrics: image similarity (IS) and occupied-cell accuracy (Acc).

Definitions (docs/metrics.md):

- Cells are classed from occupancy probability p: occupied ``p >= occupied_threshold`` (0.85),
  free ``p < free_threshold`` (0.20), occluded (unknown) otherwise.
- IS (Birk & Carpin 2006): ``psi(m1, m2) = sum_c d(m1, m2, c) + d(m2, m1, c)`` where
  ``d(m1, m2, c)`` is the mean, over m1's class-c cells, of the Manhattan distance to the
  nearest class-c cell of m2. Lower is better; a grid against itself scores 0.
- A direction whose class is empty in m1 or absent from m2 scores ``H + W`` (rule
  ``"reference"``, as the public reference code); rule ``"zero_if_both_empty"`` scores 0 when
  both grids lack the class.
- Acc: recall of occupied cells, ``|pred occ & truth occ| / |truth occ|``, NaN without
  occupied truth.

How IS is computed fast. The nearest same-class distance is an exact L1 distance transform,
which is separable: a forward and a backward sweep ``x[i] = min(x[i], x[i-1] + 1)`` along one
axis, then the same along the other. All three classes of a grid are transformed at once: each
cell holds 4 lanes (occupied, occluded, free, padding) of a small unsigned integer, 0 on class
cells and the lane maximum elsewhere, so a grid is an ``(H, W * 4)`` array whose rows are long
contiguous vectors. A sweep along axis 0 then updates whole rows with SIMD min/add; the sweep
along the other axis runs on the cell-wise transpose (one 4-byte move per cell), so both sweeps
vectorize. The transform is 0 exactly on class cells, so the sums ``d`` needs come from one
final pass over the two transposed transforms, each masked by the other grid's zeros.

A grid's transforms depend on that grid alone, so a grid scored in many pairs needs them once:
:func:`lane_transforms` makes them (:class:`LaneTransforms`) and
:func:`image_similarity_of_transforms` runs only that final pass, with the same kernels as
:func:`image_similarity`, so the numbers are the same bit for bit. The evaluator uses this for
truth frames, each in the future of up to F windows, and for forecasts that repeat one grid.
"""
from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange, uintp

__all__ = [
    "CLASS_NAMES",
    "EMPTY_CLASS_RULES",
    "LaneTransforms",
    "PredStats",
    "image_similarity",
    "image_similarity_of_transforms",
    "lane_transforms",
    "occupied_accuracy",
]

#: Order of the per-class parts returned by ``image_similarity(..., per_class=True)``.
CLASS_NAMES = ("occupied", "occluded", "free")

#: Accepted values of ``empty_class_rule``.
EMPTY_CLASS_RULES = ("reference", "zero_if_both_empty")

_RULE_REFERENCE = 0
_RULE_ZERO_IF_BOTH_EMPTY = 1
_RULE_CODES = {"reference": _RULE_REFERENCE, "zero_if_both_empty": _RULE_ZERO_IF_BOTH_EMPTY}
_N_LANES = 4  # occupied, occluded, free, padding (keeps a cell a power-of-two bytes wide)


@dataclass(frozen=True)
class PredStats:
    """What ``image_similarity(..., pred_stats=True)`` finds of each predicted grid in its pass.

    :param class_counts: <np.int64: N, 3> cells occupied, occluded, free (``CLASS_NAMES``).
    :param invalid: <np.int64: N> values outside ``valid_range``, or NaN.
    """

    class_counts: np.ndarray
    invalid: np.ndarray


@dataclass(frozen=True)
class LaneTransforms:
    """N grids as the IS kernels see them, made once by :func:`lane_transforms` and scored in
    any number of pairs by :func:`image_similarity_of_transforms`.

    Grid n is row ``index[n]`` of ``dist_t``, so a grid that recurs (a truth frame in the
    future of several windows, a forecast repeated over its frames) is held once.

    :param dist_t: <np.uint8 | np.uint16: M, W, H*4> per distinct grid its transposed lane
        transforms: ``dist_t[m, j, 4 * i + c]`` is the Manhattan distance from cell (i, j) to the
        nearest class-c cell (``CLASS_NAMES`` order; lane 3 is padding), the lane maximum where
        the grid has no class-c cell. The lane dtype is the one of ``_lane_types(H, W)``.
    :param index: <np.intp: N> grid n's row of ``dist_t``.
    :param invalid: <np.int64: M> per row, values outside ``valid_range`` or NaN.
    :param thresholds: (occupied_threshold, free_threshold) the cells were classed with.
    :param valid_range: (low, high) probabilities ``invalid`` counts values outside of;
        None: it counts the values that are not finite.
    """

    dist_t: np.ndarray
    index: np.ndarray
    invalid: np.ndarray
    thresholds: tuple[float, float]
    valid_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        # the kernels index without bounds checks: refuse a malformed record here
        d = self.dist_t
        if (d.ndim != 3 or d.shape[2] % _N_LANES or not d.flags.c_contiguous
                or d.dtype != _lane_types(d.shape[2] // _N_LANES, d.shape[1])[0]):
            raise ValueError(f"dist_t must be a C-contiguous (M, W, H*{_N_LANES}) array of the "
                             f"grid's lane dtype, got {d.dtype} {d.shape}")
        if self.index.dtype != np.intp or self.index.ndim != 1:
            raise ValueError(f"index must be a 1-D np.intp array, got {self.index.dtype} "
                             f"{self.index.shape}")
        if self.index.size and not 0 <= self.index.min() <= self.index.max() < len(d):
            raise ValueError(f"index must lie in 0..{len(d) - 1}")
        if self.invalid.shape != (len(d),):
            raise ValueError(f"invalid must have shape ({len(d)},), got {self.invalid.shape}")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the grids."""
        return self.dist_t.shape[2] // _N_LANES, self.dist_t.shape[1]

    def __len__(self) -> int:
        return len(self.index)


# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------

@njit(cache=True)
def _classify_to_lanes(p, occupied_from, free_below, low, high, cells, cell_occupied, cell_occluded,
                       cell_free):
    """Class every cell of a grid and write its distance-transform seed lanes.

    Equals ``cells[i, j] = cell_occupied if p >= occupied_from else cell_free if
    p < free_below else cell_occluded``, where the ``cell_*`` constants pack the lanes
    (0 on the cell's own class, the lane maximum elsewhere), and counts the values outside
    ``[low, high]``, NaN included (it fails both comparisons). The select is branch-free (the
    classes are exclusive, so each code's difference is XOR-ed in under its mask) and the one
    reduction is an integer count, so the loop vectorizes; the class counts come later, from
    the transforms (``_cross_sums``).

    :param p: <number: H, W> grid, compared as given (thresholds already in p's dtype, exact).
    :param low, high: in p's dtype; ``low > high`` checks nothing.
    :param cells: <np.uint32 or np.uint64: H, W> output, a cell view of the <lane: H, W*4> seeds.
    :return: the number of values outside [low, high] or NaN.
    """
    src = p.ravel()
    dst = cells.ravel()
    to_occupied = cell_occluded ^ cell_occupied
    to_free = cell_occluded ^ cell_free
    if low > high:   # nothing to check (``_finite_range`` of uint8): the select alone
        for k in range(src.size):
            v = src[k]
            dst[k] = (cell_occluded ^ (to_occupied * (v >= occupied_from))
                      ^ (to_free * (v < free_below)))
        return 0
    n_invalid = 0
    for k in range(src.size):
        v = src[k]
        n_invalid += not ((v >= low) & (v <= high))
        dst[k] = (cell_occluded ^ (to_occupied * (v >= occupied_from))
                  ^ (to_free * (v < free_below)))
    return n_invalid


@njit(cache=True)
def _sweep_axis0(x):
    """Exact 1-D L1 distance transform along axis 0, per column, in place.

    Equals ``x[i, k] = min_r (x[r, k] + |i - r|)``: a forward sweep
    ``x[i] = min(x[i], x[i-1] + 1)`` then a backward one. Each step updates a whole row, so
    the inner loop runs over a contiguous axis and vectorizes. Values never overflow: ``+1`` is
    only taken where it is below an existing value.

    :param x: <np.uint8 or np.uint16: n, m>.
    """
    n, m = x.shape
    for i in range(1, n):
        prev = x[i - 1]
        cur = x[i]
        for k in range(m):
            a = cur[k]
            b = prev[k]
            cur[k] = b + 1 if b < a else a
    for i in range(n - 2, -1, -1):
        prev = x[i + 1]
        cur = x[i]
        for k in range(m):
            a = cur[k]
            b = prev[k]
            cur[k] = b + 1 if b < a else a


@njit(cache=True)
def _transpose_cells(cells, cells_t):
    """``cells_t[:] = cells.T`` for 2-D C-contiguous arrays.

    Works in tiles of 16 columns so each written row of ``cells_t`` gets 16 consecutive cells
    before moving on (a plain row-by-row scatter thrashes the cache: the destination stride is a
    power of two). Indices are unsigned so numba emits no negative-index wraparound code.

    :param cells: <np.uint32 or np.uint64: H, W>.
    :param cells_t: <same dtype: W, H> output.
    """
    n_rows, n_cols = cells.shape
    src = cells.ravel()
    dst = cells_t.ravel()
    rows = uintp(n_rows)
    cols = uintp(n_cols)
    tile = uintp(16)
    for j0_signed in range(0, n_cols, 16):
        j0 = uintp(j0_signed)
        width = min(tile, cols - j0)
        for i_signed in range(n_rows):
            i = uintp(i_signed)
            src_at = i * cols + j0
            dst_at = j0 * rows + i
            for jj in range(width):
                dst[dst_at + uintp(jj) * rows] = src[src_at + uintp(jj)]


@njit(cache=True)
def _cross_sums(dist_a, dist_b, sum_a_over_b, sum_b_over_a, zeros_a, zeros_b):
    """Sums of each transform over the other grid's class cells, per lane position, and the
    class cells of each grid.

    Equals ``sum_a_over_b = (dist_a * (dist_b == 0)).sum(axis=0)``, the same with a and b
    swapped, and ``zeros_a = (dist_a == 0).sum(axis=0)``: a transform is 0 exactly on its own
    class cells, so ``dist_b == 0`` marks grid b's cells of that lane's class.

    :param dist_a: <np.uint8 or np.uint16: W, H*4> transposed lane transforms of grid a.
    :param dist_b: like ``dist_a``, grid b.
    :param sum_a_over_b: <np.uint16 or np.uint32: H*4> output (see ``_lane_types`` on why it
        cannot overflow).
    :param sum_b_over_a: like ``sum_a_over_b``.
    :param zeros_a, zeros_b: like ``sum_a_over_b``, the class-cell counts per lane position.
    """
    n, m = dist_a.shape
    for k in range(m):
        sum_a_over_b[k] = 0
        sum_b_over_a[k] = 0
        zeros_a[k] = 0
        zeros_b[k] = 0
    for j in range(n):
        row_a = dist_a[j]
        row_b = dist_b[j]
        for k in range(m):
            a = row_a[k]
            b = row_b[k]
            sum_a_over_b[k] += a if b == 0 else 0
            sum_b_over_a[k] += b if a == 0 else 0
            zeros_a[k] += a == 0
            zeros_b[k] += b == 0


@njit(cache=True)
def _direction_score(cell_sum, n_from, n_to, far, rule):
    """d(m_from, m_to, c) from the summed distances and the class counts of both grids."""
    if n_from == 0 or n_to == 0:
        if rule == _RULE_ZERO_IF_BOTH_EMPTY and n_from == 0 and n_to == 0:
            return 0.0
        return far
    return cell_sum / n_from


@njit(cache=True)
def _transform_grid(p, occupied_from, free_below, low, high, cell_codes, seeds, cells, dist_t,
                    cells_t):
    """The transposed lane transform of one grid: class its cells into seeds, sweep along
    axis 0, transpose cell-wise, sweep along the new axis 0.

    :param p: <number: H, W> grid; thresholds and [low, high] as in ``_classify_to_lanes``.
    :param cell_codes: <np.uint32 or np.uint64: 3> packed seeds of occupied, occluded, free.
    :param seeds: <lane: H, W*4> scratch, ``cells`` its <cell: H, W> view.
    :param dist_t: <lane: W, H*4> output, ``cells_t`` its <cell: W, H> view.
    :return: values of p outside [low, high] or NaN.
    """
    bad = _classify_to_lanes(p, occupied_from, free_below, low, high, cells, cell_codes[0],
                             cell_codes[1], cell_codes[2])
    _sweep_axis0(seeds)
    _transpose_cells(cells, cells_t)
    _sweep_axis0(dist_t)
    return bad


@njit(cache=True)
def _parts_of_transforms(dist1_t, dist2_t, rule, sum12, sum21, zeros1, zeros2, out_parts,
                         out_counts):
    """Per-class IS parts of two grids from their transposed lane transforms,
    ``out_parts[c] = d(m1, m2, c) + d(m2, m1, c)``.

    :param dist1_t: <lane: W, H*4> of grid 1 (``_transform_grid``); ``dist2_t`` of grid 2.
    :param sum12, sum21, zeros1, zeros2: <sum: H*4> scratch (see ``_cross_sums``).
    :param out_parts: <np.float64: 3> output.
    :param out_counts: <np.int64: 3+> output, grid 1's cells occupied, occluded, free in its
        first 3 entries (the others are left as they are).
    """
    n_cols = dist1_t.shape[0]
    n_rows = dist1_t.shape[1] // _N_LANES
    # sum21[k]: transform of grid 1 summed over grid 2's cells -> numerator of d(m2, m1, c)
    _cross_sums(dist1_t, dist2_t, sum21, sum12, zeros1, zeros2)
    far = float(n_rows + n_cols)
    for c in range(3):
        s12 = 0
        s21 = 0
        count1 = 0
        count2 = 0
        for k in range(c, sum12.shape[0], _N_LANES):
            s12 += sum12[k]
            s21 += sum21[k]
            count1 += zeros1[k]
            count2 += zeros2[k]
        out_parts[c] = (_direction_score(s12, count1, count2, far, rule)
                        + _direction_score(s21, count2, count1, far, rule))
        out_counts[c] = count1


@njit(cache=True)
def _pair_parts(p1, p2, thresholds, cell_codes, rule, work, out_parts, out_stats):
    """Per-class IS parts of one pair, ``out_parts[c] = d(m1, m2, c) + d(m2, m1, c)``.

    After the sweeps, lane c of ``dist1_t`` equals, for a class c present in grid 1,
    ``scipy.ndimage.distance_transform_cdt(class_c_mask_1 == 0, metric="taxicab").T`` (and the
    lane maximum everywhere when grid 1 lacks c); likewise grid 2.

    :param p1: <number: H, W> first grid; ``p2`` likewise, same dtype.
    :param thresholds: (occupied_from, free_below, low1, high1, low2, high2) in that dtype, see
        ``_threshold_in_dtype``; [low, high] the range each grid's values are checked against.
    :param cell_codes: <np.uint32 or np.uint64: 3> packed seeds of occupied, occluded, free.
    :param work: scratch from ``_new_work``.
    :param out_parts: <np.float64: 3> output.
    :param out_stats: <np.int64: 4> output, of grid 1: cells occupied, occluded, free, and
        values outside [low1, high1] or NaN.
    :return: values of p2 outside [low2, high2] or NaN.
    """
    (seeds1, seeds2, cells1, cells2, dist1_t, dist2_t, cells1_t, cells2_t, sum12, sum21,
     zeros1, zeros2) = work
    occupied_from, free_below, low, high, low2, high2 = thresholds
    out_stats[3] = _transform_grid(p1, occupied_from, free_below, low, high, cell_codes, seeds1,
                                   cells1, dist1_t, cells1_t)
    bad2 = _transform_grid(p2, occupied_from, free_below, low2, high2, cell_codes, seeds2, cells2,
                           dist2_t, cells2_t)
    _parts_of_transforms(dist1_t, dist2_t, rule, sum12, sum21, zeros1, zeros2, out_parts,
                         out_stats)
    return bad2


@njit(cache=True)
def _new_work(n_rows, n_cols, lane_dtype, cell_dtype, sum_dtype):
    """Scratch arrays for ``_pair_parts``: the seeds <lane: H, W*4> of both grids and their
    <cell: H, W> views, the transposed transforms <lane: W, H*4> and their <cell: W, H> views,
    two <sum: H*4> position sums and two <sum: H*4> class-cell counts (dtypes from
    ``_lane_types``)."""
    seeds1 = np.empty((n_rows, n_cols * _N_LANES), lane_dtype)
    seeds2 = np.empty((n_rows, n_cols * _N_LANES), lane_dtype)
    dist1_t = np.empty((n_cols, n_rows * _N_LANES), lane_dtype)
    dist2_t = np.empty((n_cols, n_rows * _N_LANES), lane_dtype)
    cells1 = seeds1.view(cell_dtype)
    cells2 = seeds2.view(cell_dtype)
    cells1_t = dist1_t.view(cell_dtype)
    cells2_t = dist2_t.view(cell_dtype)
    sum12 = np.empty(n_rows * _N_LANES, sum_dtype)
    sum21 = np.empty(n_rows * _N_LANES, sum_dtype)
    zeros1 = np.empty(n_rows * _N_LANES, sum_dtype)
    zeros2 = np.empty(n_rows * _N_LANES, sum_dtype)
    return (seeds1, seeds2, cells1, cells2, dist1_t, dist2_t, cells1_t, cells2_t, sum12, sum21,
            zeros1, zeros2)


@njit(cache=True)
def _is_parts_serial(p1, p2, thresholds, cell_codes, rule, work, out_parts, out_stats, bad2):
    """IS parts of every pair of two stacks, one thread.

    :param p1: <number: N, H, W>; ``p2`` likewise.
    :param work: scratch from ``_new_work`` (reused across calls by the caller).
    :param out_parts: <np.float64: N, 3> output, per-class parts.
    :param out_stats: <np.int64: N, 4> output, p1[n]'s stats (see ``_pair_parts``).
    :param bad2: <np.int64: N> output, p2[n]'s values outside its range or NaN.
    """
    for n in range(p1.shape[0]):
        bad2[n] = _pair_parts(p1[n], p2[n], thresholds, cell_codes, rule, work, out_parts[n],
                              out_stats[n])


@njit(cache=True, parallel=True)
def _is_parts_parallel(p1, p2, thresholds, cell_codes, rule, lane_dtype, cell_dtype, sum_dtype, out_parts,
                       out_stats, bad2, n_chunks):
    """``_is_parts_serial`` with the stack split into ``n_chunks`` contiguous chunks run on
    numba's threads; each chunk allocates its scratch once."""
    n_pairs, n_rows, n_cols = p1.shape
    chunk = (n_pairs + n_chunks - 1) // n_chunks
    for t in prange(n_chunks):
        start = t * chunk
        stop = min(start + chunk, n_pairs)
        if start < stop:
            work = _new_work(n_rows, n_cols, lane_dtype, cell_dtype, sum_dtype)
            for n in range(start, stop):
                bad2[n] = _pair_parts(p1[n], p2[n], thresholds, cell_codes, rule, work,
                                      out_parts[n], out_stats[n])


@njit(cache=True, parallel=True)
def _transform_stack(p, occupied_from, free_below, low, high, cell_codes, lane_dtype, cell_dtype,
                     out_dist_t, out_bad, n_chunks):
    """``_transform_grid`` of every grid of a stack, in ``n_chunks`` contiguous chunks on
    numba's threads; each chunk allocates its seed scratch once.

    :param p: <number: N, H, W>; thresholds and [low, high] as in ``_classify_to_lanes``.
    :param out_dist_t: <lane: N, W, H*4> output, the transposed lane transforms.
    :param out_bad: <np.int64: N> output, each grid's values outside [low, high] or NaN.
    """
    n_grids, n_rows, n_cols = p.shape
    chunk = (n_grids + n_chunks - 1) // n_chunks
    for t in prange(n_chunks):
        start = t * chunk
        stop = min(start + chunk, n_grids)
        if start < stop:
            seeds = np.empty((n_rows, n_cols * _N_LANES), lane_dtype)
            cells = seeds.view(cell_dtype)
            for n in range(start, stop):
                dist_t = out_dist_t[n]
                out_bad[n] = _transform_grid(p[n], occupied_from, free_below, low, high,
                                             cell_codes, seeds, cells, dist_t,
                                             dist_t.view(cell_dtype))


@njit(cache=True)
def _repeats_previous(words, out):
    """``out[n] = (words[n] == words[n - 1]).all()`` for n >= 1, ``out[0] = False``.

    Compares in blocks of 256 words: the XOR-OR inside a block vectorizes, and the test after
    each block stops at a grid's first difference, so a model whose frames all differ pays
    little for the check.

    :param words: <np.uint64 or np.uint8: N, m> the raw bytes of each grid.
    :param out: <np.bool_: N> output.
    """
    n_grids, m = words.shape
    if n_grids:
        out[0] = False
    for n in range(1, n_grids):
        a = words[n]
        b = words[n - 1]
        same = True
        for k0 in range(0, m, 256):
            diff = 0
            for k in range(k0, min(k0 + 256, m)):
                diff |= a[k] ^ b[k]
            if diff != 0:
                same = False
                break
        out[n] = same


@njit(cache=True, parallel=True)
def _transform_pair_parts(dist1_t, index1, dist2_t, index2, rule, sum_dtype, out_parts,
                          out_counts, n_chunks):
    """``_parts_of_transforms`` of the pairs ``(dist1_t[index1[n]], dist2_t[index2[n]])``, in
    ``n_chunks`` contiguous chunks on numba's threads.

    :param dist1_t: <lane: M1, W, H*4>; ``dist2_t`` <lane: M2, W, H*4>.
    :param index1: <np.intp: N> rows of dist1_t, within 0..M1-1 (unchecked here);
        ``index2`` likewise.
    :param out_parts: <np.float64: N, 3> output.
    :param out_counts: <np.int64: N, 3> output, grid 1's class-cell counts.
    """
    n_pairs = index1.shape[0]
    m = dist1_t.shape[2]
    chunk = (n_pairs + n_chunks - 1) // n_chunks
    for t in prange(n_chunks):
        start = t * chunk
        stop = min(start + chunk, n_pairs)
        if start < stop:
            sum12 = np.empty(m, sum_dtype)
            sum21 = np.empty(m, sum_dtype)
            zeros1 = np.empty(m, sum_dtype)
            zeros2 = np.empty(m, sum_dtype)
            for n in range(start, stop):
                _parts_of_transforms(dist1_t[index1[n]], dist2_t[index2[n]], rule, sum12, sum21,
                                     zeros1, zeros2, out_parts[n], out_counts[n])


@njit(cache=True)
def _occupied_recall_counts(pred, truth, pred_from, truth_from, out_hits, out_truth, bad):
    """Per pair, ``out_hits = ((pred >= pred_from) & (truth >= truth_from)).sum()`` and
    ``out_truth = (truth >= truth_from).sum()``; ``bad[n]`` counts non-finite values of
    pred[n] and truth[n].

    :param pred: <number: N, H, W>; ``truth`` likewise.
    :param out_hits: <np.int64: N>; ``out_truth`` <np.int64: N>; ``bad`` <np.int64: N, 2>.
    """
    n_pairs, n_rows, n_cols = pred.shape
    for n in range(n_pairs):
        hits = 0
        n_truth = 0
        bad_pred = 0
        bad_truth = 0
        for i in range(n_rows):
            row_p = pred[n, i]
            row_t = truth[n, i]
            for j in range(n_cols):
                vp = row_p[j]
                vt = row_t[j]
                is_truth = vt >= truth_from
                n_truth += is_truth
                hits += is_truth & (vp >= pred_from)
                bad_pred += (vp - vp) != 0
                bad_truth += (vt - vt) != 0
        out_hits[n] = hits
        out_truth[n] = n_truth
        bad[n, 0] = bad_pred
        bad[n, 1] = bad_truth


# ---------------------------------------------------------------------------------------------
# Input handling
# ---------------------------------------------------------------------------------------------

def _as_stack(a, name: str) -> tuple[np.ndarray, bool]:
    """Validate one argument and return it as a C-contiguous <N, H, W> stack.

    :return: (stack, whether the input was a single (H, W) grid).
    """
    a = np.asarray(a)
    if a.dtype.kind in "uf" and not a.dtype.isnative:
        a = a.astype(a.dtype.newbyteorder("="))  # e.g. big-endian data read from a file
    if a.dtype == np.float16:
        a = a.astype(np.float32)  # exact widening
    elif a.dtype not in (np.uint8, np.float32, np.float64):
        raise ValueError(
            f"{name} has dtype {a.dtype}; expected occupancy probabilities as float32/float64, or "
            "uint8 in the store's encoding (p = q / 255). Other integer and bool arrays are "
            "ambiguous (0/1 masks or q/255?): convert them explicitly.")
    if a.ndim not in (2, 3):
        raise ValueError(f"{name} must be a (H, W) grid or an (N, H, W) stack, got ndim {a.ndim} "
                         f"(shape {a.shape})")
    single = a.ndim == 2
    if single:
        a = a[np.newaxis]
    if a.shape[1] == 0 or a.shape[2] == 0:
        raise ValueError(f"{name} has an empty grid shape {a.shape[1:]}")
    return np.ascontiguousarray(a), single


def _as_dtype(a: np.ndarray, dtype) -> np.ndarray:
    """``a`` as probabilities of a float dtype, exactly: uint8 becomes float32(q) / 255 (then
    widened), float32 is widened to float64."""
    if a.dtype == np.uint8:
        a = a.astype(np.float32) / np.float32(255)
    return a.astype(dtype, copy=False)


def _check_pair(pred, truth) -> tuple[np.ndarray, np.ndarray, bool]:
    """Validate both arguments and bring them to one dtype.

    Mixed dtypes are compared in the wider one (uint8 < float32 < float64); every conversion is
    exact, so classes are unchanged, and the kernels need compiling for three dtypes only.
    """
    p, single_p = _as_stack(pred, "pred")
    t, single_t = _as_stack(truth, "truth")
    if p.shape != t.shape or single_p != single_t:
        raise ValueError(f"pred and truth must have the same shape, got pred {np.shape(pred)} "
                         f"and truth {np.shape(truth)}")
    if p.dtype != t.dtype:
        common = np.float64 if np.float64 in (p.dtype, t.dtype) else np.float32
        p, t = _as_dtype(p, common), _as_dtype(t, common)
    return p, t, single_p


def _check_threshold(value, name: str) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def _threshold_in_dtype(threshold: float, dtype: np.dtype):
    """A threshold t for comparing values of ``dtype`` exactly as probabilities ``v >= t``.

    - float64: t itself.
    - float32: the smallest float32 >= t, so ``v >= t32`` holds exactly when ``v >= t`` does
      for every float32 v (comparing in float32 against a rounded-to-nearest t could differ).
    - uint8 q: the smallest integer q with ``float32(q) / 255 >= t`` (0..256), where the
      division is done in float32 exactly as the store reads q back.
    """
    if dtype == np.float64:
        return np.float64(threshold)
    if dtype == np.float32:
        with np.errstate(over="ignore"):  # a bound beyond float32's range rounds to +-inf
            t32 = np.float32(threshold)
        if float(t32) < threshold:
            t32 = np.nextafter(t32, np.float32(np.inf))
        return t32
    if dtype == np.uint8:
        p = np.arange(256, dtype=np.float32) / np.float32(255)
        # int16: q's comparisons stay 16 bits wide in the vectorized loops (0..256 fits)
        return np.int16(np.searchsorted(p.astype(np.float64), threshold, side="left"))
    raise AssertionError(f"unhandled dtype {dtype}")


_cached_threshold = functools.lru_cache(maxsize=256)(_threshold_in_dtype)


@functools.lru_cache(maxsize=8)
def _finite_range(dtype: np.dtype) -> tuple:
    """(low, high) in ``dtype`` outside which a value is not finite; for uint8, whose values
    always are, an empty range, which ``_classify_to_lanes`` reads as "check nothing"."""
    if dtype == np.uint8:
        return np.int16(1), np.int16(0)
    big = np.finfo(dtype).max
    return -big, big


@functools.lru_cache(maxsize=64)
def _cached_range(valid_range: tuple, dtype: np.dtype) -> tuple:
    """(low, high) in ``dtype`` such that ``low <= v <= high`` holds exactly when the
    probability of v lies in ``valid_range`` (uint8 q as the store reads it, float32(q) / 255).

    ``low`` is ``_threshold_in_dtype``'s: the smallest v at or above it; ``high`` the largest v
    at or below its bound, the mirror of that rule."""
    low, high = (_check_threshold(v, "valid_range") for v in valid_range)
    low_v = _threshold_in_dtype(low, dtype)
    if dtype == np.uint8:
        p = (np.arange(256, dtype=np.float32) / np.float32(255)).astype(np.float64)
        return low_v, np.int16(np.searchsorted(p, high, side="right") - 1)
    if dtype == np.float32:
        with np.errstate(over="ignore"):  # beyond float32's range: inf, then its largest
            hi32 = np.float32(high)
        if float(hi32) > high:
            hi32 = np.nextafter(hi32, np.float32(-np.inf))
        return low_v, hi32
    return low_v, np.float64(high)


def _lane_types(n_rows: int, n_cols: int):
    """(lane, cell, sum) dtypes for the transforms of (H, W) grids.

    A lane must hold every distance (at most H + W - 2) below its maximum value, which marks
    'no class cell yet'. The per-position sums add W values of at most the lane maximum:
    uint16 holds that for uint8 lanes (W < 256 there), uint32 for uint16 lanes.
    """
    if n_rows + n_cols <= 256:
        return np.uint8, np.uint32, np.uint16
    if n_rows + n_cols <= 65536:
        return np.uint16, np.uint64, np.uint32
    raise ValueError(f"grids of {n_rows} x {n_cols} cells are too large (H + W must be <= 65536)")


@functools.lru_cache(maxsize=64)
def _cell_codes(n_rows: int, n_cols: int) -> np.ndarray:
    """<cell dtype: 3> packed seed cells of occupied, occluded, free: lane c is 0, the other
    lanes the lane maximum."""
    lane_dtype, cell_dtype, _ = _lane_types(n_rows, n_cols)
    lanes = np.full((3, _N_LANES), np.iinfo(lane_dtype).max, dtype=lane_dtype)
    lanes[np.arange(3), np.arange(3)] = 0
    codes = lanes.view(cell_dtype).reshape(3)
    codes.flags.writeable = False
    return codes


_thread_work = threading.local()


def _work_for(n_rows: int, n_cols: int) -> tuple:
    """Scratch for single-threaded calls, kept per Python thread and grid shape: allocating it
    afresh costs page faults comparable to the whole computation."""
    cache = getattr(_thread_work, "by_shape", None)
    if cache is None:
        cache = _thread_work.by_shape = {}
    work = cache.get((n_rows, n_cols))
    if work is None:
        if len(cache) > 8:
            cache.clear()
        work = cache[(n_rows, n_cols)] = _new_work(n_rows, n_cols, *_lane_types(n_rows, n_cols))
    return work


def _raise_non_finite(bad_pred: np.ndarray, bad_truth: np.ndarray, single: bool) -> None:
    for bad, name in ((bad_pred, "pred"), (bad_truth, "truth")):
        where = np.flatnonzero(bad)
        if where.size:
            at = "" if single else f" (first at index {int(where[0])} of the stack)"
            raise ValueError(f"{name} contains NaN or infinite values{at}")


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------

def image_similarity(pred, truth, *, occupied_threshold: float = 0.85, free_threshold: float = 0.20,
                     empty_class_rule: str = "reference", per_class: bool = False,
                     parallel: bool | None = None, pred_stats: bool = False,
                     valid_range: tuple[float, float] = (0.0, 1.0)):
    """Image similarity psi (Birk & Carpin 2006) of predicted and true occupancy grids.

    ``psi(m1, m2) = sum over classes c of d(m1, m2, c) + d(m2, m1, c)``, ``d(m1, m2, c)`` the mean
    over m1's class-c cells of the Manhattan distance to the nearest class-c cell of m2. Classes:
    occupied ``p >= occupied_threshold``, free ``p < free_threshold``, occluded otherwise.
    Symmetric in its arguments; lower is better.

    :param pred: <np.float32 | np.float64 | np.uint8: H, W> or <...: N, H, W> occupancy
        probabilities; uint8 means the store's encoding, read as ``p = float32(q) / 255``.
    :param truth: same shape as ``pred`` (its dtype may differ).
    :param occupied_threshold: class occupied from this probability up.
    :param free_threshold: class free below this probability.
    :param empty_class_rule: ``"reference"``: a direction d(m1, m2, c) scores H + W when c is
        empty in m1 or absent from m2, even when both grids lack c (the public reference code);
        ``"zero_if_both_empty"``: 0 when both lack c, H + W when exactly one does.
    :param per_class: also return the per-class parts ``d(m1, m2, c) + d(m2, m1, c)``.
    :param parallel: run a stack on numba's threads; default: stacks of more than one pair do,
        single pairs don't.
    :param pred_stats: also return, from the same pass, what the evaluator checks of a
        prediction: :class:`PredStats` of ``pred`` (class counts, values outside
        ``valid_range`` or NaN). Such values of ``pred`` are then counted there, not raised.
    :param valid_range: (low, high) probabilities ``pred_stats`` counts values outside of.
    :return: a float for two (H, W) grids, <np.float64: N> for two stacks; with ``per_class``,
        ``(total, parts)`` where parts is <np.float64: 3> or <np.float64: N, 3> in the order of
        ``CLASS_NAMES`` (occupied, occluded, free) and sums to total; with ``pred_stats``, the
        :class:`PredStats` last.
    :raises ValueError: wrong ndim, shape mismatch, non-numeric or ambiguous dtype, NaN or
        infinite values (naming ``pred`` or ``truth``), or bad options.
    """
    occupied_threshold = _check_threshold(occupied_threshold, "occupied_threshold")
    free_threshold = _check_threshold(free_threshold, "free_threshold")
    if free_threshold > occupied_threshold:
        raise ValueError(f"free_threshold ({free_threshold}) must not exceed occupied_threshold "
                         f"({occupied_threshold})")
    if empty_class_rule not in _RULE_CODES:
        raise ValueError(f"empty_class_rule must be one of {EMPTY_CLASS_RULES}, got {empty_class_rule!r}")
    p1, p2, single = _check_pair(pred, truth)
    n_pairs, n_rows, n_cols = p1.shape
    cell_codes = _cell_codes(n_rows, n_cols)
    finite = _finite_range(p1.dtype)   # p1 and p2 share a dtype here
    thresholds = (_cached_threshold(occupied_threshold, p1.dtype),
                  _cached_threshold(free_threshold, p1.dtype),
                  *(_cached_range(tuple(valid_range), p1.dtype) if pred_stats else finite),
                  *finite)
    rule = _RULE_CODES[empty_class_rule]
    parts = np.empty((n_pairs, 3), np.float64)
    stats = np.zeros((n_pairs, 4), np.int64)  # of pred: occupied, occluded, free, invalid
    bad_truth = np.zeros(n_pairs, np.int64)
    if parallel is None:
        parallel = n_pairs > 1
    if parallel and n_pairs > 1:
        lane_dtype, cell_dtype, sum_dtype = _lane_types(n_rows, n_cols)
        n_chunks = min(n_pairs, 4 * numba.get_num_threads())
        _is_parts_parallel(p1, p2, thresholds, cell_codes, rule, lane_dtype, cell_dtype, sum_dtype,
                           parts, stats, bad_truth, n_chunks)
    elif n_pairs:
        _is_parts_serial(p1, p2, thresholds, cell_codes, rule, _work_for(n_rows, n_cols), parts,
                         stats, bad_truth)
    if single and not pred_stats:  # the short path: a single call is dominated by fixed costs
        if stats[0, 3] or bad_truth[0]:
            _raise_non_finite(stats[:, 3], bad_truth, single)
        occupied, occluded, free = parts[0].tolist()
        total = occupied + occluded + free
        return (total, parts[0]) if per_class else total
    if bad_truth.any() or (not pred_stats and stats[:, 3].any()):
        _raise_non_finite(np.zeros(n_pairs) if pred_stats else stats[:, 3], bad_truth, single)
    total = parts[:, 0] + parts[:, 1] + parts[:, 2]  # the same order of additions as above
    if single:
        total, parts, stats = float(total[0]), parts[0], stats[:1]
    out = (total, parts) if per_class else (total,)
    if pred_stats:
        out += (PredStats(class_counts=stats[:, :3], invalid=stats[:, 3]),)
    return out if len(out) > 1 else out[0]


def lane_transforms(grids, *, occupied_threshold: float = 0.85, free_threshold: float = 0.20,
                    valid_range: tuple[float, float] | None = None, share_repeats: bool = False,
                    parallel: bool | None = None) -> LaneTransforms:
    """The classes of grids and their distance transforms, the part of IS that depends on one
    grid only, made once for scoring a grid in many pairs.

    ``image_similarity_of_transforms(lane_transforms(a, valid_range=r), lane_transforms(b))``
    equals ``image_similarity(a, b, pred_stats=True, valid_range=r)`` bit for bit, and
    likewise with ``per_class`` and either empty-class rule: both run the same kernels.

    :param grids: <np.float32 | np.float64 | np.uint8: H, W> or <...: N, H, W>, as the
        arguments of :func:`image_similarity` (uint8 read as ``float32(q) / 255``). Each grid is
        classed in its own dtype: the thresholds compare exactly as probabilities in every
        dtype, so a grid classes as it would after ``image_similarity``'s widening.
    :param occupied_threshold: class occupied from this probability up.
    :param free_threshold: class free below this probability.
    :param valid_range: (low, high) probabilities to count values outside of (or NaN) in
        ``invalid``; None counts the values that are not finite.
    :param share_repeats: a grid bit for bit equal to the one before it shares that grid's row
        (a deterministic forecast repeats one grid over all its frames; the check costs a
        read of the grids, far less than a transform).
    :param parallel: run on numba's threads; default: more than one grid does.
    :return: :class:`LaneTransforms` of the N grids (N = 1 for one (H, W) grid).
    :raises ValueError: as ``image_similarity`` (ndim, dtype, empty grid, bad options).
    """
    occupied_threshold = _check_threshold(occupied_threshold, "occupied_threshold")
    free_threshold = _check_threshold(free_threshold, "free_threshold")
    if free_threshold > occupied_threshold:
        raise ValueError(f"free_threshold ({free_threshold}) must not exceed occupied_threshold "
                         f"({occupied_threshold})")
    stack, _ = _as_stack(grids, "grids")
    n_grids, n_rows, n_cols = stack.shape
    index = np.arange(n_grids, dtype=np.intp)
    if share_repeats and n_grids > 1:
        words = stack.reshape(n_grids, -1).view(np.uint8)
        if words.shape[1] % 8 == 0:
            words = words.view(np.uint64)   # 8 bytes a comparison
        repeat = np.empty(n_grids, np.bool_)
        _repeats_previous(words, repeat)
        if repeat.any():
            index = np.cumsum(~repeat, dtype=np.intp) - 1
            stack = stack[~repeat]
    dtype = stack.dtype
    low, high = (_finite_range(dtype) if valid_range is None
                 else _cached_range(tuple(valid_range), dtype))
    lane_dtype, cell_dtype, _ = _lane_types(n_rows, n_cols)
    n_distinct = len(stack)
    dist_t = np.empty((n_distinct, n_cols, n_rows * _N_LANES), lane_dtype)
    invalid = np.zeros(n_distinct, np.int64)
    if n_distinct:
        if parallel is None:
            parallel = n_distinct > 1
        n_chunks = min(n_distinct, 4 * numba.get_num_threads()) if parallel else 1
        _transform_stack(stack, _cached_threshold(occupied_threshold, dtype),
                         _cached_threshold(free_threshold, dtype), low, high,
                         _cell_codes(n_rows, n_cols), lane_dtype, cell_dtype, dist_t, invalid,
                         n_chunks)
    return LaneTransforms(dist_t, index, invalid, (occupied_threshold, free_threshold),
                          None if valid_range is None else tuple(float(v) for v in valid_range))


def _raise_invalid(bad: np.ndarray, transforms: LaneTransforms, name: str) -> None:
    where = np.flatnonzero(bad)
    if where.size:
        what = ("NaN or infinite values" if transforms.valid_range is None
                else f"NaN or values outside {transforms.valid_range}")
        raise ValueError(f"{name} contains {what} (first at index {int(where[0])} of the stack)")


def image_similarity_of_transforms(pred: LaneTransforms, truth: LaneTransforms, *,
                                   empty_class_rule: str = "reference", per_class: bool = False,
                                   pred_stats: bool = False, parallel: bool | None = None):
    """:func:`image_similarity` of grid n of ``pred`` against grid n of ``truth``, from their
    :func:`lane_transforms`: only the final pass over each pair's two transforms runs here.

    :param pred: :class:`LaneTransforms` of N grids; ``truth`` likewise, same N and (H, W), and
        classed with the same thresholds.
    :param empty_class_rule: as in :func:`image_similarity`.
    :param per_class: also return the per-class parts.
    :param pred_stats: also return :class:`PredStats` of ``pred``; its ``invalid`` counts what
        ``pred.invalid`` does (the ``valid_range`` given to ``lane_transforms``). Without it,
        such values of ``pred`` raise.
    :param parallel: run on numba's threads; default: more than one pair does.
    :return: as :func:`image_similarity` for two stacks: <np.float64: N>, with ``per_class``
        ``(total, parts <np.float64: N, 3>)``, with ``pred_stats`` the :class:`PredStats` last.
    :raises ValueError: mismatched transforms, a bad rule, NaN or infinite truth values (or
        outside ``truth.valid_range``), or such pred values without ``pred_stats``.
    """
    for transforms, name in ((pred, "pred"), (truth, "truth")):
        if not isinstance(transforms, LaneTransforms):
            raise ValueError(f"{name} must be LaneTransforms (from lane_transforms), got "
                             f"{type(transforms).__name__}")
    if len(pred) != len(truth) or pred.shape != truth.shape:
        raise ValueError(f"pred and truth must hold as many grids of one shape, got "
                         f"{len(pred)} of {pred.shape} and {len(truth)} of {truth.shape}")
    if pred.thresholds != truth.thresholds:
        raise ValueError(f"pred and truth were classed with other thresholds: {pred.thresholds} "
                         f"and {truth.thresholds}")
    if empty_class_rule not in _RULE_CODES:
        raise ValueError(f"empty_class_rule must be one of {EMPTY_CLASS_RULES}, "
                         f"got {empty_class_rule!r}")
    pred_bad = pred.invalid[pred.index]
    if not pred_stats:
        _raise_invalid(pred_bad, pred, "pred")
    _raise_invalid(truth.invalid[truth.index], truth, "truth")
    n_pairs = len(pred)
    parts = np.empty((n_pairs, 3), np.float64)
    counts = np.zeros((n_pairs, 3), np.int64)   # of pred: occupied, occluded, free
    if n_pairs:
        if parallel is None:
            parallel = n_pairs > 1
        n_chunks = min(n_pairs, 4 * numba.get_num_threads()) if parallel else 1
        _transform_pair_parts(pred.dist_t, pred.index, truth.dist_t, truth.index,
                              _RULE_CODES[empty_class_rule], _lane_types(*pred.shape)[2], parts,
                              counts, n_chunks)
    total = parts[:, 0] + parts[:, 1] + parts[:, 2]  # the order of image_similarity's additions
    out = (total, parts) if per_class else (total,)
    if pred_stats:
        out += (PredStats(class_counts=counts, invalid=pred_bad),)
    return out if len(out) > 1 else out[0]


def occupied_accuracy(pred, truth, *, occupied_threshold: float = 0.85, pred_threshold: float | None = None):
    """Occupied-cell accuracy: recall of the true occupied cells.

    ``|{pred >= pred_threshold} & {truth >= occupied_threshold}| / |{truth >= occupied_threshold}|``.

    :param pred: <np.float32 | np.float64 | np.uint8: H, W> or <...: N, H, W>, as in
        ``image_similarity`` (uint8 read as ``float32(q) / 255``).
    :param truth: same shape as ``pred``.
    :param occupied_threshold: truth cells are occupied from this probability up.
    :param pred_threshold: predicted cells count as occupied from this probability up; default
        ``occupied_threshold``.
    :return: a float for two (H, W) grids, <np.float64: N> for stacks; NaN where the truth has
        no occupied cell (leave those out of a mean and count them).
    :raises ValueError: as ``image_similarity``.
    """
    occupied_threshold = _check_threshold(occupied_threshold, "occupied_threshold")
    pred_threshold = occupied_threshold if pred_threshold is None else _check_threshold(
        pred_threshold, "pred_threshold")
    p, t, single = _check_pair(pred, truth)
    n_pairs = p.shape[0]
    hits = np.zeros(n_pairs, np.int64)
    n_truth = np.zeros(n_pairs, np.int64)
    bad = np.zeros((n_pairs, 2), np.int64)
    if n_pairs:
        _occupied_recall_counts(p, t, _cached_threshold(pred_threshold, p.dtype),
                                _cached_threshold(occupied_threshold, t.dtype), hits, n_truth, bad)
    if bad.any():
        _raise_non_finite(bad[:, 0], bad[:, 1], single)
    with np.errstate(invalid="ignore", divide="ignore"):
        acc = np.where(n_truth > 0, hits / np.maximum(n_truth, 1), np.nan)
    return float(acc[0]) if single else acc
