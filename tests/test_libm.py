"""ogmbench.libm: the CPU-independent transcendentals and products, against exact oracles."""
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ogmbench import libm

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
# The ufuncs are made on first use (compiled, or loaded from numba's cache): make them here, so
# that no hypothesis example pays for it against its deadline.
UFUNCS = {name: getattr(libm, name) for name in ("sin", "cos", "arctan2", "exp", "power")}


def test_ufuncs_are_made_on_first_use_with_the_float32_loop_first():
    import subprocess
    import sys

    probe = ("import ogmbench.libm as m; made = sorted(n for n in ('sin', 'cos', 'arctan2', 'exp', "
             "'power') if n in vars(m)); m.cos; print(made, 'cos' in vars(m), m.cos.__name__)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["[]", "True", "cos"]
    assert [UFUNCS[n].types for n in ("sin", "arctan2")] == [["f->f", "d->d"], ["ff->f", "dd->d"]]
    with pytest.raises(AttributeError, match="no attribute 'tan'"):
        libm.tan


def fma_exact(a: float, b: float, c: float) -> float:
    """a * b + c rounded once: exact rational arithmetic, then one rounding to float64."""
    return float(Fraction(a) * Fraction(b) + Fraction(c))


@given(arrays(np.float64, st.integers(1, 50), elements=finite))
def test_unary_functions_equal_math_elementwise(x):
    for name, ref in (("sin", math.sin), ("cos", math.cos), ("exp", lambda v: math.exp(min(v, 700)))):
        arg = np.minimum(x, 700) if name == "exp" else x
        got = getattr(libm, name)(arg)
        assert got.dtype == np.float64 and got.shape == x.shape
        assert [float(v) for v in got] == [ref(float(v)) for v in x]


@given(arrays(np.float64, st.integers(1, 50), elements=finite),
       arrays(np.float64, st.integers(1, 50), elements=finite))
def test_binary_functions_equal_math_elementwise(y, x):
    n = min(len(x), len(y))
    x, y = x[:n], y[:n]
    assert [float(v) for v in libm.arctan2(y, x)] == [math.atan2(a, b) for a, b in zip(y, x)]
    base = np.abs(x) + 0.5
    expo = np.clip(y, -30, 30)
    assert [float(v) for v in libm.power(base, expo)] == [math.pow(a, b) for a, b in zip(base, expo)]


def test_dtypes_and_shapes_follow_numpy():
    f32 = np.linspace(-3, 3, 12, dtype=np.float32).reshape(3, 4)
    assert libm.cos(f32).dtype == np.float32 and libm.cos(f32).shape == (3, 4)
    assert libm.sin(np.arange(4)).dtype == np.float64  # integers go to float64, as in numpy
    assert libm.arctan2(1.0, np.ones((2, 3))).shape == (2, 3)  # broadcasting
    np.testing.assert_allclose(libm.cos(f32), np.cos(f32), rtol=1e-6)


@settings(max_examples=60)
@given(st.integers(1, 6), st.integers(1, 5), st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_matmul_is_the_fma_chain(n, k, m, seed):
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(n, k)) * 10, rng.normal(size=(k, m)) * 10
    want = np.empty((n, m))
    for i in range(n):
        for j in range(m):
            acc = a[i, 0] * b[0, j]
            for p in range(1, k):
                acc = fma_exact(a[i, p], b[p, j], acc)
            want[i, j] = acc
    got = libm.matmul(a, b)
    assert np.array_equal(got, want)
    np.testing.assert_allclose(got, a @ b, rtol=1e-12, atol=1e-12)


def test_matmul_vector_shapes_and_errors():
    rng = np.random.default_rng(0)
    m, v = rng.normal(size=(4, 3)), rng.normal(size=3)
    assert libm.matmul(m, v).shape == (4,)
    assert libm.matmul(v, m.T).shape == (4,)
    assert np.ndim(libm.matmul(v, v)) == 0
    np.testing.assert_allclose(libm.matmul(m, v), m @ v, rtol=1e-12)
    with pytest.raises(ValueError, match="do not fit"):
        libm.matmul(m, m)
    with pytest.raises(ValueError, match="1-D and 2-D"):
        libm.matmul(np.ones((2, 2, 2)), np.ones((2, 2)))


@given(arrays(np.float64, st.integers(1, 40), elements=st.floats(-1e3, 1e3)), st.integers(1, 9))
def test_convolve_valid_sums_in_kernel_order(a, m):
    m = min(m, len(a))
    v = np.linspace(0.3, 1.7, m)
    got = libm.convolve_valid(a, v)
    want = []
    for i in range(len(a) - m + 1):
        acc = a[i + m - 1] * v[0]
        for j in range(1, m):
            acc = acc + a[i + m - 1 - j] * v[j]
        want.append(acc)
    assert [float(x) for x in got] == want
    np.testing.assert_allclose(got, np.convolve(a, v, "valid"), rtol=1e-9, atol=1e-9)


def test_norm_is_the_pairwise_sum_of_squares():
    v = np.random.default_rng(3).normal(size=(5, 3))
    np.testing.assert_allclose(libm.norm(v, axis=1), np.linalg.norm(v, axis=1), rtol=1e-15)
    assert libm.norm([3.0, 4.0]) == 5.0
