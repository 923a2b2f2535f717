"""The error statistics of estimator.stats against their definitions, computed another way."""
import numpy as np
import pytest

from estimator.stats import nees, rms_norm, within_k_sigma


def test_rms_norm_is_the_root_mean_square_of_the_error_norms():
    rng = np.random.default_rng(4)
    err = rng.normal(size=(50, 7, 3))
    by_loop = np.array([np.sqrt(np.mean([np.linalg.norm(err[k, n]) ** 2 for k in range(50)])) for n in range(7)])
    np.testing.assert_allclose(rms_norm(err, axis=0), by_loop, rtol=1e-13)
    assert rms_norm(np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])) == pytest.approx(np.sqrt(12.5))


def test_within_k_sigma_counts_vectors_with_every_component_inside():
    err = np.array([[0.5, -0.5, 0.0], [2.5, 0.0, 0.0], [0.0, -3.0, 0.0], [-2.0, 2.0, 2.0]])
    sig = np.ones_like(err)
    assert within_k_sigma(err, sig, 2) == pytest.approx(2 / 4)      # the last sits on the bound: inside
    assert within_k_sigma(err, sig, 3) == pytest.approx(1.0)
    assert within_k_sigma(err, 2 * sig, 1) == pytest.approx(2 / 4)


def test_nees_is_the_mahalanobis_square_and_chi_square_on_average():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(6, 6))
    P = A @ A.T + 0.1 * np.eye(6)
    e = rng.multivariate_normal(np.zeros(6), P, size=20000)
    d2 = nees(e, np.broadcast_to(P, (len(e), 6, 6)))
    np.testing.assert_allclose(d2[:5], [x @ np.linalg.inv(P) @ x for x in e[:5]], rtol=1e-10)
    assert np.mean(d2) == pytest.approx(6.0, abs=4 * np.sqrt(2 * 6 / len(e)))   # chi-square(6): mean 6, var 12
