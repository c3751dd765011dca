"""Transcendental functions that give the same bits on every x86-64 CPU.

numpy dispatches some float64 ufuncs by instruction set: on a CPU with AVX-512 (AVX512_SKX),
numpy 1.26 runs ``sin``, ``cos``, ``arctan2``, ``power`` and others through Intel's SVML vector
kernels and ``exp``/``log`` through its own AVX-512F code; on an AVX2-only CPU (AMD EPYC, older
Intel) it calls the C library's scalar functions. The two differ in the last bit, and a
simulator whose traffic decisions (yield, sidestep) branch on those values then drives another
scene. ``scripts/cpu_dispatch_probe.py`` finds such places by nudging each ufunc by one ulp.

These are numpy ufuncs compiled by numba whose loops call glibc's libm one element at a time, the
same code on every x86-64 CPU with FMA (every one since 2013). Use them wherever a value goes into
data that must be reproducible (the simulator, build-grids, the metrics); numba kernels that call
``math.sin`` and friends already do the same.

``matmul``, ``norm`` and ``convolve_valid`` do the same for the products numpy hands to BLAS
(``@``, ``np.linalg.norm`` of a vector, ``np.convolve``, whose inner products are BLAS ``ddot``): OpenBLAS picks its
kernels by CPU (Haswell's on AVX2, SkylakeX's on AVX-512, others on older CPUs), and they round
differently.

The ufuncs take and return <np.float64: ...> or <np.float32: ...> of any shape (scalars and broadcasting as for numpy's
ufuncs), and equals ``math.<name>`` element by element.
"""
from __future__ import annotations

import os

# numba vectorises libm calls through Intel's SVML when the icc_rt package is installed; SVML's
# results differ by CPU like numpy's, so it is turned off for any numba loaded after ogmbench.
os.environ.setdefault("NUMBA_DISABLE_INTEL_SVML", "1")

import math  # noqa: E402

import llvmlite.ir as llvm_ir  # noqa: E402
import numba  # noqa: E402
import numpy as np  # noqa: E402
from numba.core import types as nb_types  # noqa: E402
from numba.core.extending import intrinsic  # noqa: E402

if numba.config.USING_SVML:  # numba was imported before ogmbench, with SVML
    import warnings

    warnings.warn("numba uses Intel SVML: ogmbench's simulator and grids may differ in the last bit "
                  "between CPUs; set NUMBA_DISABLE_INTEL_SVML=1", RuntimeWarning, stacklevel=2)

# float32 first: numpy takes the first loop its inputs cast to safely (float32 calls sinf, ...)
_F1 = ["float32(float32)", "float64(float64)"]
_F2 = ["float32(float32, float32)", "float64(float64, float64)"]


def _sin(x):
    return math.sin(x)


def _cos(x):
    return math.cos(x)


def _arctan2(y, x):
    return math.atan2(y, x)


def _exp(x):
    return math.exp(x)


def _power(x, y):
    return math.pow(x, y)


# The ufuncs ``sin``, ``cos``, ``arctan2``, ``exp`` and ``power`` are made on first use
# (module ``__getattr__``): loading a vectorized ufunc's two loops from numba's cache costs tens
# of milliseconds, paid at import by every process before, though a build worker uses arctan2 only.
_UFUNCS = {"sin": (_sin, _F1), "cos": (_cos, _F1), "arctan2": (_arctan2, _F2),
           "exp": (_exp, _F1), "power": (_power, _F2)}


def __getattr__(name: str):
    if name in _UFUNCS:
        function, signatures = _UFUNCS[name]
        function.__name__ = function.__qualname__ = name   # the ufunc's name in messages
        ufunc = numba.vectorize(signatures, cache=True)(function)
        globals()[name] = ufunc   # later lookups find it without coming here
        return ufunc
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *_UFUNCS})


@intrinsic
def fused_multiply_add(typingctx, a, b, c):
    """a * b + c rounded once (IEEE fma, LLVM's ``llvm.fma.f64``) for float64 a, b, c: the FMA
    instruction where the CPU has one, a correctly rounded software fma elsewhere (same bits)."""
    sig = nb_types.float64(nb_types.float64, nb_types.float64, nb_types.float64)

    def codegen(context, builder, signature, args):
        f64 = llvm_ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [f64], llvm_ir.FunctionType(f64, [f64, f64, f64]))
        return builder.call(fn, args)

    return sig, codegen


@numba.njit(cache=True)
def _matmul(a, b, out):  # pragma: no cover - numba
    n, k = a.shape
    m = b.shape[1]
    for i in range(n):
        for j in range(m):
            acc = a[i, 0] * b[0, j]
            for p in range(1, k):
                acc = fused_multiply_add(a[i, p], b[p, j], acc)
            out[i, j] = acc


def matmul(a, b) -> np.ndarray:
    """``a @ b`` for 1-D and 2-D arrays, without BLAS: each element is the fma chain
    ``fma(a[i, k-1], b[k-1, j], ... fma(a[i, 1], b[1, j], a[i, 0] * b[0, j]))`` (the order of
    OpenBLAS's FMA kernels for a short inner dimension).

    :param a: <np.float: n, k> or <np.float: k>. :param b: <np.float: k, m> or <np.float: k>.
    :return: <np.float64: n, m> (or <n>, <m>, a scalar, as for ``@``).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim not in (1, 2) or b.ndim not in (1, 2):
        raise ValueError(f"matmul takes 1-D and 2-D arrays, got {a.shape} and {b.shape}")
    a2 = a[None, :] if a.ndim == 1 else a
    b2 = b[:, None] if b.ndim == 1 else b
    if a2.shape[1] != b2.shape[0] or a2.shape[1] == 0:
        raise ValueError(f"matmul: shapes {a.shape} and {b.shape} do not fit")
    out = np.empty((a2.shape[0], b2.shape[1]))
    _matmul(np.ascontiguousarray(a2), np.ascontiguousarray(b2), out)
    if a.ndim == 1 and b.ndim == 1:
        return out[0, 0]
    if a.ndim == 1:
        return out[0]
    if b.ndim == 1:
        return out[:, 0]
    return out


def norm(v, axis=None) -> np.ndarray:
    """Euclidean norm ``sqrt(sum(v**2))`` over ``axis`` (all elements when None), with numpy's
    pairwise sum (the same code on every CPU) where ``np.linalg.norm`` of a vector calls BLAS."""
    v = np.asarray(v, dtype=np.float64)
    return np.sqrt(np.sum(v * v, axis=axis))


def convolve_valid(a, v) -> np.ndarray:
    """``np.convolve(a, v, "valid")`` without BLAS: the products summed in kernel order,
    ``out[i] = a[i + m - 1] v[0] + a[i + m - 2] v[1] + ... + a[i] v[m - 1]`` (plain multiply and
    add, left to right).

    :param a: <np.float: n>. :param v: <np.float: m>, m <= n. :return: <np.float64: n - m + 1>.
    """
    a = np.asarray(a, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    n, m = len(a), len(v)
    if a.ndim != 1 or v.ndim != 1 or not 1 <= m <= n:
        raise ValueError(f"convolve_valid takes 1-D a, v with 1 <= len(v) <= len(a), got {a.shape}, {v.shape}")
    out = a[m - 1:n] * v[0]
    for j in range(1, m):
        out = out + a[m - 1 - j:n - j] * v[j]
    return out
