"""Tests of ogmbench.evaluation.metrics: IS against an independent scipy oracle, Acc against numpy.

The oracle classes cells with plain numpy comparisons in float64 and measures distances with
``scipy.ndimage.distance_transform_cdt(~mask, metric="taxicab")``, applying the empty-class
rules literally, so it shares no code with the numba kernels.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp
from scipy.ndimage import distance_transform_cdt

from ogmbench.evaluation.metrics import (CLASS_NAMES, image_similarity,
                                        image_similarity_of_transforms, lane_transforms,
                                        occupied_accuracy)

OCC, FREE = 0.85, 0.20
RULES = ("reference", "zero_if_both_empty")


# ---------------------------------------------------------------------------------------------
# Oracle and grid makers
# ---------------------------------------------------------------------------------------------

def as_probability(a: np.ndarray) -> np.ndarray:
    """Float64 probabilities of a grid as the metric's contract reads them."""
    if a.dtype == np.uint8:
        return (a.astype(np.float32) / np.float32(255)).astype(np.float64)
    return a.astype(np.float64)


def oracle_parts(m1, m2, occ=OCC, free=FREE, rule="reference") -> np.ndarray:
    """<np.float64: 3> per-class IS parts (occupied, occluded, free) of two (H, W) grids."""
    p1, p2 = as_probability(np.asarray(m1)), as_probability(np.asarray(m2))
    far = p1.shape[0] + p1.shape[1]

    def class_masks(p):
        return (p >= occ, (p >= free) & (p < occ), p < free)

    parts = []
    for a, b in zip(class_masks(p1), class_masks(p2)):
        part = 0.0
        for cells_from, cells_to in ((a, b), (b, a)):
            if not cells_from.any() or not cells_to.any():
                both_empty = not cells_from.any() and not cells_to.any()
                part += 0.0 if (rule == "zero_if_both_empty" and both_empty) else far
            else:
                dist = distance_transform_cdt(~cells_to, metric="taxicab")
                part += dist[cells_from].sum() / cells_from.sum()
        parts.append(part)
    return np.array(parts)


def make_grid(rng: np.random.Generator, shape, kind: str) -> np.ndarray:
    """A float64 probability grid of a given character."""
    h, w = shape
    if kind == "uniform":  # any mix of the three classes, skewed at random
        return rng.random(shape) ** rng.uniform(0.2, 5.0)
    if kind == "ogm":  # unknown background, a free region, a few occupied blobs
        p = np.full(shape, 0.5)
        rows, cols = np.mgrid[:h, :w]
        radius = rng.uniform(0.2, 0.6) * max(h, w)
        p[(rows - h / 2) ** 2 + (cols - w / 2) ** 2 < radius ** 2] = rng.uniform(0.0, 0.19)
        for _ in range(rng.integers(0, 8)):
            r0, c0 = rng.integers(0, h), rng.integers(0, w)
            p[r0:r0 + rng.integers(1, 10), c0:c0 + rng.integers(1, 10)] = rng.uniform(0.85, 1.0)
        return np.clip(p + rng.normal(0, 0.03, shape), 0, 1)
    if kind == "sparse_occupied":  # free/unknown with a handful of occupied cells
        p = np.where(rng.random(shape) < 0.7, 0.05, 0.5)
        n = rng.integers(1, 4)
        p[rng.integers(0, h, n), rng.integers(0, w, n)] = 0.95
        return p
    if kind == "no_occupied":  # an empty class
        return rng.uniform(0.0, 0.84, shape)
    if kind == "two_values":  # only free and occupied, no occluded
        return np.where(rng.random(shape) < rng.uniform(0.05, 0.95), 0.0, 1.0)
    if kind == "all_unknown":
        return np.full(shape, 0.5)
    raise ValueError(kind)


KINDS = ("uniform", "ogm", "sparse_occupied", "no_occupied", "two_values", "all_unknown")


def random_pairs(seed: int, n: int, shapes):
    rng = np.random.default_rng(seed)
    for k in range(n):
        shape = shapes[k % len(shapes)]
        yield (make_grid(rng, shape, KINDS[rng.integers(len(KINDS))]),
               make_grid(rng, shape, KINDS[rng.integers(len(KINDS))]))


SHAPES = [(128, 128), (1, 1), (1, 9), (7, 1), (5, 13), (31, 17), (64, 48)]


# ---------------------------------------------------------------------------------------------
# IS against the oracle
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("rule", RULES)
def test_single_pairs_match_oracle(rule):
    for m1, m2 in random_pairs(seed=1, n=210, shapes=SHAPES):
        total, parts = image_similarity(m1, m2, empty_class_rule=rule, per_class=True)
        expected = oracle_parts(m1, m2, rule=rule)
        assert isinstance(total, float)
        np.testing.assert_allclose(parts, expected, rtol=0, atol=1e-9)
        assert abs(total - expected.sum()) <= 1e-9


@pytest.mark.parametrize("rule", RULES)
def test_batched_equals_per_pair_and_oracle(rule):
    rng = np.random.default_rng(2)
    n = 40
    truth = np.stack([make_grid(rng, (128, 128), KINDS[k % len(KINDS)]) for k in range(n)])
    pred = np.stack([make_grid(rng, (128, 128), KINDS[(3 * k + 1) % len(KINDS)]) for k in range(n)])
    pred[0] = truth[0]  # a grid against itself inside a stack
    per_pair = np.array([image_similarity(pred[k], truth[k], empty_class_rule=rule) for k in range(n)])
    for parallel in (False, True, None):
        batched = image_similarity(pred, truth, empty_class_rule=rule, parallel=parallel)
        assert batched.dtype == np.float64 and batched.shape == (n,)
        np.testing.assert_array_equal(batched, per_pair)
    expected = np.array([oracle_parts(pred[k], truth[k], rule=rule).sum() for k in range(n)])
    np.testing.assert_allclose(per_pair, expected, rtol=0, atol=1e-9)
    total, parts = image_similarity(pred, truth, empty_class_rule=rule, per_class=True)
    assert parts.shape == (n, 3)
    np.testing.assert_allclose(parts.sum(axis=1), total, rtol=0, atol=1e-9)


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.uint8])
def test_input_dtypes_match_oracle(dtype):
    rng = np.random.default_rng(3)
    for k in range(30):
        shape = SHAPES[k % len(SHAPES)]
        m1, m2 = make_grid(rng, shape, KINDS[k % len(KINDS)]), make_grid(rng, shape, "uniform")
        if dtype == np.uint8:
            m1, m2 = np.round(255 * m1).astype(np.uint8), np.round(255 * m2).astype(np.uint8)
        else:
            m1, m2 = m1.astype(dtype), m2.astype(dtype)
        assert abs(image_similarity(m1, m2) - oracle_parts(m1, m2).sum()) <= 1e-9


def test_mixed_dtypes_and_uint8_equals_its_float32_read_back():
    rng = np.random.default_rng(4)
    q = np.stack([np.round(255 * make_grid(rng, (128, 128), "ogm")).astype(np.uint8) for _ in range(6)])
    p = q.astype(np.float32) / 255  # how the store reads q back
    other = np.stack([make_grid(rng, (128, 128), "uniform") for _ in range(6)])
    np.testing.assert_array_equal(image_similarity(q, other), image_similarity(p, other))
    np.testing.assert_array_equal(image_similarity(other, q), image_similarity(other, p))
    # every q value sits on the documented side of the thresholds
    q_all = np.arange(256, dtype=np.uint8).reshape(16, 16)
    np.testing.assert_allclose(image_similarity(q_all, q_all[::-1]),
                               oracle_parts(q_all, q_all[::-1]).sum(), rtol=0, atol=1e-9)


def test_thresholds_are_exact_at_the_boundary():
    occ32 = np.float32(OCC)  # float32(0.85) is just above 0.85: occupied
    below = np.nextafter(occ32, np.float32(0))  # just below 0.85: not occupied
    m1 = np.array([[occ32, 0.0]], dtype=np.float32)
    m2 = np.array([[below, 0.0]], dtype=np.float32)
    assert image_similarity(m1, m2, per_class=True)[1][0] == 2 * (1 + 2)  # occupied absent in m2
    # a threshold between two float32 values
    t = (float(np.float32(0.5)) + float(np.nextafter(np.float32(0.5), np.float32(1)))) / 2
    m = np.array([[0.5, np.nextafter(np.float32(0.5), np.float32(1)), 0.9]], dtype=np.float32)
    got = image_similarity(m, m[:, ::-1], occupied_threshold=t, per_class=True)[1]
    np.testing.assert_allclose(got, oracle_parts(m, m[:, ::-1], occ=t), rtol=0, atol=1e-12)


def test_large_grids_use_the_wide_lanes():
    # H + W > 256 switches to uint16 lanes; distances beyond 255 must still be exact
    rng = np.random.default_rng(5)
    for shape in [(300, 40), (129, 128)]:
        m1, m2 = make_grid(rng, shape, "ogm"), make_grid(rng, shape, "uniform")
        m1[m1 >= OCC] = 0.5
        m2[m2 >= OCC] = 0.5
        m1[0, 0] = m2[-1, -1] = 1.0  # one occupied cell each, at opposite corners
        total, parts = image_similarity(m1, m2, per_class=True)
        assert parts[0] == 2 * (shape[0] - 1 + shape[1] - 1)
        assert abs(total - oracle_parts(m1, m2).sum()) <= 1e-9


def test_grid_against_itself_and_all_unknown():
    rng = np.random.default_rng(6)
    m = make_grid(rng, (128, 128), "uniform")
    assert (m >= OCC).any() and ((m >= FREE) & (m < OCC)).any() and (m < FREE).any()
    assert image_similarity(m, m) == 0.0
    unknown = make_grid(rng, (128, 128), "all_unknown")
    # two classes missing from both: each scores 2 (H + W) under the reference rule, 0 otherwise
    assert image_similarity(unknown, unknown) == 2 * 2 * 256
    assert image_similarity(unknown, unknown, empty_class_rule="zero_if_both_empty") == 0.0


def test_hand_computed_4x4():
    m1 = np.array([[1.0, 0.0, 0.0, 0.0],
                   [0.0, 0.0, 0.0, 0.0],
                   [0.0, 0.0, 0.5, 0.0],
                   [0.0, 0.0, 0.0, 0.0]])
    m2 = np.array([[0.0, 0.0, 0.0, 0.0],
                   [0.0, 0.0, 0.0, 0.0],
                   [0.0, 0.0, 0.0, 0.0],
                   [0.0, 0.0, 0.5, 1.0]])
    # occupied: the only cells are (0,0) and (3,3), |3| + |3| = 6 each way      -> 6 + 6 = 12
    # occluded: (2,2) and (3,2), 1 apart each way                                -> 1 + 1 = 2
    # free: 14 cells each. m1's free cells (3,2), (3,3) are not free in m2; both have a free
    #   neighbour one step up, so d(m1, m2, free) = (1 + 1) / 14. Likewise m2's (0,0), (2,2)
    #   have free neighbours in m1: d(m2, m1, free) = 2 / 14                     -> 4 / 14
    total, parts = image_similarity(m1, m2, per_class=True)
    np.testing.assert_allclose(parts, [12.0, 2.0, 4 / 14], rtol=0, atol=1e-12)
    assert total == pytest.approx(14 + 2 / 7, abs=1e-12)
    assert CLASS_NAMES == ("occupied", "occluded", "free")


def test_hand_computed_empty_classes():
    m1 = np.zeros((4, 4))  # all free
    m2 = np.zeros((4, 4))
    m2[1, 1] = 1.0  # one occupied cell
    # occupied: m1 has none, so both directions score H + W = 8              -> 16
    # occluded: neither grid has one: reference 8 + 8 = 16, other rule 0
    # free: m1's 16 free cells; (1,1) is 1 from m2's free cells: 1 / 16; m2's 15 free cells
    #   are all free in m1: 0                                                  -> 1 / 16
    assert image_similarity(m1, m2) == 16 + 16 + 1 / 16
    assert image_similarity(m1, m2, empty_class_rule="zero_if_both_empty") == 16 + 0 + 1 / 16


def test_float16_and_non_native_byte_order():
    rng = np.random.default_rng(10)
    m1, m2 = make_grid(rng, (20, 30), "ogm").astype(np.float32), make_grid(rng, (20, 30), "uniform")
    m2 = m2.astype(np.float32)
    expected = image_similarity(m1, m2)
    assert image_similarity(m1.astype(">f4"), m2.astype(">f4")) == expected
    half1, half2 = m1.astype(np.float16), m2.astype(np.float16)
    assert abs(image_similarity(half1, half2) - oracle_parts(half1, half2).sum()) <= 1e-9


def test_empty_stack_and_noncontiguous_input():
    empty = np.zeros((0, 8, 8), np.float32)
    assert image_similarity(empty, empty).shape == (0,)
    rng = np.random.default_rng(7)
    big = rng.random((4, 2, 40, 30))
    pred, truth = big[:, 0, ::2, :], big[:, 1, ::2, :]  # strided views
    expected = [oracle_parts(pred[k], truth[k]).sum() for k in range(4)]
    np.testing.assert_allclose(image_similarity(pred, truth), expected, rtol=0, atol=1e-9)


def test_kernel_transform_equals_scipy():
    # the docstring claim of _pair_parts: after the sweeps, lane c is the taxicab transform
    from ogmbench.evaluation import metrics

    rng = np.random.default_rng(9)
    for shape in [(128, 128), (37, 53), (300, 20)]:
        p = make_grid(rng, shape, "ogm")
        p[0, 0], p[-1, -1] = 0.0, 1.0  # occupied and free present; occluded from the ogm
        work = metrics._new_work(*shape, *metrics._lane_types(*shape))
        parts = np.empty(3)
        thresholds = (np.float64(OCC), np.float64(FREE), *[np.float64(v) for v in (0, 1, 0, 1)])
        stats = np.empty(4, np.int64)
        metrics._pair_parts(p, p, thresholds, metrics._cell_codes(*shape), 0, work, parts, stats)
        dist_t = work[4].reshape(shape[1], shape[0], 4)
        for c, mask in enumerate((p >= OCC, (p >= FREE) & (p < OCC), p < FREE)):
            np.testing.assert_array_equal(dist_t[:, :, c].T, distance_transform_cdt(~mask, metric="taxicab"))
        assert (dist_t[:, :, 3] == np.iinfo(dist_t.dtype).max).all()  # padding lane untouched


# ---------------------------------------------------------------------------------------------
# Acc
# ---------------------------------------------------------------------------------------------

def test_occupied_accuracy_matches_numpy():
    rng = np.random.default_rng(8)
    pred = rng.random((50, 32, 24))
    truth = rng.random((50, 32, 24)) ** 0.3
    truth[3] = 0.1  # no occupied truth cell
    for pred_threshold in (None, 0.6):
        pt = OCC if pred_threshold is None else pred_threshold
        got = occupied_accuracy(pred, truth, pred_threshold=pred_threshold)
        hits = ((pred >= pt) & (truth >= OCC)).sum(axis=(1, 2))
        n_truth = (truth >= OCC).sum(axis=(1, 2))
        assert np.isnan(got[3]) and np.isnan(got).sum() == 1
        ok = n_truth > 0
        np.testing.assert_allclose(got[ok], hits[ok] / n_truth[ok], rtol=0, atol=1e-15)
        single = occupied_accuracy(pred[0], truth[0], pred_threshold=pred_threshold)
        assert isinstance(single, float) and single == got[0]
    assert np.isnan(occupied_accuracy(pred[3], truth[3]))
    q = np.round(255 * truth).astype(np.uint8)
    np.testing.assert_array_equal(occupied_accuracy(pred, q),
                                  occupied_accuracy(pred, q.astype(np.float32) / 255))
    assert occupied_accuracy(np.ones((2, 2)), np.ones((2, 2))) == 1.0
    assert occupied_accuracy(np.zeros((2, 2)), np.ones((2, 2))) == 0.0


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------

GOOD = np.full((4, 4), 0.5)


@pytest.mark.parametrize("metric", [image_similarity, occupied_accuracy])
@pytest.mark.parametrize("bad, message", [
    (np.zeros(4), "ndim"),
    (np.zeros((1, 1, 4, 4)), "ndim"),
    (np.zeros((4, 5)), "shape"),
    (np.zeros((1, 4, 4)), "shape"),
    (np.array([["a"] * 4] * 4), "dtype"),
    (np.full((4, 4), None, dtype=object), "dtype"),
    (np.zeros((4, 4), np.complex128), "dtype"),
    (np.zeros((4, 4), np.int64), "dtype"),
    (np.zeros((4, 4), bool), "dtype"),
    (np.where(np.eye(4) > 0, np.nan, 0.5), "nan"),
    (np.where(np.eye(4) > 0, np.inf, 0.5).astype(np.float32), "nan"),
    (np.zeros((0, 4)), "empty"),
])
@pytest.mark.parametrize("argument", ["pred", "truth"])
def test_bad_input_names_the_argument(metric, bad, message, argument):
    args = {"pred": GOOD, "truth": GOOD, argument: bad}
    with pytest.raises(ValueError, match=rf"\b{argument}\b") as info:
        metric(args["pred"], args["truth"])
    if message not in ("ndim", "shape"):
        other = "truth" if argument == "pred" else "pred"
        assert not str(info.value).startswith(other)


def test_nan_in_a_stack_names_argument_and_index():
    stack = np.full((5, 8, 8), 0.5)
    bad = stack.copy()
    bad[3, 2, 2] = np.nan
    with pytest.raises(ValueError, match=r"truth.*index 3"):
        image_similarity(stack, bad)
    with pytest.raises(ValueError, match=r"pred.*index 3"):
        image_similarity(bad, stack, parallel=False)


def test_bad_options():
    with pytest.raises(ValueError, match="empty_class_rule"):
        image_similarity(GOOD, GOOD, empty_class_rule="both")
    with pytest.raises(ValueError, match="free_threshold"):
        image_similarity(GOOD, GOOD, free_threshold=0.9)
    with pytest.raises(ValueError, match="occupied_threshold"):
        image_similarity(GOOD, GOOD, occupied_threshold=float("nan"))
    with pytest.raises(ValueError, match="pred_threshold"):
        occupied_accuracy(GOOD, GOOD, pred_threshold="high")


# ---------------------------------------------------------------------------------------------
# Properties
# ---------------------------------------------------------------------------------------------

CELL_VALUES = [0.0, 0.1, 0.19999, 0.2, 0.5, 0.84999, 0.85, 0.9, 1.0]


@st.composite
def grid_pairs(draw):
    h = draw(st.integers(1, 12))
    w = draw(st.integers(1, 12))
    cells = hnp.arrays(np.float64, (h, w), elements=st.sampled_from(CELL_VALUES))
    return draw(cells), draw(cells)


@settings(max_examples=150, deadline=None)
@given(grid_pairs(), st.sampled_from(RULES))
def test_symmetric_non_negative_and_matches_oracle(pair, rule):
    a, b = pair
    ab = image_similarity(a, b, empty_class_rule=rule)
    ba = image_similarity(b, a, empty_class_rule=rule)
    assert ab == ba
    assert ab >= 0.0
    assert abs(ab - oracle_parts(a, b, rule=rule).sum()) <= 1e-9


@settings(max_examples=100, deadline=None)
@given(grid_pairs())
def test_self_similarity(pair):
    a, _ = pair
    h, w = a.shape
    classes_present = sum(mask.any() for mask in (a >= OCC, (a >= FREE) & (a < OCC), a < FREE))
    n_empty = 3 - classes_present
    assert image_similarity(a, a) == n_empty * 2 * (h + w)
    assert image_similarity(a, a, empty_class_rule="zero_if_both_empty") == 0.0


def test_pred_stats_count_classes_and_values_outside_the_range_in_the_is_pass():
    rng = np.random.default_rng(4)
    pred = rng.choice(np.float32([-0.5, 0.1, 0.5, 0.9, 1.5]), size=(3, 16, 16))
    truth = np.stack([make_grid(rng, (16, 16), "ogm") for _ in range(3)]).astype(np.float32)
    total, stats = image_similarity(pred, truth, pred_stats=True)
    np.testing.assert_array_equal(total, image_similarity(pred, truth))   # same IS
    for n in range(3):
        p = pred[n]
        assert stats.class_counts[n].tolist() == [(p >= OCC).sum(), ((p >= FREE) & (p < OCC)).sum(),
                                                  (p < FREE).sum()]
        assert stats.invalid[n] == ((p < 0) | (p > 1)).sum()
    # the range is exact in the store's uint8 encoding too: q / 255 >= 0.5 from q = 128
    q = np.arange(256, dtype=np.uint8).reshape(16, 16)
    _, stats = image_similarity(q, q, pred_stats=True, valid_range=(0.5, 1.0))
    assert stats.invalid[0] == 128
    nan = pred.copy()
    nan[1, 2, 3] = np.nan
    _, stats = image_similarity(nan, truth, pred_stats=True)       # counted, not raised
    assert stats.invalid[1] == ((nan[1] < 0) | (nan[1] > 1) | np.isnan(nan[1])).sum()
    assert stats.invalid[0] == ((pred[0] < 0) | (pred[0] > 1)).sum()


# ---------------------------------------------------------------------------------------------
# Precomputed transforms: lane_transforms + image_similarity_of_transforms
# ---------------------------------------------------------------------------------------------

# pred may hold values outside [0, 1] and NaN (counted by pred_stats); truth must be finite
PRED_VALUES = CELL_VALUES + [-0.5, 1.5, np.nan]
THRESHOLDS = [(OCC, FREE), (0.5, 0.5), (0.9, 0.1)]


@st.composite
def transform_stacks(draw):
    """(pred, truth, repeats): stacks of N grids of one shape, each in a dtype of its own, and
    pred with runs of repeated grids (what ``share_repeats`` shares)."""
    n = draw(st.integers(1, 6))
    h = draw(st.integers(1, 10))
    w = draw(st.integers(1, 10))

    def stack(values, dtype):
        if dtype == np.uint8:
            return draw(hnp.arrays(np.uint8, (n, h, w)))
        cells = hnp.arrays(np.float64, (n, h, w), elements=st.sampled_from(values))
        return draw(cells).astype(dtype)

    dtypes = st.sampled_from([np.float64, np.float32, np.uint8])
    pred = stack(PRED_VALUES, draw(dtypes))
    truth = stack(CELL_VALUES, draw(dtypes))
    for i in range(1, n):   # some grids repeat the one before them
        if draw(st.booleans()):
            pred[i] = pred[i - 1]
    return pred, truth


def assert_same_scores(got, want):
    """Bit-identical totals, parts and PredStats of two ``(total, parts, stats)``."""
    (total, parts, stats), (want_total, want_parts, want_stats) = got, want
    np.testing.assert_array_equal(total, want_total, strict=True)
    np.testing.assert_array_equal(parts, want_parts, strict=True)
    np.testing.assert_array_equal(stats.class_counts, want_stats.class_counts)
    np.testing.assert_array_equal(stats.invalid, want_stats.invalid)


@settings(max_examples=150, deadline=None)
@given(transform_stacks(), st.sampled_from(RULES), st.sampled_from(THRESHOLDS), st.booleans())
def test_scores_from_transforms_equal_image_similarity_bit_for_bit(stacks, rule, thresholds, share):
    pred, truth = stacks
    occ, free = thresholds
    opts = dict(occupied_threshold=occ, free_threshold=free)
    valid_range = (0.0, 1.0)
    want = image_similarity(pred, truth, per_class=True, pred_stats=True, valid_range=valid_range,
                            empty_class_rule=rule, **opts)
    pred_t = lane_transforms(pred, valid_range=valid_range, share_repeats=share, **opts)
    truth_t = lane_transforms(truth, **opts)
    got = image_similarity_of_transforms(pred_t, truth_t, per_class=True, pred_stats=True,
                                         empty_class_rule=rule)
    assert_same_scores(got, want)
    if share:   # one row per run of bit-equal grids
        runs = 1 + sum(pred[i].tobytes() != pred[i - 1].tobytes() for i in range(1, len(pred)))
        assert len(pred_t.dist_t) == runs
    np.testing.assert_array_equal(     # the plain total, without per_class and pred_stats
        image_similarity_of_transforms(lane_transforms(truth, **opts), truth_t,
                                       empty_class_rule=rule),
        image_similarity(truth, truth, empty_class_rule=rule, **opts), strict=True)


def test_transforms_rows_serve_many_pairs_as_the_evaluator_uses_them():
    """Truth frames reused by overlapping windows (an index into distinct rows) and a forecast
    that repeats one grid score exactly as the expanded stacks do, on both lane widths."""
    from ogmbench.evaluation.metrics import LaneTransforms

    rng = np.random.default_rng(21)
    for shape in [(32, 24), (200, 70)]:   # uint8 lanes; H + W > 256: uint16 lanes
        frames = np.stack([make_grid(rng, shape, "ogm") for _ in range(6)]).astype(np.float32)
        index = np.array([0, 1, 2, 1, 2, 3, 2, 3, 4, 5, 5, 0], dtype=np.intp)
        rows = lane_transforms(frames)
        truth_t = LaneTransforms(rows.dist_t, index, rows.invalid, rows.thresholds)
        pred = np.repeat(frames[[3, 0]], 6, axis=0)        # two "windows", one grid each
        pred_t = lane_transforms(pred, valid_range=(0, 1), share_repeats=True)
        assert pred_t.index.tolist() == [0] * 6 + [1] * 6 and len(pred_t.dist_t) == 2
        for rule in RULES:
            want = image_similarity(pred, frames[index], per_class=True, pred_stats=True,
                                    empty_class_rule=rule)
            assert_same_scores(image_similarity_of_transforms(
                pred_t, truth_t, per_class=True, pred_stats=True, empty_class_rule=rule), want)
            np.testing.assert_allclose(want[0], [oracle_parts(p, t, rule=rule).sum()
                                                 for p, t in zip(pred, frames[index])],
                                       rtol=0, atol=1e-9)
        # a row is the kernel's transform: lane c is the taxicab transform of class c
        dist = rows.dist_t[0].reshape(shape[1], shape[0], 4)
        p = frames[0]
        for c, mask in enumerate((p >= OCC, (p >= FREE) & (p < OCC), p < FREE)):
            if mask.any():
                np.testing.assert_array_equal(dist[:, :, c].T,
                                              distance_transform_cdt(~mask, metric="taxicab"))


def test_transforms_refuse_bad_input_as_image_similarity_does():
    from ogmbench.evaluation.metrics import LaneTransforms

    good = lane_transforms(np.full((3, 4, 4), 0.5))
    nan = np.full((3, 4, 4), 0.5)
    nan[2, 1, 1] = np.nan
    with pytest.raises(ValueError, match=r"truth contains NaN or infinite values.*index 2"):
        image_similarity_of_transforms(good, lane_transforms(nan))
    with pytest.raises(ValueError, match=r"pred contains NaN.*index 2"):
        image_similarity_of_transforms(lane_transforms(nan), good)
    _, stats = image_similarity_of_transforms(lane_transforms(nan), good, pred_stats=True)
    assert stats.invalid.tolist() == [0, 0, 1]                    # counted, not raised
    with pytest.raises(ValueError, match="thresholds"):
        image_similarity_of_transforms(lane_transforms(np.full((3, 4, 4), 0.5), free_threshold=0.3),
                                       good)
    with pytest.raises(ValueError, match="as many grids"):
        image_similarity_of_transforms(lane_transforms(np.full((2, 4, 4), 0.5)), good)
    with pytest.raises(ValueError, match="LaneTransforms"):
        image_similarity_of_transforms(np.full((3, 4, 4), 0.5), good)
    with pytest.raises(ValueError, match="empty_class_rule"):
        image_similarity_of_transforms(good, good, empty_class_rule="both")
    with pytest.raises(ValueError, match="index must lie"):
        LaneTransforms(good.dist_t, np.array([0, 3], np.intp), good.invalid, good.thresholds)
    with pytest.raises(ValueError, match="lane dtype"):
        LaneTransforms(good.dist_t.astype(np.uint16), good.index, good.invalid, good.thresholds)
    with pytest.raises(ValueError, match="dtype"):
        lane_transforms(np.zeros((4, 4), np.int64))
    with pytest.raises(ValueError, match="free_threshold"):
        lane_transforms(GOOD, free_threshold=0.9)


@pytest.mark.parametrize("threshold", [0.85, 0.7, 0.3])
def test_the_plain_reference_agrees_with_the_kernel_on_float32_grids_at_any_threshold(threshold):
    """``ogmbench bench kernels`` checks the kernel against ``reference_image_similarity``; on
    float32 grids holding float32(t) itself the reference must not move the class boundary
    (NumPy would compare with t rounded to float32: 0.7 becomes 0.69999999)."""
    from ogmbench.bench.metrics_bench import reference_image_similarity

    rng = np.random.default_rng(0)
    values = np.array([0.1, 0.5, threshold, 0.95], np.float32)
    a, b = rng.choice(values, (32, 32)), rng.choice(values, (32, 32))
    want = reference_image_similarity(a.astype(np.float64), b.astype(np.float64),
                                      occupied_threshold=threshold)
    assert reference_image_similarity(a, b, occupied_threshold=threshold) == pytest.approx(want)
    assert image_similarity(a, b, occupied_threshold=threshold) == pytest.approx(want)
