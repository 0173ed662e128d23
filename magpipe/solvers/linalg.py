"""Small dense factorizations on fixed work arrays: a Cholesky that never fails, its solve,
and the repair of a covariance that lost positive definiteness (the Kalman filters')."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["chol_psd", "chol_solve", "chol_try", "repair_cov"]


@njit(cache=True)
def chol_try(a, n, jitter, l):
    """Lower Cholesky factor of the symmetrized ``a[:n, :n]`` + jitter I into ``l``; False
    where a pivot is not positive (``l`` then holds part of a factor)."""
    for i in range(n):
        for j in range(i + 1):
            s = 0.5 * (a[i, j] + a[j, i])
            if i == j:
                s += jitter
            for k in range(j):
                s -= l[i, k] * l[j, k]
            if i == j:
                if not (s > 0.0) or not np.isfinite(s):
                    return False
                l[i, i] = np.sqrt(s)
            else:
                l[i, j] = s / l[j, j]
        for j in range(i + 1, n):
            l[i, j] = 0.0
    return True


@njit(cache=True)
def chol_psd(a, n, l):
    """Lower Cholesky factor of the symmetrized top-left n x n of ``a`` into ``l``.

    Returns 0 when exact, 1 when a diagonal jitter (1e-12 .. 1e-4 of the mean diagonal)
    was needed, 2 when only the diagonal could be used.  Never fails.
    """
    if chol_try(a, n, 0.0, l):
        return 0
    scale = 0.0
    for i in range(n):
        scale += abs(a[i, i])
    scale = scale / n if np.isfinite(scale) and scale > 0.0 else 1.0
    jitter = 1e-12 * scale
    for _ in range(5):
        if chol_try(a, n, jitter, l):
            return 1
        jitter *= 100.0
    for i in range(n):
        for j in range(n):
            l[i, j] = 0.0
        d = a[i, i]
        l[i, i] = np.sqrt(d) if d > 1e-12 * scale and np.isfinite(d) else np.sqrt(1e-12 * scale)
    return 2


@njit(cache=True)
def chol_solve(l, n, b, out):
    """Solve (l l^T) out = b for the n x n lower factor l (b and out may not alias)."""
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= l[i, k] * out[k]
        out[i] = s / l[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= l[k, i] * out[k]
        out[i] = s / l[i, i]


@njit(cache=True)
def repair_cov(p, n, l):
    """Symmetrize ``p`` in place and, where it is not positive definite, replace it by l l^T."""
    for i in range(n):
        for j in range(i):
            s = 0.5 * (p[i, j] + p[j, i])
            p[i, j] = s
            p[j, i] = s
    status = chol_psd(p, n, l)
    if status != 0:
        for i in range(n):
            for j in range(i + 1):
                s = 0.0
                for k in range(j + 1):
                    s += l[i, k] * l[j, k]
                p[i, j] = s
                p[j, i] = s
    return status


@njit(cache=True, inline="always")
def mul_into(a, b, out, n_rows, n_cols, n_in, b_transposed):
    """``out[:n_rows, :n_cols] = a[:n_rows, :n_in] @ b`` over ``b[:n_in, :n_cols]``, or over
    ``b[:n_cols, :n_in]`` transposed (``b_transposed``, a constant where inlined)."""
    for r in range(n_rows):
        for c in range(n_cols):
            s = 0.0
            for q in range(n_in):
                s += a[r, q] * (b[c, q] if b_transposed else b[q, c])
            out[r, c] = s
