"""Batched small dense linear algebra for the filter: symmetrisation, Cholesky factors and
whitening solves over leading batch axes.

The entry-wise routines (:func:`cholesky_entries`, :func:`whiten`) unroll an n x n Cholesky
over its n(n+1)/2 entries, each a vector operation over the whole batch: for the filter's many
small matrices (n <= 12, batch ~ 10^3) several times faster than np.linalg's per-matrix LAPACK
calls (tools/bench_filter.py).
"""
from __future__ import annotations

import numpy as np

__all__ = ["sym", "to_entries", "from_entries", "cholesky_entries", "forward_entries", "whiten", "cholesky", "pair"]


def sym(A: np.ndarray) -> np.ndarray:
    """(A + A^T) / 2 over the last two axes."""
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def to_entries(A):
    """(..., n, k) -> (n, k, prod(...)) contiguous: each matrix entry one vector over the batch."""
    n, k = A.shape[-2:]
    return np.ascontiguousarray(np.moveaxis(A.reshape(-1, n, k), 0, -1))


def from_entries(X, batch_shape):
    """Inverse of :func:`to_entries`: (n, k, batch) -> (*batch_shape, n, k)."""
    return np.moveaxis(X, -1, 0).reshape(tuple(batch_shape) + X.shape[:2])


def cholesky_entries(At):
    """Lower Cholesky factor of SPD matrices given as entries At (n, n, batch) (:func:`to_entries`).

    Returns (L, inv_diag) with L[i][j] (batch,) for j <= i and inv_diag[j] = 1 / L[j][j].
    Not positive definite -> NaN (the caller checks)."""
    n = At.shape[0]
    L = [[None] * n for _ in range(n)]
    inv_d = [None] * n
    with np.errstate(invalid="ignore", divide="ignore"):
        for j in range(n):
            s = At[j, j]
            for k in range(j):
                s = s - L[j][k] * L[j][k]
            d = np.sqrt(np.where(s > 0.0, s, np.nan))
            L[j][j] = d
            inv_d[j] = 1.0 / d
            for i in range(j + 1, n):
                s = At[i, j]
                for k in range(j):
                    s = s - L[i][k] * L[j][k]
                L[i][j] = s * inv_d[j]
    return L, inv_d


def forward_entries(L, inv_d, Bt):
    """X = L^-1 B for B given as entries (n, k, batch); returns (n, k, batch)."""
    n = len(L)
    X = np.empty_like(Bt)
    for i in range(n):
        r = Bt[i]
        for j in range(i):
            r = r - L[i][j] * X[j]
        X[i] = r * inv_d[i]
    return X


def whiten(A, Bm):
    """(L^-1 B, ok) with A = L L^T SPD (..., n, n), B (..., n, k); ok (...) false where A is not
    positive definite. The Cholesky-based solve of the filter's updates."""
    shape = A.shape[:-2]
    L, inv_d = cholesky_entries(to_entries(A))
    X = forward_entries(L, inv_d, to_entries(np.broadcast_to(Bm, shape + Bm.shape[-2:])))
    ok = np.isfinite(inv_d[-1]).reshape(shape) if shape else np.isfinite(inv_d[-1][0])
    return from_entries(X, shape), ok


def cholesky(A):
    """Lower Cholesky factor (..., n, n) of SPD A (LAPACK) and ok: False if any A of the
    batch is not positive definite (then the factor is not usable)."""
    try:
        return np.linalg.cholesky(A), True
    except np.linalg.LinAlgError:
        return None, False


def pair(a, b) -> np.ndarray:
    """``np.stack([a, b], axis=-1)`` for two float arrays of one shape, at a third of its cost
    (the camera model and the corner refinement build (..., 2) points this way per frame)."""
    out = np.empty(np.shape(a) + (2,))
    out[..., 0] = a
    out[..., 1] = b
    return out
