"""EM for the GMM (eqs. 6-8): recovery of known parameters, and scikit-learn as the peer."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal
from sklearn.mixture import GaussianMixture as SkGaussianMixture

from study.learning import fit_gmm, n_parameters
from study.learning.gmm import _LOG_2PI, _Lifted, _log_sum_exp_columns, kmeans_plusplus

TRUE_PRIORS = np.array([0.5, 0.3, 0.2])
TRUE_MEANS = np.array([[0.0, 0.0, 0.0], [8.0, 2.0, -3.0], [-4.0, 9.0, 5.0]])
TRUE_COVS = np.array(
    [
        [[1.0, 0.5, 0.0], [0.5, 2.0, 0.3], [0.0, 0.3, 0.5]],
        [[0.5, 0.0, 0.0], [0.0, 0.5, -0.2], [0.0, -0.2, 1.0]],
        [[2.0, -0.8, 0.0], [-0.8, 1.0, 0.0], [0.0, 0.0, 0.3]],
    ]
)


def sample_mixture(n: int, rng: np.random.Generator) -> np.ndarray:
    z = rng.choice(3, size=n, p=TRUE_PRIORS)
    L = np.linalg.cholesky(TRUE_COVS)
    return TRUE_MEANS[z] + np.einsum("nij,nj->ni", L[z], rng.normal(size=(n, 3)))


def test_recovers_known_mixture() -> None:
    n = 20000
    X = sample_mixture(n, np.random.default_rng(0))
    g = fit_gmm(X, 3, random_state=0)
    assert g.converged and g.n_samples == n
    order = [int(np.argmin(np.linalg.norm(g.means - m, axis=1))) for m in TRUE_MEANS]
    assert sorted(order) == [0, 1, 2]
    # tolerances are several standard errors at this sample size (e.g. a mean's se is sqrt(2 / 4000) ~ 0.02)
    np.testing.assert_allclose(g.priors[order], TRUE_PRIORS, atol=0.015)
    np.testing.assert_allclose(g.means[order], TRUE_MEANS, atol=0.1)
    np.testing.assert_allclose(g.covariances[order], TRUE_COVS, atol=0.12)
    np.testing.assert_allclose(g.covariances, np.swapaxes(g.covariances, 1, 2), atol=0)


def test_log_likelihood_matches_scipy_and_sklearn() -> None:
    rng = np.random.default_rng(1)
    X = sample_mixture(3000, rng)
    g = fit_gmm(X, 3, random_state=1)
    dens = sum(w * multivariate_normal(m, c).pdf(X) for w, m, c in zip(g.priors, g.means, g.covariances))
    np.testing.assert_allclose(g.score_samples(X), np.log(dens), rtol=0, atol=1e-9)
    assert g.log_likelihood == pytest.approx(g.score(X), abs=1e-9)
    sk = SkGaussianMixture(3, random_state=1).fit(X)
    assert g.score(X) >= sk.score(X) - 1e-3  # same optimum within the shared tolerance
    np.testing.assert_allclose(np.sort(g.priors), np.sort(sk.weights_), atol=1e-3)
    assert g.bic(X) == pytest.approx(-2 * g.score(X) * 3000 + n_parameters(3, 3) * np.log(3000))
    assert g.bic(X) == pytest.approx(sk.bic(X), rel=1e-4)


def test_trajectory_shaped_data_against_sklearn() -> None:
    """[t, x, y, z] of noisy demos with K=8: at least sklearn's log-likelihood (within its tolerance)."""
    rng = np.random.default_rng(2)
    t = np.tile(np.linspace(0.0, 20.0, 400), 6)
    X = np.column_stack([t, 30 * np.cos(t / 6), 25 * np.sin(t / 6), 0.5 * np.sin(t)]) + rng.normal(
        scale=[0, 0.8, 0.8, 0.2], size=(t.size, 4)
    )
    g = fit_gmm(X, 8, random_state=0)
    sk = SkGaussianMixture(8, random_state=0).fit(X)
    assert g.score(X) >= sk.score(X) - 2e-3


def test_seeded_and_reproducible() -> None:
    X = sample_mixture(2000, np.random.default_rng(3))
    a, b = fit_gmm(X, 3, random_state=5), fit_gmm(X, 3, random_state=5)
    np.testing.assert_array_equal(a.means, b.means)


def test_covariance_floor_keeps_duplicates_positive_definite() -> None:
    X = np.repeat(np.array([[0.0, 0.0], [1.0, 1.0], [5.0, -2.0]]), 40, axis=0)  # three points, each 40 times
    g = fit_gmm(X, 3, random_state=0, reg_covar=1e-4)
    assert np.all(np.linalg.eigvalsh(g.covariances) > 0)
    assert np.all(np.isfinite(g.score_samples(X)))


def test_kmeans_plusplus_picks_distinct_clusters() -> None:
    X = sample_mixture(3000, np.random.default_rng(4))
    centres = kmeans_plusplus(X, 3, np.random.default_rng(0))
    nearest = {int(np.argmin(np.linalg.norm(TRUE_MEANS - c, axis=1))) for c in centres}
    assert nearest == {0, 1, 2}


def test_bad_input() -> None:
    X = sample_mixture(100, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"n_components=30 is more than 100 samples in 3 dimensions allow.*at most 25"):
        fit_gmm(X, 30)
    bad = X.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite value.*first at row 7"):
        fit_gmm(bad, 2)
    with pytest.raises(ValueError, match="shape \\(n_samples, n_features\\)"):
        fit_gmm(X[:, 0], 2)
    with pytest.raises(ValueError, match="positive integer"):
        fit_gmm(X, 0)
    with pytest.raises(ValueError, match="features"):
        fit_gmm(X, 2).score_samples(X[:, :2])


def test_singular_without_floor_is_a_clear_error() -> None:
    X = np.repeat(np.array([[0.0, 0.0], [1.0, 1.0], [5.0, -2.0]]), 40, axis=0)
    with pytest.raises(ValueError, match="singular during EM.*positive reg_covar"):
        fit_gmm(X, 3, random_state=0, reg_covar=0.0)


def test_log_sum_exp_columns_equals_plain_exp_to_the_bit() -> None:
    """Entries whose exp underflows to 0 are set without exp: the same bits as exp of every entry."""
    rng = np.random.default_rng(7)
    A = rng.uniform(-2000.0, 0.0, size=(6, 400))
    A[:, ::3] = rng.uniform(-30.0, 0.0, size=(6, 134))
    # around the underflow threshold, the subnormal range, -inf (a zero prior) and NaN
    A[1, :8] = [-744.4, -745.0, -745.1332, -745.1333, -745.2, -746.0, -746.0000001, -np.inf]
    A[2, :4] = [-708.0, -709.0, -720.0, -740.0]
    A[3, 5] = np.nan
    top = A.max(axis=0)
    expected_exp = np.exp(A - top)
    expected_lse = top + np.log(expected_exp.sum(axis=0))
    work = A.copy()
    lse, total = _log_sum_exp_columns(work)
    assert work.tobytes() == expected_exp.tobytes()
    assert lse.tobytes() == expected_lse.tobytes()
    assert total.tobytes() == expected_exp.sum(axis=0).tobytes()
    assert np.isnan(lse[5]) and np.isfinite(np.delete(lse, 5)).all()
    finite = np.isfinite(A).all(axis=0)
    np.testing.assert_allclose(lse[finite], logsumexp(A[:, finite], axis=0), rtol=0, atol=1e-12)


def _reference_e_step(lifted: _Lifted, priors, means, covariances):
    """The E-step written plainly: precisions by solve(L, I), exp of every entry."""
    d = lifted.d
    L = np.linalg.cholesky(covariances)
    Linv = np.linalg.solve(L, np.broadcast_to(np.eye(d), covariances.shape))
    P = np.swapaxes(Linv, 1, 2) @ Linv
    logdet = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
    Pm = np.einsum("kij,kj->ki", P, means)
    quad = P[:, lifted.iu, lifted.ju]
    W = np.column_stack(
        [
            np.where(lifted.offdiag[None, :], -quad, -0.5 * quad),
            Pm,
            np.log(priors) - 0.5 * (d * _LOG_2PI + logdet + np.einsum("ki,ki->k", Pm, means)),
        ]
    )
    A = W @ lifted.ZT
    top = A.max(axis=0)
    E = np.exp(A - top)
    total = E.sum(axis=0)
    return float((top + np.log(total)).mean()), E / total


def test_e_step_equals_the_plain_one_to_the_bit() -> None:
    """Far-apart components (most densities underflow) and overlapping ones: the same bits as the plain E-step."""
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0.0, 30.0, 1200))
    X = np.column_stack([t, 20.0 * np.sin(t / 3.0), 10.0 * np.cos(t / 5.0), t]) + rng.normal(scale=0.5, size=(1200, 4))
    X = (X - X.mean(axis=0)) / X.std(axis=0)
    lifted = _Lifted(X)
    for K in (1, 4, 12):
        g = fit_gmm(X, K, max_iter=5)
        ll, resp = lifted.log_likelihood(g.priors, g.means, g.covariances)
        ll_ref, resp_ref = _reference_e_step(lifted, g.priors, g.means, g.covariances)
        assert ll == ll_ref and resp.tobytes() == resp_ref.tobytes()
        if K == 12:
            assert (resp == 0.0).mean() > 0.2  # the underflow shortcut was exercised
