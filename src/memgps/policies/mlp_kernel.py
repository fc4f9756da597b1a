r"""The MLP's Adam steps as one compiled loop (Numba), the same arithmetic as NumPy.

:func:`memgps.policies.gaussian.adam_steps` runs ``iterations`` Adam steps on
the weighted least-squares loss

.. math::
    \frac{1}{B}\sum_{i \in \text{batch}} \tfrac12 (\mu_\theta(x_i) - m_i)^\top W_i (\mu_\theta(x_i) - m_i).

:func:`train` runs them in one compiled call, with the products of the NumPy
reference loop (:meth:`memgps.policies.gaussian.MLP.forward_backward` and
:meth:`~memgps.policies.gaussian.Adam.step`) as the same BLAS calls on the same
operands (matrix products through Numba's ``np.dot``, which calls SciPy's
BLAS ``dgemm``; each row's ``W_i d_i`` through ``dgemv``, as NumPy's batched
``matmul`` does) and the elementwise work in the order NumPy evaluates it (no
fused multiply-adds: Numba does not contract without ``fastmath``). So the
result is that of the reference loop bit for bit (``tests/test_mlp_trainer.py``)
where NumPy and SciPy link the same BLAS; where they link different ones
(e.g. Accelerate and OpenBLAS) the two agree to round-off.

Shapes: ``flat_*`` ``(n,)`` the parameters, gradient and Adam moments, each
layer's weights ``(in, out)`` (row-major) followed by its bias ``(out,)``;
``starts`` ``(L,)`` where each layer's weights begin, ``sizes`` ``(L + 1,)``
the layer widths; ``x`` ``(K, in)``, ``target`` ``(K, A)``, ``W`` ``(K, A,
A)``; ``orders`` ``(E, K)``, ``epoch`` and ``start`` ``(iterations,)`` the
minibatch schedule (:func:`memgps.policies.gaussian.minibatch_schedule`);
``step_sizes``, ``root_bc2`` ``(iterations,)`` Adam's bias-corrected step
size and ``sqrt(1 - beta2^k)`` per step.
"""

from __future__ import annotations

import numpy as np

from memgps.core.compiled import compile_on_first_call, fortran_routine, numba_enabled, numba_module

numba = numba_module()  # the module, or None without Numba (then the NumPy loop runs)


def available() -> bool:
    """Whether :func:`train` can run (Numba imports and ``MEMGPS_NUMBA != 0``)."""
    return numba_enabled()


def train(flat_p, flat_g, flat_m, flat_v, starts, sizes, x, target, W, orders, epoch, start, batch_size,
          step_sizes, root_bc2, beta1: float, beta2: float, eps: float, weight_decay: float) -> None:
    """``len(step_sizes)`` Adam steps, updating ``flat_p``, ``flat_m``,
    ``flat_v`` (and ``flat_g``) in place; see the module docstring."""
    _kernel(fortran_routine("blas", "dgemv", 11), flat_p, flat_g, flat_m, flat_v, starts, sizes, x, target, W, orders,
            epoch, start, batch_size, step_sizes, root_bc2, beta1, beta2, eps, weight_decay)


@compile_on_first_call
def _kernel(dgemv, flat_p, flat_g, flat_m, flat_v, starts, sizes, x, target, W, orders, epoch, start, B,
               step_sizes, root_bc2, b1, b2, eps, wd):  # pragma: no cover - compiled
    K, A = target.shape
    L = starts.shape[0]
    full = B == K
    xb, tb, Wb = (x, target, W) if full else (np.empty((B, x.shape[1])), np.empty((B, A)), np.empty((B, A, A)))
    # dgemv's arguments, by reference: trans 'T' (a row-major A x A is its
    # column-major transpose), m = n = lda = A, incx = incy = 1, alpha 1, beta 0.
    trans = np.array([84], dtype=np.uint8)
    ints = np.array([A, A, A, 1], dtype=np.int32)
    scalars = np.array([1.0, 0.0])
    for step in range(step_sizes.shape[0]):
        if not full:
            order, first = orders[epoch[step]], start[step]
            for r in range(B):
                j = order[first + r]
                xb[r] = x[j]
                tb[r] = target[j]
                Wb[r] = W[j]
        # Forward: z = h W + b, ReLU on the hidden layers.
        activations = [xb]
        h = xb
        for i in range(L):
            a, n_in, n_out = starts[i], sizes[i], sizes[i + 1]
            weights = flat_p[a : a + n_in * n_out].reshape((n_in, n_out))
            bias = flat_p[a + n_in * n_out : a + n_in * n_out + n_out]
            z = np.dot(h, weights)
            for r in range(z.shape[0]):
                for c in range(n_out):
                    v = z[r, c] + bias[c]
                    if i < L - 1 and v < 0.0:  # np.maximum(v, 0): keeps -0.0 and NaN
                        v = 0.0
                    z[r, c] = v
            activations.append(z)
            h = z
        rows = h.shape[0]
        d = h - tb
        g = np.empty((rows, A))
        for r in range(rows):  # g_r = W_r d_r
            dgemv(trans.ctypes.data, ints.ctypes.data, ints[1:].ctypes.data, scalars.ctypes.data,
                  Wb[r].ctypes.data, ints[2:].ctypes.data, d[r].ctypes.data, ints[3:].ctypes.data,
                  scalars[1:].ctypes.data, g[r].ctypes.data, ints[3:].ctypes.data)
        g /= rows
        # Backward: weight gradient h^T g, bias gradient the column sums in row order.
        for i in range(L - 1, -1, -1):
            a, n_in, n_out = starts[i], sizes[i], sizes[i + 1]
            if i < L - 1:
                act = activations[i + 1]
                for r in range(rows):
                    for c in range(n_out):
                        g[r, c] *= 1.0 if act[r, c] > 0.0 else 0.0
            flat_g[a : a + n_in * n_out] = np.dot(activations[i].T, g).ravel()
            grad_b = flat_g[a + n_in * n_out : a + n_in * n_out + n_out]
            for c in range(n_out):
                grad_b[c] = g[0, c]
            for r in range(1, rows):
                for c in range(n_out):
                    grad_b[c] += g[r, c]
            if i > 0:
                weights = flat_p[a : a + n_in * n_out].reshape((n_in, n_out))
                g = np.dot(g, weights.T)
        # Adam with L2 weight decay, in the order of memgps.policies.gaussian.Adam.update.
        step_size, bc2 = step_sizes[step], root_bc2[step]
        for e in range(flat_p.shape[0]):
            ge = flat_g[e]
            if wd != 0.0:
                ge = ge + wd * flat_p[e]
            m = flat_m[e] * b1
            m += (1.0 - b1) * ge
            flat_m[e] = m
            v = flat_v[e] * b2
            v += (1.0 - b2) * (ge * ge)
            flat_v[e] = v
            denom = np.sqrt(v)
            denom /= bc2
            denom += eps
            update = step_size * m
            update /= denom
            flat_p[e] -= update

