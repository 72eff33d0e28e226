"""GMR (eqs. 9-11) against the peer library gmr 2.0.3 and against linear regression."""

from __future__ import annotations

import numpy as np
import pytest
from gmr import GMM

from study.learning import gmr
from study.learning.gmr import gmr_weights


def random_mixture(rng: np.random.Generator, K: int, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    priors = rng.dirichlet(np.ones(K))
    means = rng.normal(scale=2.0, size=(K, d))
    A = rng.normal(size=(K, d, d))
    covs = A @ np.swapaxes(A, 1, 2) + 0.05 * np.eye(d)
    return priors, means, covs


@pytest.mark.parametrize("seed, K, d", [(0, 1, 2), (1, 3, 4), (2, 10, 4), (3, 6, 5), (4, 4, 3)])
def test_agrees_with_gmr_condition(seed: int, K: int, d: int) -> None:
    rng = np.random.default_rng(seed)
    priors, means, covs = random_mixture(rng, K, d)
    t = np.concatenate([rng.normal(scale=2.0, size=20), [means[0, 0]]])
    mean, cov = gmr(priors, means, covs, t)
    assert mean.shape == (t.size, d - 1) and cov.shape == (t.size, d - 1, d - 1)
    peer = GMM(n_components=K, priors=priors, means=means, covariances=covs)
    for i, ti in enumerate(t):
        cond = peer.condition([0], [ti])
        # the mixture weights of eq. (10) and the per-component conditionals of eq. (11)
        np.testing.assert_allclose(gmr_weights(priors, means, covs, np.array([ti]))[0], cond.priors, rtol=0, atol=1e-10)
        mvn = cond.to_mvn()  # mean and covariance of the whole conditional mixture
        np.testing.assert_allclose(mean[i], mvn.mean, rtol=0, atol=1e-10)
        np.testing.assert_allclose(cov[i], mvn.covariance, rtol=0, atol=1e-10)
    np.testing.assert_allclose(mean, peer.predict([0], t[:, None]), rtol=0, atol=1e-10)


def test_single_component_is_linear_regression() -> None:
    """One Gaussian fitted to (t, y) by maximum likelihood: GMR is the least-squares line and its residual variance."""
    rng = np.random.default_rng(7)
    t = rng.uniform(0.0, 10.0, 500)
    Y = np.column_stack([2.0 + 0.5 * t, -1.0 - 0.3 * t, 4.0 + 0.0 * t]) + rng.normal(
        scale=[0.2, 0.5, 0.1], size=(500, 3)
    )
    data = np.column_stack([t, Y])
    mu = data.mean(axis=0)
    sigma = np.cov(data.T, bias=True)
    tq = np.linspace(-1.0, 11.0, 13)
    mean, cov = gmr(np.ones(1), mu[None], sigma[None], tq)
    design = np.column_stack([np.ones_like(t), t])
    coef, *_ = np.linalg.lstsq(design, Y, rcond=None)
    np.testing.assert_allclose(mean, np.column_stack([np.ones_like(tq), tq]) @ coef, atol=1e-10)
    resid = Y - design @ coef
    np.testing.assert_allclose(cov, np.broadcast_to(resid.T @ resid / t.size, cov.shape), atol=1e-10)


def test_far_from_every_component_stays_finite() -> None:
    rng = np.random.default_rng(3)
    priors, means, covs = random_mixture(rng, 4, 4)
    mean, cov = gmr(priors, means, covs, np.array([1e3, -1e3]))
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))


def test_bad_input() -> None:
    rng = np.random.default_rng(0)
    priors, means, covs = random_mixture(rng, 3, 4)
    with pytest.raises(ValueError, match="means must have shape"):
        gmr(priors, means[:2], covs, [0.0])
    with pytest.raises(ValueError, match="sum to 1"):
        gmr(priors * 2, means, covs, [0.0])
    with pytest.raises(ValueError, match="covariances must have shape"):
        gmr(priors, means, covs[:, :3, :3], [0.0])
    with pytest.raises(ValueError, match="t holds NaN"):
        gmr(priors, means, covs, [0.0, np.nan])
    with pytest.raises(ValueError, match="t must have shape"):
        gmr(priors, means, covs, np.zeros((2, 2)))
