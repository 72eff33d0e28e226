"""Gaussian mixture regression: the desired trajectory and its uncertainty (paper eqs. 9--11).

Conditioning on the first dimension (time) is done for all components and all query times at once;
the one-dimensional input makes ``Sigma_tt`` a scalar, so eq. (11) needs no matrix inverse and the
conditional covariances ``Sigma_hat_k`` do not depend on ``t`` (computed once per component).
"""

from __future__ import annotations

import numpy as np

__all__ = ["check_mixture", "gmr", "gmr_weights"]

_LOG_2PI = float(np.log(2.0 * np.pi))


def check_mixture(
    priors: np.ndarray, means: np.ndarray, covariances: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Convert and check mixture parameters.

    Parameters
    ----------
    priors : array-like, shape (K,)
    means : array-like, shape (K, d)
    covariances : array-like, shape (K, d, d)

    Returns
    -------
    priors, means, covariances : ndarray (float)

    Raises
    ------
    ValueError
        On inconsistent shapes, negative or non-normalised priors, non-finite values, or a
        non-positive time variance.
    """
    priors = np.asarray(priors, dtype=float)
    means = np.asarray(means, dtype=float)
    covariances = np.asarray(covariances, dtype=float)
    if priors.ndim != 1 or priors.size == 0:
        raise ValueError(f"priors must have shape (K,), got {priors.shape}")
    K = priors.size
    if means.ndim != 2 or means.shape[0] != K or means.shape[1] < 2:
        raise ValueError(f"means must have shape ({K}, d) with d >= 2 (time plus outputs), got {means.shape}")
    d = means.shape[1]
    if covariances.shape != (K, d, d):
        raise ValueError(f"covariances must have shape ({K}, {d}, {d}), got {covariances.shape}")
    for name, a in (("priors", priors), ("means", means), ("covariances", covariances)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} hold NaN or infinite values")
    if np.any(priors < 0) or not np.isclose(priors.sum(), 1.0, atol=1e-8):
        raise ValueError(f"priors must be non-negative and sum to 1, got sum {priors.sum():.12g}")
    if np.any(covariances[:, 0, 0] <= 0):
        k = int(np.flatnonzero(covariances[:, 0, 0] <= 0)[0])
        raise ValueError(f"component {k} has a non-positive time variance {covariances[k, 0, 0]!r}")
    return priors, means, covariances


def gmr_weights(priors: np.ndarray, means: np.ndarray, covariances: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Responsibilities ``beta_k(t)`` of eq. (10), shape (m, K), computed in the log domain."""
    var_t = covariances[:, 0, 0]
    with np.errstate(divide="ignore"):
        log_w = np.log(priors) - 0.5 * (_LOG_2PI + np.log(var_t))
    dt = t[:, None] - means[None, :, 0]
    log_b = log_w[None, :] - 0.5 * dt * dt / var_t[None, :]
    log_b -= log_b.max(axis=1, keepdims=True)
    b = np.exp(log_b)
    b /= b.sum(axis=1, keepdims=True)
    return b


def gmr(priors: np.ndarray, means: np.ndarray, covariances: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Condition a mixture on its dimension 0 (time): the mean and covariance of ``p(xi_p | xi_t)``.

    The conditional of each component is eq. (11):
    ``mu_hat_k(t) = mu_p + Sigma_pt / Sigma_tt (t - mu_t)`` and
    ``Sigma_hat_k = Sigma_pp - Sigma_pt Sigma_tp / Sigma_tt``; they are mixed with the weights
    ``beta_k(t)`` of eq. (10) into the mixture of eq. (9).  The returned mean is
    ``mu(t) = sum_k beta_k mu_hat_k``; the covariance is that of the whole conditional mixture (law of
    total covariance), ``sum_k beta_k (Sigma_hat_k + (mu_hat_k - mu)(mu_hat_k - mu)^T)``, which equals
    ``sum_k beta_k (Sigma_hat_k + mu_hat_k mu_hat_k^T) - mu mu^T`` but loses no digits to cancellation.

    Parameters
    ----------
    priors : array-like, shape (K,)
        ``omega_k``.
    means : array-like, shape (K, d)
        ``mu_k = [mu_t; mu_p]`` (eq. 8), time first.
    covariances : array-like, shape (K, d, d)
        ``Sigma_k`` (eq. 8).
    t : array-like, shape (m,)
        Query times, in the units of ``means[:, 0]``.

    Returns
    -------
    mean : ndarray, shape (m, d - 1)
        Conditional mean ``X_d(t)``.
    cov : ndarray, shape (m, d - 1, d - 1)
        Conditional covariance.
    """
    priors, means, covariances = check_mixture(priors, means, covariances)
    t = np.asarray(t, dtype=float)
    if t.ndim == 0:
        t = t[None]
    if t.ndim != 1:
        raise ValueError(f"t must have shape (m,), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t holds NaN or infinite values")
    beta = gmr_weights(priors, means, covariances, t)  # (m, K)
    var_t = covariances[:, 0, 0]
    cov_pt = covariances[:, 1:, 0]  # (K, o)
    slope = cov_pt / var_t[:, None]  # (K, o)
    cond_cov = covariances[:, 1:, 1:] - slope[:, :, None] * cov_pt[:, None, :]  # (K, o, o), eq. (11)
    cond_mean = means[None, :, 1:] + (t[:, None] - means[None, :, 0])[:, :, None] * slope[None]  # (m, K, o)
    mean = np.matmul(beta[:, None, :], cond_mean)[:, 0, :]
    dev = cond_mean - mean[:, None, :]
    o = cond_cov.shape[1]
    cov = (beta @ cond_cov.reshape(-1, o * o)).reshape(-1, o, o)
    cov += np.matmul(np.swapaxes(dev * beta[:, :, None], 1, 2), dev)
    return mean, cov
