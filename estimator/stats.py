"""Statistics of estimates against truth, and the chi-square distribution without scipy at run time.

The one home of the error statistics that the fake vehicle's report, the Monte Carlo, the
benchmarks and the tests compute (:func:`rms_norm`, :func:`within_k_sigma`, :func:`nees`,
:func:`sqrt_psd` to sample a covariance),
and of the chi-square functions for the filter's innovation gate and PnP check, the tag
audit's significance test and the Monte Carlo's NEES band. For an even number of degrees of freedom
k <= :data:`CLOSED_FORM_MAX_DOF` the CDF is closed form,
1 - exp(-x/2) sum_{i<k/2} (x/2)^i / i!; otherwise it is the regularized lower incomplete
gamma function P(k/2, x/2) by its power series.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["chi2_cdf", "chi2_sf", "chi2_ppf", "nees_band", "CLOSED_FORM_MAX_DOF",
           "rms_norm", "within_k_sigma", "nees", "sqrt_psd"]


def rms_norm(err, axis: int = 0):
    """Root mean square of the Euclidean norm of error vectors (the last axis), over ``axis`` of
    the remaining ones: a position RMSE from errors (N, 3) is ``rms_norm(err)``; over the
    steps of (K, N, 3) per iteration, ``rms_norm(err, axis=0)``."""
    e = np.asarray(err, dtype=float)
    return np.sqrt(np.mean(np.sum(e ** 2, axis=-1), axis=axis))


def within_k_sigma(err, sigma, k: float, axis: int = 0):
    """Share of the error vectors (last axis) whose every component is within ``k`` times its
    sigma (same shape), over ``axis`` of the remaining ones."""
    e, s = np.abs(np.asarray(err, dtype=float)), np.asarray(sigma, dtype=float)
    return np.mean(np.all(e <= k * s, axis=-1), axis=axis)


def nees(err, P):
    """Normalised estimation error squared e^T P^-1 e of errors (..., n) with covariances (..., n, n)."""
    e = np.asarray(err, dtype=float)
    return np.einsum("...i,...i->...", e, np.linalg.solve(P, e[..., None])[..., 0])


def sqrt_psd(Sigma):
    """L with L L^T = Sigma for positive semi-definite (possibly singular: zero axes) Sigma
    (..., n, n), from its eigen-decomposition (negative rounding of zero eigenvalues clipped)."""
    w, V = np.linalg.eigh(np.asarray(Sigma, dtype=float))
    return V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]

#: Largest even dof evaluated by the closed-form sum (its terms stay far from overflow).
CLOSED_FORM_MAX_DOF = 100


def _check_dof(dof, name: str) -> int:
    if isinstance(dof, bool) or int(dof) != dof or dof < 1:
        raise ValueError(f"{name}: dof must be a positive integer, got {dof!r}")
    return int(dof)


def _lower_series(x: float, dof: int) -> float:
    """P(dof/2, x/2) by the series of the regularized lower incomplete gamma function."""
    a, h = 0.5 * dof, 0.5 * x
    if h > a + 40.0 * math.sqrt(a) + 40.0:
        return 1.0
    term = 1.0 / a
    s = term
    n = 1
    while term > 1e-17 * s and n < 100000:
        term *= h / (a + n)
        s += term
        n += 1
    return math.exp(a * math.log(h) - h - math.lgamma(a)) * s


def _cdf_even(x: float, dof: int) -> float:
    h = 0.5 * x
    term, s = 1.0, 1.0
    for i in range(1, dof // 2):
        term *= h / i
        s += term
    return 1.0 - math.exp(-h) * s


def chi2_cdf(x: float, dof: int) -> float:
    """F(x) of the chi-square distribution with ``dof`` degrees of freedom."""
    dof = _check_dof(dof, "chi2_cdf")
    x = float(x)
    if not x > 0:
        return 0.0
    if dof % 2 == 0 and dof <= CLOSED_FORM_MAX_DOF:
        return _cdf_even(x, dof)
    return float(min(max(_lower_series(x, dof), 0.0), 1.0))


def chi2_sf(x: float, dof: int) -> float:
    """Survival function 1 - F(x) with ``dof`` degrees of freedom (the audit's p-value)."""
    dof = _check_dof(dof, "chi2_sf")
    x = float(x)
    if not x > 0:
        return 1.0
    return float(min(max(1.0 - _lower_series(x, dof), 0.0), 1.0))


def chi2_ppf(p: float, dof: int) -> float:
    """Quantile x with F(x) = p (bisection on :func:`chi2_cdf` to 1e-12 relative)."""
    dof = _check_dof(dof, "chi2_ppf")
    if not 0.0 < p < 1.0:
        raise ValueError(f"chi2_ppf: probability must be in (0, 1), got {p}")
    if dof % 2 == 0 and dof <= CLOSED_FORM_MAX_DOF:
        cdf = lambda x: _cdf_even(x, dof)  # noqa: E731
    else:
        cdf = lambda x: chi2_cdf(x, dof)  # noqa: E731
    lo, hi = 0.0, float(dof)
    while cdf(hi) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def nees_band(dof_per_run: int, runs: int, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided ``prob`` band of the average of ``runs`` independent chi-square(dof_per_run)
    NEES values: chi2_ppf([(1-p)/2, (1+p)/2], dof * runs) / runs."""
    k = _check_dof(dof_per_run, "nees_band") * int(runs)
    if runs < 1:
        raise ValueError(f"nees_band: runs must be >= 1, got {runs}")
    lo_p, hi_p = 0.5 * (1 - prob), 0.5 * (1 + prob)
    return chi2_ppf(lo_p, k) / runs, chi2_ppf(hi_p, k) / runs
