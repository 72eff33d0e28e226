"""Gaussian mixture models fitted by expectation-maximisation (paper Sec. II-D, eqs. 6--8).

The EM here is written for the shapes this platform fits -- tens of thousands of samples in a few
dimensions (``[t, x, y, z]``) -- and is vectorised so that each E-step and each M-step is **one**
matrix product over all components at once:

* every sample is lifted to the features ``z = [x_i x_j (i <= j), x, 1]`` (``d (d + 1) / 2 + d + 1``
  columns), so the log-density of every component at every sample, eq. (7), is ``Z @ W`` with ``W``
  built from the components' precision matrices;
* the sufficient statistics of every component (weight, first and second moments) are
  ``R.T @ Z`` for the responsibilities ``R``.

The data are standardised (zero mean, unit variance per feature) before fitting so that these
moment sums stay well conditioned; the returned parameters are in the data's own units.  Why not
scikit-learn's ``GaussianMixture``: it loops over components in Python in both steps and is several
times slower on this problem (``benchmarks/bench_learning.py``); it (and gmr) remain the references the tests and
``benchmarks/bench_learning.py`` check this implementation against.

Initialisation is k-means++ (greedy, as in scikit-learn) followed by Lloyd iterations; EM stops
when the mean log-likelihood per sample changes by less than ``tol``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

__all__ = ["GaussianMixture", "fit_gmm", "kmeans_plusplus", "n_parameters"]

logger = logging.getLogger(__name__)

_LOG_2PI = float(np.log(2.0 * np.pi))
#: ``exp(x)`` rounds to exactly 0.0 for every double ``x`` below this (the smallest subnormal,
#: 2**-1074, is exp(-744.44); exp(-745.14) already rounds to 0)
_EXP_ZERO_BELOW = -746.0


def n_parameters(n_components: int, n_features: int) -> int:
    """Free parameters of a full-covariance GMM: ``(K - 1) + K d + K d (d + 1) / 2``."""
    return (n_components - 1) + n_components * n_features + n_components * n_features * (n_features + 1) // 2


def check_data(data: np.ndarray, *, name: str = "data") -> np.ndarray:
    """Convert ``data`` to a float array of shape (n_samples, n_features) with finite values.

    Raises
    ------
    ValueError
        If it is not two-dimensional, is empty, or holds NaN or infinite values.
    """
    X = np.asarray(data, dtype=float)
    if X.ndim != 2:
        raise ValueError(f"{name} must have shape (n_samples, n_features), got an array of shape {X.shape}")
    if X.shape[0] == 0 or X.shape[1] == 0:
        raise ValueError(f"{name} is empty (shape {X.shape}); need samples with at least one feature")
    bad = ~np.isfinite(X)
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=1))
        raise ValueError(
            f"{name} holds {int(bad.sum())} NaN or infinite value(s) in {rows.size} row(s), "
            f"first at row {int(rows[0])}; "
            "drop invalid samples before fitting (they are never interpolated in)"
        )
    return X


@dataclass(frozen=True, eq=False)
class GaussianMixture:
    """A fitted Gaussian mixture, eq. (6).

    Attributes
    ----------
    priors : ndarray, shape (n_components,)
        Mixing weights ``omega_k`` (sum to 1).
    means : ndarray, shape (n_components, n_features)
        Component means ``mu_k``, in the units of the data.
    covariances : ndarray, shape (n_components, n_features, n_features)
        Component covariances ``Sigma_k`` (symmetric positive definite), in the data's units squared.
    log_likelihood : float
        Mean log-likelihood per sample of the training data under these parameters (nats).
    n_iter : int
        EM iterations run.
    converged : bool
        True if the log-likelihood change fell below the tolerance before ``max_iter``.
    n_samples : int
        Number of training samples.
    """

    priors: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    log_likelihood: float = float("nan")
    n_iter: int = 0
    converged: bool = False
    n_samples: int = 0

    @property
    def n_components(self) -> int:
        return int(self.priors.shape[0])

    @property
    def n_features(self) -> int:
        return int(self.means.shape[1])

    def score_samples(self, X: np.ndarray) -> np.ndarray:
        """Log-density of eq. (6) at each sample.

        Parameters
        ----------
        X : array-like, shape (n_samples, n_features)

        Returns
        -------
        log_density : ndarray, shape (n_samples,)
        """
        X = check_data(X, name="X")
        if X.shape[1] != self.n_features:
            raise ValueError(f"X has {X.shape[1]} features, the mixture has {self.n_features}")
        return logsumexp(_log_joint_direct(X, self.priors, self.means, self.covariances), axis=1)

    def score(self, X: np.ndarray) -> float:
        """Mean log-likelihood per sample of ``X`` (comparable to scikit-learn's ``score``)."""
        return float(np.mean(self.score_samples(X)))

    def bic(self, X: np.ndarray) -> float:
        """Bayesian information criterion ``-2 log L + p ln n`` on ``X`` (lower is better)."""
        X = check_data(X, name="X")
        n = X.shape[0]
        return float(-2.0 * self.score(X) * n + n_parameters(self.n_components, self.n_features) * np.log(n))


def _log_joint_direct(X: np.ndarray, priors: np.ndarray, means: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """``log omega_k + log N(x | mu_k, Sigma_k)``, shape (n, K), by Cholesky solves (the reference path)."""
    n, d = X.shape
    L = np.linalg.cholesky(covariances)  # (K, d, d), lower
    out = np.empty((n, priors.shape[0]))
    with np.errstate(divide="ignore"):
        log_priors = np.log(priors)
    for k in range(priors.shape[0]):
        y = np.linalg.solve(L[k], (X - means[k]).T)  # (d, n)
        maha = np.einsum("ij,ij->j", y, y)
        logdet = 2.0 * np.sum(np.log(np.diag(L[k])))
        out[:, k] = log_priors[k] - 0.5 * (d * _LOG_2PI + logdet + maha)
    return out


def kmeans_plusplus(
    X: np.ndarray, n_clusters: int, rng: np.random.Generator, n_local_trials: int | None = None
) -> np.ndarray:
    """Greedy k-means++ seeding (Arthur & Vassilvitskii 2007, with scikit-learn's local trials).

    Parameters
    ----------
    X : ndarray, shape (n_samples, n_features)
    n_clusters : int
    rng : numpy.random.Generator
    n_local_trials : int, optional
        Candidates drawn per new centre (default ``2 + int(ln K)``); the one lowering the potential
        most is kept.

    Returns
    -------
    centres : ndarray, shape (n_clusters, n_features)
    """
    n = X.shape[0]
    if n_local_trials is None:
        n_local_trials = 2 + int(np.log(n_clusters))
    sq_norms = np.einsum("ij,ij->i", X, X)
    centres = np.empty((n_clusters, X.shape[1]))
    first = int(rng.integers(n))
    centres[0] = X[first]
    closest = np.maximum(sq_norms - 2.0 * X @ X[first] + sq_norms[first], 0.0)
    potential = float(closest.sum())
    for c in range(1, n_clusters):
        if potential <= 0.0:  # every sample already sits on a centre (duplicates)
            cand = rng.integers(n, size=n_local_trials)
        else:
            cand = np.searchsorted(np.cumsum(closest), rng.random(n_local_trials) * potential)
            cand = np.minimum(cand, n - 1)
        d_cand = np.maximum(sq_norms[cand, None] - 2.0 * X[cand] @ X.T + sq_norms[None, :], 0.0)  # (trials, n)
        np.minimum(d_cand, closest[None, :], out=d_cand)
        pots = d_cand.sum(axis=1)
        best = int(np.argmin(pots))
        centres[c] = X[cand[best]]
        closest = d_cand[best]
        potential = float(pots[best])
    return centres


def _argmin_rows(D: np.ndarray) -> np.ndarray:
    """Row index of the minimum of each column of ``D`` (K, n); a K-step loop beats ``argmin(axis=0)``."""
    best = D[0].copy()
    labels = np.zeros(D.shape[1], dtype=np.intp)
    for k in range(1, D.shape[0]):
        closer = D[k] < best
        labels[closer] = k
        np.minimum(best, D[k], out=best)
    return labels


def _lloyd(XT: np.ndarray, centres: np.ndarray, max_iter: int, tol: float = 1e-4) -> tuple[np.ndarray, float]:
    """Lloyd iterations from ``centres`` on data ``XT`` (d, n).

    Stops when no label changes or the centres move by less than ``tol`` times the mean feature
    variance (squared, summed; scikit-learn's rule).  Returns the labels, shape (n,), and the inertia
    (sum of squared distances to the assigned centres).
    """
    d, n = XT.shape
    K = centres.shape[0]
    sq_norms = np.einsum("ij,ij->j", XT, XT)
    shift_tol = tol * float(np.mean(np.var(XT, axis=1)))
    labels = None
    cols = np.arange(n)
    for _ in range(max_iter):
        dist = (centres * centres).sum(axis=1)[:, None] - 2.0 * centres @ XT  # (K, n), minus |x|^2
        new = _argmin_rows(dist)
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        counts = np.bincount(labels, minlength=K).astype(float)
        sums = np.stack([np.bincount(labels, weights=XT[j], minlength=K) for j in range(d)], axis=1)
        keep = counts > 0
        moved = centres.copy()
        moved[keep] = sums[keep] / counts[keep, None]
        if not keep.all():  # an empty cluster takes the samples farthest from their centres
            far = np.argsort(dist[labels, cols] + sq_norms)[::-1]
            moved[~keep] = XT[:, far[: int((~keep).sum())]].T
        shift = float(np.sum((moved - centres) ** 2))
        centres = moved
        if shift <= shift_tol:
            break
    dist = (centres * centres).sum(axis=1)[:, None] - 2.0 * centres @ XT
    labels = _argmin_rows(dist)
    inertia = float(np.maximum(dist[labels, cols] + sq_norms, 0.0).sum())
    return labels, inertia


def _log_sum_exp_columns(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``log sum_k exp A[k, i]`` for each column, shape (n,); ``A`` (K, n) is overwritten by
    ``exp(A - max)``, whose column sums are ``exp(lse - max)`` (so responsibilities are one division away).

    Arguments below :data:`_EXP_ZERO_BELOW` are set to 0.0 without calling ``exp``: that is the value
    ``exp`` gives them, and its underflow path costs several times a normal call (often 40 % of
    the entries, for components far apart in time, so this halves the cost of the E-step's ``exp``).
    NaN stays NaN (``NaN < x`` is False).
    """
    top = np.maximum.reduce(A, axis=0)
    np.subtract(A, top, out=A)
    zero = A < _EXP_ZERO_BELOW
    np.exp(A, out=A, where=~zero)
    A[zero] = 0.0
    total = np.add.reduce(A, axis=0)
    return top + np.log(total), total


class _Lifted:
    """The lifted features ``Z = [x_i x_j (i <= j), x, 1]`` of standardised data, stored as (q, n)."""

    def __init__(self, X: np.ndarray) -> None:
        n, d = X.shape
        self.d = d
        self.iu, self.ju = np.triu_indices(d)
        self.q2 = self.iu.size
        XT = np.ascontiguousarray(X.T)
        ZT = np.empty((self.q2 + d + 1, n))
        np.multiply(XT[self.iu], XT[self.ju], out=ZT[: self.q2])
        ZT[self.q2 : self.q2 + d] = XT
        ZT[-1] = 1.0
        self.ZT = ZT
        self.XT = ZT[self.q2 : self.q2 + d]
        self.offdiag = self.iu != self.ju

    def weights(self, priors: np.ndarray, means: np.ndarray, covariances: np.ndarray) -> np.ndarray:
        """``W`` (K, q) with ``W @ Z.T = log omega_k + log N(x | mu_k, Sigma_k)`` (eqs. 6--7)."""
        d = self.d
        try:
            L = np.linalg.cholesky(covariances)
        except np.linalg.LinAlgError:
            raise ValueError(
                "a component covariance became singular during EM (components on repeated or collinear samples); "
                "use a positive reg_covar (default 1e-6) or fewer components"
            ) from None
        Linv = np.linalg.inv(L)  # (K, d, d): the LAPACK gesv against the identity of solve(L, I), less wrapped
        P = np.swapaxes(Linv, 1, 2) @ Linv  # precision
        logdet = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
        Pm = np.einsum("kij,kj->ki", P, means)
        with np.errstate(divide="ignore"):
            log_priors = np.log(priors)
        W = np.empty((priors.shape[0], self.ZT.shape[0]))
        quad = P[:, self.iu, self.ju]  # (K, q2)
        W[:, : self.q2] = np.where(self.offdiag[None, :], -quad, -0.5 * quad)
        W[:, self.q2 : self.q2 + d] = Pm
        W[:, -1] = log_priors - 0.5 * (d * _LOG_2PI + logdet + np.einsum("ki,ki->k", Pm, means))
        return W

    def log_likelihood(
        self, priors: np.ndarray, means: np.ndarray, covariances: np.ndarray
    ) -> tuple[float, np.ndarray]:
        """E-step: mean log-likelihood per sample and the responsibilities, shape (K, n)."""
        A = self.weights(priors, means, covariances) @ self.ZT
        lse, total = _log_sum_exp_columns(A)
        A /= total
        return float(lse.mean()), A

    def m_step(self, resp: np.ndarray, reg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Priors, means and covariances from responsibilities (K, n); ``reg`` is added to the diagonal."""
        d = self.d
        S = resp @ self.ZT.T  # (K, q): second moments, first moments, weight
        nk = S[:, -1] + 10.0 * np.finfo(float).eps
        means = S[:, self.q2 : self.q2 + d] / nk[:, None]
        second = np.empty((nk.size, d, d))
        second[:, self.iu, self.ju] = S[:, : self.q2] / nk[:, None]
        second[:, self.ju, self.iu] = second[:, self.iu, self.ju]
        cov = second - means[:, :, None] * means[:, None, :]
        cov[:, np.arange(d), np.arange(d)] += reg
        return nk / nk.sum(), means, cov


def fit_gmm(
    data: np.ndarray,
    n_components: int,
    *,
    random_state: int | np.random.Generator | None = 0,
    tol: float = 1e-3,
    max_iter: int = 100,
    reg_covar: float = 1e-6,
    n_init: int = 1,
    kmeans_iter: int = 300,
) -> GaussianMixture:
    """Fit a full-covariance Gaussian mixture, eq. (6), by EM.

    Parameters
    ----------
    data : array-like, shape (n_samples, n_features)
        Samples, e.g. ``[t_s, x_mm, y_mm, z_mm]`` rows.  NaNs are rejected: drop invalid samples first.
    n_components : int
        Number of Gaussians ``K``.  At least ``d + 1`` samples per component are required (a full
        ``d x d`` covariance is singular with fewer).
    random_state : int or numpy.random.Generator or None
        Seed of the k-means++ initialisation (default 0: the same data give the same model).
    tol : float
        Convergence tolerance on the change of the mean log-likelihood per sample (nats), as in
        scikit-learn.
    max_iter : int
        Maximum EM iterations.
    reg_covar : float
        Covariance floor: ``reg_covar`` times each feature's variance is added to the diagonal of every
        component covariance after each M-step, so no component collapses onto a line or a point.
        Relative to the data's spread, so it does not depend on units: 1e-6 of a variance is a
        standard deviation of 1/1000 of the feature's (0.02 mm for a 20 mm spread of positions).
    n_init : int
        Independent initialisations; the fit with the highest log-likelihood is kept.
    kmeans_iter : int
        Lloyd iterations after k-means++ seeding (the hard labels give the first M-step).

    Returns
    -------
    gmm : GaussianMixture

    Raises
    ------
    ValueError
        On a malformed data array, NaNs, or ``n_components`` larger than the data allow.
    """
    X = check_data(data)
    n, d = X.shape
    if isinstance(n_components, bool) or not isinstance(n_components, (int, np.integer)) or n_components < 1:
        raise ValueError(f"n_components must be a positive integer, got {n_components!r}")
    K = int(n_components)
    if n < K * (d + 1):
        raise ValueError(
            f"n_components={K} is more than {n} samples in {d} dimensions allow: a full-covariance component "
            f"needs at least {d + 1} samples, so at most {n // (d + 1)} components (or give more samples)"
        )
    if not (tol > 0 and max_iter >= 1 and reg_covar >= 0 and n_init >= 1):
        raise ValueError(
            f"need tol > 0, max_iter >= 1, reg_covar >= 0, n_init >= 1; got {tol}, {max_iter}, {reg_covar}, {n_init}"
        )
    rng = random_state if isinstance(random_state, np.random.Generator) else np.random.default_rng(random_state)

    # k-means runs in the data's own units (translation-invariant, so centred), as scikit-learn's
    # initialisation does; EM runs on standardised data so that the moment sums stay well conditioned.
    shift = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale == 0.0] = 1.0  # a constant feature: the covariance floor keeps it positive definite
    Xc = X - shift
    XcT = np.ascontiguousarray(Xc.T)
    lifted = _Lifted(Xc / scale)
    cols = np.arange(n)

    best: tuple[float, np.ndarray, np.ndarray, np.ndarray, int, bool] | None = None
    for init in range(n_init):
        labels, _ = _lloyd(XcT, kmeans_plusplus(Xc, K, rng), kmeans_iter)
        resp = np.zeros((K, n))
        resp[labels, cols] = 1.0
        priors, means, cov = lifted.m_step(resp, reg_covar)
        ll = -np.inf
        converged = False
        it = 0
        for it in range(1, max_iter + 1):
            new_ll, resp = lifted.log_likelihood(priors, means, cov)
            priors, means, cov = lifted.m_step(resp, reg_covar)
            if abs(new_ll - ll) < tol:
                converged = True
                break
            ll = new_ll
        # EM never lowers the likelihood: the parameters after the last M-step are the best seen
        ll = lifted.log_likelihood(priors, means, cov)[0]
        if not converged:
            logger.warning("EM did not converge in %d iterations (K=%d, n=%d); raise max_iter or tol", max_iter, K, n)
        logger.debug("EM init %d: %d iterations, mean log-likelihood %.6f (standardised)", init, it, ll)
        if best is None or ll > best[0]:
            best = (ll, priors, means, cov, it, converged)
    assert best is not None
    ll, priors, means, cov, it, converged = best
    # back to the data's units; the Jacobian of the standardisation shifts the log-likelihood
    means = means * scale + shift
    cov = cov * scale[None, :, None] * scale[None, None, :]
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    ll_data = ll - float(np.log(scale).sum())
    return GaussianMixture(
        priors=priors, means=means, covariances=cov, log_likelihood=ll_data, n_iter=it, converged=converged, n_samples=n
    )
