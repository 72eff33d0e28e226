"""Benchmark: GMM fitting (EM) and GMR prediction, ours against scikit-learn and gmr 2.0.3.

Targets (issue 5): EM fit time at most 1.0x scikit-learn's ``GaussianMixture`` at equal or better
log-likelihood, and faster than gmr, on 60,000 x 4 samples with K = 10; GMR prediction of 1,000 time
steps in at most 2 ms.

Two data sets of 60,000 x 4 samples: ``demos`` (60 noisy demonstrations ``[t, x, y, z]`` of a
contour, the platform's own use) and ``mixture`` (a random 10-component Gaussian mixture).  Every fit
uses K = 10, tolerance 1e-3 on the mean log-likelihood (gmr: its own R_diff rule), at most 100
iterations, seed 0; each log-likelihood is computed by the same function from the fitted parameters.
Times are the median of several runs in this process (wall clock, all cores the BLAS may use).

Run: ``python benchmarks/bench_learning.py`` (``--quick``: 10,000 samples, fewer repeats).
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from typing import Callable

import numpy as np


def _demo_data(n: int, rng: np.random.Generator) -> np.ndarray:
    per = 1000
    rows = []
    for _ in range(max(1, n // per)):
        duration = rng.uniform(18.0, 26.0)
        t = np.linspace(0.0, duration, per)
        speed = 1.0 + 0.15 * np.sin(2 * np.pi * (t / duration) + rng.uniform(0, 2 * np.pi))
        phase = np.cumsum(speed)
        phase = (phase - phase[0]) / (phase[-1] - phase[0])
        a = 1.8 * np.pi * phase
        p = np.column_stack([-334.3 + 25 * np.cos(a), 523.5 + 22 * np.sin(a), 102.5 + 0.8 * np.sin(3 * a)])
        p += rng.normal(scale=0.8, size=p.shape)
        rows.append(np.column_stack([t / duration * 22.0, p]))
    return np.vstack(rows)[:n]


def _mixture_data(n: int, rng: np.random.Generator, K: int = 10, d: int = 4) -> np.ndarray:
    means = rng.normal(scale=5.0, size=(K, d))
    A = rng.normal(size=(K, d, d))
    covs = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(d)
    z = rng.choice(K, size=n, p=rng.dirichlet(np.full(K, 3.0)))
    return means[z] + np.einsum("nij,nj->ni", np.linalg.cholesky(covs)[z], rng.normal(size=(n, d)))


def _median_time(fn: Callable[[], object], repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def main(quick: bool = False) -> None:
    """Print the fit and prediction tables."""
    from gmr import GMM
    from sklearn.mixture import GaussianMixture as SkGaussianMixture

    from study.learning import fit_gmm, gmr
    from study.learning.gmm import GaussianMixture

    n = 10_000 if quick else 60_000
    K = 10
    repeats = 2 if quick else 3
    rng = np.random.default_rng(0)
    threads = os.environ.get("OMP_NUM_THREADS") or os.environ.get("OPENBLAS_NUM_THREADS") or "default"
    print(
        f"GMM fit: {n} x 4 samples, K={K}, tol 1e-3, max 100 iterations, seed 0; median of {repeats} runs "
        f"(gmr: 1 run); BLAS/OpenMP threads: {threads}"
    )
    header = f"{'data':<8} {'method':<26} {'fit s':>8} {'iter':>5} {'LL/sample':>11} {'vs sklearn':>11}"
    print(header)
    print("-" * len(header))
    models = {}
    for name, X in (("demos", _demo_data(n, rng)), ("mixture", _mixture_data(n, rng))):
        t_ours, g = _median_time(lambda: fit_gmm(X, K, random_state=0), repeats)
        t_sk, sk = _median_time(lambda: SkGaussianMixture(K, random_state=0, tol=1e-3, max_iter=100).fit(X), repeats)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = time.perf_counter()
            peer = GMM(n_components=K, random_state=0).from_samples(X, n_iter=100, init_params="kmeans++")
            t_gmr = time.perf_counter() - t0
        ll_ours = g.score(X)
        ll_sk = GaussianMixture(sk.weights_, sk.means_, sk.covariances_).score(X)
        try:
            ll_gmr = GaussianMixture(peer.priors, peer.means, peer.covariances).score(X)
        except np.linalg.LinAlgError:
            ll_gmr = float("nan")
        assert abs(ll_sk - sk.score(X)) < 1e-8, "our scoring disagrees with scikit-learn's"
        rows = (
            ("study.learning.fit_gmm", t_ours, g.n_iter, ll_ours),
            ("sklearn GaussianMixture", t_sk, sk.n_iter_, ll_sk),
            ("gmr 2.0.3 from_samples", t_gmr, -1, ll_gmr),
        )
        for method, t, it, ll in rows:
            print(f"{name:<8} {method:<26} {t:8.3f} {it if it >= 0 else '-':>5} {ll:11.5f} {t / t_sk:10.2f}x")
        verdict = "met" if t_ours <= t_sk and ll_ours >= ll_sk - 1e-3 else "NOT met"
        print(
            f"{'':<8} target (<= 1.0x sklearn time, LL >= sklearn's - tol 1e-3): {verdict}; "
            f"LL ours - sklearn = {ll_ours - ll_sk:+.5f}"
        )
        models[name] = g

    g = models["demos"]
    t = np.linspace(g.means[:, 0].min(), g.means[:, 0].max(), 1000)
    peer = GMM(n_components=K, priors=g.priors, means=g.means, covariances=g.covariances)
    reps = 20 if quick else 100
    t_ours, (mean, cov) = _median_time(lambda: gmr(g.priors, g.means, g.covariances, t), reps)
    t_pred, peer_mean = _median_time(lambda: peer.predict([0], t[:, None]), max(5, reps // 5))
    sub = t[::10]

    def peer_with_cov() -> list:
        return [peer.condition([0], [ti]).to_mvn() for ti in sub]

    t_cond, mvns = _median_time(peer_with_cov, 3)
    err_mean = float(np.abs(mean - peer_mean).max())
    err_cov = max(float(np.abs(m.covariance - cov[10 * i]).max()) for i, m in enumerate(mvns))
    print()
    print(f"GMR prediction of 1000 time steps, K={K}, 3 outputs (median of {reps} runs)")
    header = f"{'method':<42} {'ms':>9} {'max |diff| to ours':>20}"
    print(header)
    print("-" * len(header))
    print(f"{'study.learning.gmr (mean + covariance)':<42} {t_ours * 1e3:9.3f} {'':>20}")
    print(f"{'gmr GMM.predict (mean only)':<42} {t_pred * 1e3:9.3f} {err_mean:20.2e}")
    print(
        f"{'gmr GMM.condition + to_mvn (mean + cov)':<42} {t_cond * 1e4:9.3f} {err_cov:20.2e}   (100 steps timed, x10)"
    )
    print(f"target (<= 2 ms): {'met' if t_ours * 1e3 <= 2.0 else 'NOT met'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10,000 samples and fewer repeats")
    main(quick=parser.parse_args().quick)
