r"""The two per-step recursions of the LQR, compiled (Numba), the same arithmetic as NumPy.

The KL-constrained LQR (:mod:`memgps.core.lqr`) spends most of its time in two
recursions over time that no array operation replaces:

* the **state marginals** of a linear-Gaussian closed loop,
  ``m_{t+1} = A_t m_t + a_t``, ``S_{t+1} = sym(A_t S_t A_t^T + N_t)``
  (:func:`state_marginals`);
* the **backward sweep** on homogeneous coordinates,
  ``Q_t = Cu_t + F_t^T V_{t+1} F_t``, ``Q_uu^{-1} = R R^T`` (a Cholesky factor
  of the reversed ``Q_uu`` and its triangular inverse), ``W = R^T Q_ux``,
  gains ``R W``, ``V_t = sym(Q_xx - W^T W)`` (:func:`backward_sweep`).

At the sizes of the tasks (``dX`` 30-40, ``dU`` 10-15, two to eight
conditions) each step is some ten NumPy calls whose few microseconds of
overhead each are most of the step. The kernels here run a whole recursion in
one call and make **the same BLAS and LAPACK calls on the same operands as the
NumPy code** in :mod:`memgps.core.lqr`: ``dgemm`` for the products (Numba's
``np.dot``), ``dgemv`` for the mean (what NumPy's ``matmul`` calls for a
matrix times a column), ``dsyrk`` for ``W^T W`` (NumPy's ``matmul`` detects a
product of a matrix with its own transpose), SciPy's ``dpotrf`` and
``dtrtri`` for the factors, and the elementwise work in NumPy's order. So the
results are **bit for bit** those of the NumPy code on the project's machines
(``tests/test_lqr.py``); where NumPy and SciPy link different BLAS libraries
they agree to round-off.

They run when Numba imports and ``MEMGPS_NUMBA`` is not ``0`` (see
:func:`numba_enabled`); otherwise :mod:`memgps.core.lqr` runs its NumPy loops.
Numba is imported on the first call only, so importing the core stays NumPy
and SciPy. The first call in a fresh install compiles the kernels (a few
seconds); later processes load them from Numba's on-disk cache.
"""

from __future__ import annotations

import ctypes
import functools
import os

import numpy as np


def numba_enabled() -> bool:
    """Whether the compiled kernels may run: Numba imports and ``MEMGPS_NUMBA != 0``."""
    if os.environ.get("MEMGPS_NUMBA", "1") == "0":
        return False
    return numba_module() is not None


def compiled_for(*widths: int) -> bool:
    """Whether the compiled kernels reproduce NumPy for these matrix widths:
    :func:`numba_enabled`, and every width above 1 (with a 1-wide state or
    action NumPy's ``matmul`` calls ``ddot`` rather than ``dgemv``/``dgemm``)."""
    return numba_enabled() and min(widths) > 1


@functools.cache
def numba_module():
    """The ``numba`` module, imported on the first call; ``None`` without Numba."""
    try:  # an optional speed-up: without Numba the NumPy loops run, same results
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency; this is the fallback
        return None
    return numba


class compile_on_first_call:  # noqa: N801 - used as a decorator
    """Decorate a function written for Numba's nopython mode: it is compiled on
    its first call (``numba.njit(cache=True, nogil=True)``, so later processes
    load it from the on-disk cache), and Numba is imported only then."""

    def __init__(self, function):
        self.function = function
        functools.update_wrapper(self, function)
        self._compiled = None

    def __call__(self, *args):
        if self._compiled is None:
            self._compiled = numba_module().njit(cache=True, nogil=True)(self.function)
        return self._compiled(*args)


@functools.cache
def fortran_routine(module: str, name: str, num_args: int):
    """SciPy's Fortran routine ``name`` (from ``scipy.linalg.cython_<module>``,
    ``module`` ``"blas"`` or ``"lapack"``) as a ctypes function of
    ``num_args`` pointers, which compiled code can call."""
    if module == "blas":
        from scipy.linalg import cython_blas as source
    elif module == "lapack":
        from scipy.linalg import cython_lapack as source
    else:
        raise ValueError(f"module must be 'blas' or 'lapack', got {module!r}")
    capsule = source.__pyx_capi__[name]
    get_name = ctypes.pythonapi.PyCapsule_GetName
    get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
    get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
    get_pointer.restype, get_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    address = get_pointer(capsule, get_name(capsule))
    return ctypes.CFUNCTYPE(None, *[ctypes.c_void_p] * num_args)(address)


def state_marginals(Fm: np.ndarray, fv: np.ndarray, W: np.ndarray, K: np.ndarray, k: np.ndarray,
                    Sig: np.ndarray, mean: np.ndarray, covar: np.ndarray) -> None:
    """Fill ``mean[:, 1:]`` and ``covar[:, 1:]`` from step 0 by the closed loop
    ``A_t = F_x + F_u K_t``, ``a_t = F_u k_t + f_t``, ``N_t = F_u Sigma_t F_u^T + W_t``.

    Args:
        Fm: ``(B, T, n, n + dU)``, fv: ``(B, T, n)``, W: ``(B, T, n, n)`` the
            dynamics; K: ``(B, T, dU, n)``, k: ``(B, T, dU)``, Sig: ``(B, T, dU,
            dU)`` the controller (all C-contiguous).
        mean: ``(B, T, n)``; covar: ``(B, T, n, n)``, C-contiguous, step 0 set;
            written in place.
    """
    _state_marginals_kernel(fortran_routine("blas", "dgemv", 11), Fm, fv, W, K, k, Sig, mean, covar)


def backward_sweep(F: np.ndarray, Cu: np.ndarray, Q: np.ndarray, gains: np.ndarray, chol: np.ndarray,
                   failed: np.ndarray) -> None:
    """The sweep of :func:`memgps.core.lqr._backward_homogeneous`, in place.

    Args:
        F: ``(B, T, n, D1)`` homogeneous dynamics; Cu: ``(B, T, D1, D1)`` costs
            (C-contiguous), ``n = dX + 1``, ``D1 = n + dU``.
        Q: ``(B, T, D1, D1)``, gains: ``(B, T, dU, n)``, chol: ``(B, T, dU, dU)``
            outputs; failed: ``(B,)`` bool, set where a factorization failed
            (that step's factor is then the identity, as in the NumPy code).
    """
    _backward_sweep_kernel(fortran_routine("lapack", "dpotrf", 5), fortran_routine("lapack", "dtrtri", 6),
                  fortran_routine("blas", "dsyrk", 10), F, Cu, Q, gains, chol, failed)


@compile_on_first_call
def _state_marginals_kernel(dgemv, Fm, fv, W, K, k, Sig, mean, covar):  # pragma: no cover - compiled
    B, T, n = Fm.shape[0], Fm.shape[1], Fm.shape[2]
    dU = K.shape[2]
    # y = M x as NumPy's matmul of a row-major matrix M (m, p) and a column
    # computes it: dgemv('T') on the column-major (p, m) view, by reference:
    # trans, then the m, n, lda, incx = incy of dgemv, alpha 1, beta 0.
    trans = np.array([84], dtype=np.uint8)
    ints_u = np.array([dU, n, dU, 1], dtype=np.int32)  # M = F_u (n, dU)
    ints_x = np.array([n, n, n, 1], dtype=np.int32)  # M = A (n, n)
    scalars = np.array([1.0, 0.0])
    Fu = np.empty((n, dU))
    a = np.empty(n)
    for b in range(B):
        for t in range(T - 1):
            for i in range(n):
                for j in range(dU):
                    Fu[i, j] = Fm[b, t, i, n + j]
            A = np.dot(Fu, K[b, t])
            for i in range(n):
                for j in range(n):
                    A[i, j] = Fm[b, t, i, j] + A[i, j]
            dgemv(trans.ctypes.data, ints_u.ctypes.data, ints_u[1:].ctypes.data, scalars.ctypes.data,
                  Fu.ctypes.data, ints_u[2:].ctypes.data, k[b, t].ctypes.data, ints_u[3:].ctypes.data,
                  scalars[1:].ctypes.data, a.ctypes.data, ints_u[3:].ctypes.data)
            for i in range(n):
                a[i] += fv[b, t, i]
            noise = np.dot(np.dot(Fu, Sig[b, t]), Fu.T)
            for i in range(n):
                for j in range(n):
                    noise[i, j] += W[b, t, i, j]
            m_next = mean[b, t + 1]
            dgemv(trans.ctypes.data, ints_x.ctypes.data, ints_x[1:].ctypes.data, scalars.ctypes.data,
                  A.ctypes.data, ints_x[2:].ctypes.data, mean[b, t].ctypes.data, ints_x[3:].ctypes.data,
                  scalars[1:].ctypes.data, m_next.ctypes.data, ints_x[3:].ctypes.data)
            for i in range(n):
                m_next[i] += a[i]
            S = np.dot(np.dot(A, covar[b, t]), A.T)
            for i in range(n):
                for j in range(n):
                    S[i, j] += noise[i, j]
            out = covar[b, t + 1]
            for i in range(n):
                for j in range(n):
                    out[i, j] = (S[i, j] + S[j, i]) * 0.5


@compile_on_first_call
def _backward_sweep_kernel(potrf, trtri, syrk, F, Cu, Q, gains, chol, failed):  # pragma: no cover - compiled
    B, T, n, D1 = F.shape
    dU = D1 - n
    # Fortran arguments by reference. LAPACK: 'L'ower, 'N'on-unit diagonal,
    # the order and leading dimension dU, info. dsyrk: the lower triangle of
    # C = A A^T ('L', 'N') with A the column-major (n x dU) view of the
    # row-major W (dU x n), so C = W^T W: NumPy's call for W^T @ W.
    lower = np.array([76], dtype=np.uint8)
    nonunit = np.array([78], dtype=np.uint8)
    no_trans = np.array([78], dtype=np.uint8)
    ints = np.array([dU, dU, 0], dtype=np.int32)
    syrk_ints = np.array([n, dU, n, n], dtype=np.int32)  # n, k, lda, ldc
    scalars = np.array([1.0, 0.0])
    factor = np.empty(dU * dU)  # column-major
    WtW = np.empty((n, n))
    V = np.empty((n, n))
    Qux = np.empty((dU, n))
    for b in range(B):
        for t in range(T - 1, -1, -1):
            Qt = Q[b, t]
            if t == T - 1:
                Qt[:, :] = Cu[b, t]
            else:
                Qt[:, :] = np.dot(F[b, t].T, np.dot(V, F[b, t]))
                Cut = Cu[b, t]
                for i in range(D1):
                    for j in range(D1):
                        Qt[i, j] += Cut[i, j]
            # The reversed Q_uu, column-major: factor[i + j dU] = Q_uu[dU-1-i, dU-1-j].
            for j in range(dU):
                for i in range(dU):
                    factor[i + j * dU] = Qt[n + dU - 1 - i, n + dU - 1 - j]
            potrf(lower.ctypes.data, ints.ctypes.data, factor.ctypes.data, ints[1:].ctypes.data,
                  ints[2:].ctypes.data)
            ok = ints[2] == 0
            if ok:
                trtri(lower.ctypes.data, nonunit.ctypes.data, ints.ctypes.data, factor.ctypes.data,
                      ints[1:].ctypes.data, ints[2:].ctypes.data)
                ok = ints[2] == 0
            R = chol[b, t]
            if ok:  # R = J L^{-T} J, lower triangular
                for i in range(dU):
                    for j in range(dU):
                        R[i, j] = factor[(dU - 1 - j) + (dU - 1 - i) * dU] if j <= i else 0.0
            else:
                failed[b] = True
                ints[2] = 0
                for i in range(dU):
                    for j in range(dU):
                        R[i, j] = 1.0 if i == j else 0.0
            for i in range(dU):
                for j in range(n):
                    Qux[i, j] = Qt[n + i, j]
            W = np.dot(R.T, Qux)
            gains[b, t] = np.dot(R, W)
            # W^T W by dsyrk, one triangle mirrored, as NumPy's matmul does: the
            # column-major lower triangle is the row-major upper one.
            syrk(lower.ctypes.data, no_trans.ctypes.data, syrk_ints.ctypes.data, syrk_ints[1:].ctypes.data,
                 scalars.ctypes.data, W.ctypes.data, syrk_ints[2:].ctypes.data, scalars[1:].ctypes.data,
                 WtW.ctypes.data, syrk_ints[3:].ctypes.data)
            for i in range(n):
                for j in range(n):
                    p = WtW[i, j] if j >= i else WtW[j, i]
                    V[i, j] = Qt[i, j] - p
            for i in range(n):
                for j in range(i, n):
                    s = (V[i, j] + V[j, i]) * 0.5
                    V[i, j] = s
                    V[j, i] = s

