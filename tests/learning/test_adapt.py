"""condition_on_via_points: closed forms, a dense GP reference, the contract's properties, bad input."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import sqrtm

from study.learning import (
    GaussianTrajectory,
    condition_on_via_points,
    correlation_time_s,
    learn_trajectory,
)
from study.learning.store import write_trajectory_tsv


def psi_by_hand(r: np.ndarray) -> np.ndarray:
    """Wendland psi_{3,1}(r) = (1 - r)^4 (4 r + 1) for r < 1, else 0, written out independently."""
    r = np.abs(np.asarray(r, dtype=float))
    return np.where(r < 1.0, (1.0 - r) ** 4 * (4.0 * r + 1.0), 0.0)


def smooth_trajectory(
    rng: np.random.Generator, m: int = 501, duration_s: float = 10.0, anisotropic: bool = True
) -> GaussianTrajectory:
    """A smooth random mean and a smoothly varying (rotating, widening) tube."""
    t = np.linspace(0.0, duration_s, m)
    ph = t / duration_s
    a, b = rng.uniform(5, 30, size=3), rng.uniform(0, 2 * np.pi, size=3)
    mean = np.column_stack([a[k] * np.sin(2 * np.pi * (k + 1) * ph / 2 + b[k]) for k in range(3)])
    if anisotropic:
        angle = 2 * np.pi * ph * rng.uniform(0.2, 1.0)
        c, s = np.cos(angle), np.sin(angle)
        R = np.zeros((m, 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
        sd = np.column_stack(
            [0.3 + rng.uniform(0.2, 3.0) * (1 + np.sin(2 * np.pi * ph * rng.uniform(0.5, 2) + k)) for k in range(3)]
        )
        cov = R @ (sd[:, :, None] ** 2 * np.eye(3)) @ np.swapaxes(R, 1, 2)
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))  # exactly symmetric, as gmr.tsv's readback is
    else:
        sd = 0.5 + 2.0 * ph
        cov = sd[:, None, None] ** 2 * np.eye(3)
    return GaussianTrajectory(t_s=t, mean_mm=mean, cov_mm2=cov)


def dense_gp_reference(traj, t_v, p_v, sd_v, ell):
    """The same posterior computed the textbook way over the whole grid (R&W eqs. 2.23-2.24)."""
    t = traj.t_s
    idx = [int(np.argmin(np.abs(t - ti))) for ti in t_v]
    assert np.allclose(t[idx], t_v)  # via-points on grid samples
    L = np.array([np.real(sqrtm(c)) for c in traj.cov_mm2])
    n = len(idx)
    Kvv = np.zeros((3 * n, 3 * n))
    for i in range(n):
        for j in range(n):
            Kvv[3 * i : 3 * i + 3, 3 * j : 3 * j + 3] = psi_by_hand((t_v[i] - t_v[j]) / ell) * L[idx[i]] @ L[idx[j]]
    A = np.linalg.inv(Kvv + np.diag(np.repeat(np.asarray(sd_v) ** 2, 3)))
    cov = np.empty_like(traj.cov_mm2)
    for w in range(t.size):
        Kwv = np.hstack([psi_by_hand((t[w] - t_v[j]) / ell) * L[w] @ L[idx[j]] for j in range(n)])
        cov[w] = traj.cov_mm2[w] - Kwv @ A @ Kwv.T
    # mean: noise-free interpolation with the correlation alone
    Pvv = psi_by_hand((t_v[:, None] - t_v[None, :]) / ell)
    W = np.linalg.solve(Pvv, p_v - traj.mean_mm[idx])
    mean = traj.mean_mm + psi_by_hand((t[:, None] - t_v[None, :]) / ell) @ W
    return mean, cov


# --- closed forms ---------------------------------------------------------------------------------


def test_single_via_point_matches_the_one_dimensional_closed_form() -> None:
    """Isotropic widening tube sigma(t)^2 I: delta(t) = psi(|t - t1|/ell) r and
    Sigma'(t) = sigma(t)^2 (1 - psi^2 sigma1^2 / (sigma1^2 + sd^2)) per axis, computed by hand."""
    traj = smooth_trajectory(np.random.default_rng(0), anisotropic=False)
    t, ell, sd = traj.t_s, 1.6, 0.7
    i1 = 200  # t = 4.0 s
    r = np.array([4.0, -2.0, 1.0])
    mean, cov = condition_on_via_points(traj, [t[i1]], [traj.mean_mm[i1] + r], sd, correlation_time_s=ell)
    psi = psi_by_hand((t - t[i1]) / ell)
    np.testing.assert_allclose(mean - traj.mean_mm, psi[:, None] * r[None, :], atol=1e-8)
    sigma2 = (0.5 + 2.0 * t / 10.0) ** 2
    s1 = sigma2[i1]
    expected = sigma2 * (1.0 - psi**2 * s1 / (s1 + sd**2))
    np.testing.assert_allclose(cov, expected[:, None, None] * np.eye(3), atol=1e-8)
    # a few values by hand: at the via-point psi = 1; at ell/2 psi = (1/2)^4 * 3 = 0.1875; at ell 0
    j_half = i1 + 40  # 0.8 s = ell / 2
    assert psi[i1] == 1.0 and psi[j_half] == pytest.approx(0.1875)
    np.testing.assert_allclose(mean[j_half] - traj.mean_mm[j_half], 0.1875 * r, atol=1e-8)
    np.testing.assert_allclose(cov[i1], s1 * sd**2 / (s1 + sd**2) * np.eye(3), atol=1e-10)


@pytest.mark.parametrize("seed, n", [(1, 1), (2, 3), (3, 5)])
def test_agrees_with_a_dense_gp_reference(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    traj = smooth_trajectory(rng)
    idx = np.sort(rng.choice(np.arange(10, 490, 40), size=n, replace=False))
    t_v = traj.t_s[idx]
    p_v = traj.mean_mm[idx] + rng.normal(scale=3.0, size=(n, 3))
    sd_v = rng.uniform(0.3, 2.0, size=n)
    mean, cov = condition_on_via_points(traj, t_v, p_v, sd_v, correlation_time_s=1.2)
    ref_mean, ref_cov = dense_gp_reference(traj, t_v, p_v, sd_v, 1.2)
    np.testing.assert_allclose(mean, ref_mean, atol=1e-7)
    np.testing.assert_allclose(cov, ref_cov, atol=1e-7)


# --- the contract's properties (hypothesis) --------------------------------------------------------


@st.composite
def case(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    traj = smooth_trajectory(rng, m=draw(st.integers(101, 801)), duration_s=draw(st.floats(5.0, 30.0)))
    duration = traj.t_s[-1]
    ell = draw(st.floats(0.05, 0.25)) * duration
    n = draw(st.integers(1, 5))
    # via-points separated by at least ell / 3 in time (closer conflicting ones raise, tested below)
    slots = np.arange(0.0, duration + 1e-9, ell / 3)
    t_v = np.sort(rng.choice(slots, size=min(n, slots.size), replace=False))
    n = t_v.size
    offset = draw(st.floats(0.0, 15.0))
    p_v = np.array([np.interp(tv, traj.t_s, traj.mean_mm[:, k]) for tv in t_v for k in range(3)]).reshape(n, 3)
    p_v = p_v + offset * rng.normal(size=(n, 3)) / np.sqrt(3)
    sd_v = rng.uniform(0.05, 3.0, size=n)
    return traj, t_v, p_v, sd_v, ell


@settings(max_examples=60, deadline=None)
@given(c=case())
def test_properties_on_random_trajectories_and_via_points(c) -> None:
    traj, t_v, p_v, sd_v, ell = c
    mean, cov = condition_on_via_points(traj, t_v, p_v, sd_v, correlation_time_s=ell)
    t = traj.t_s
    # passes within max(0.1 mm, sd) of each via-point (on the grid, linearly interpolated)
    at_v = np.column_stack([np.interp(t_v, t, mean[:, k]) for k in range(3)])
    dist = np.linalg.norm(at_v - p_v, axis=1)
    assert np.all(dist <= np.maximum(0.1, sd_v)), (dist, sd_v)
    # beyond ell from every via-point: the learned mean (within 1e-3 mm) and the learned covariance
    far = np.min(np.abs(t[:, None] - t_v[None, :]), axis=1) >= ell
    assert np.all(np.linalg.norm(mean[far] - traj.mean_mm[far], axis=1) <= 1e-3)
    np.testing.assert_array_equal(cov[far], traj.cov_mm2[far])
    # covariance symmetric PSD and never larger than the learned one
    np.testing.assert_array_equal(cov, np.swapaxes(cov, 1, 2))
    assert np.all(np.linalg.eigvalsh(cov) >= -1e-9)
    assert np.all(np.linalg.eigvalsh(traj.cov_mm2 - cov) >= -1e-9)
    # one via-point: the correction never bulges beyond its own size where the tube widens (the
    # grid's interpolation at an off-grid time adds at most 2.5 (h / ell)^2, bounded here by 10)
    if t_v.size == 1:
        r = np.linalg.norm(p_v[0] - np.array([np.interp(t_v[0], t, traj.mean_mm[:, k]) for k in range(3)]))
        h = float(np.max(np.diff(t)))
        assert np.linalg.norm(mean - traj.mean_mm, axis=1).max() <= r * (1 + 10 * (h / ell) ** 2) + 1e-12


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 5), sd=st.floats(0.01, 5.0))
def test_via_points_at_the_mean_change_nothing(seed: int, n: int, sd: float) -> None:
    rng = np.random.default_rng(seed)
    traj = smooth_trajectory(rng)
    t_v = np.sort(rng.uniform(0.0, 10.0, size=n))
    p_v = np.column_stack([np.interp(t_v, traj.t_s, traj.mean_mm[:, k]) for k in range(3)])
    mean, cov = condition_on_via_points(traj, t_v, p_v, sd, correlation_time_s=1.0)
    np.testing.assert_allclose(mean, traj.mean_mm, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(traj.cov_mm2 - cov) >= -1e-9)


def test_gaussian_trajectory_copies_read_only_and_caches_the_square_roots() -> None:
    src = smooth_trajectory(np.random.default_rng(4))
    cov = src.cov_mm2.copy()
    g = GaussianTrajectory(t_s=src.t_s, mean_mm=src.mean_mm, cov_mm2=cov)
    cov[0] = 0.0  # the caller's array changing does not reach g
    np.testing.assert_array_equal(g.cov_mm2, src.cov_mm2)
    with pytest.raises(ValueError, match="read-only"):
        g.mean_mm[0, 0] = 1.0
    ref = np.array([np.real(sqrtm(c)) for c in g.cov_mm2[::25]])
    np.testing.assert_allclose(g.sqrt_cov_mm2[::25], ref, atol=1e-10)
    assert g.sqrt_cov_mm2 is g.sqrt_cov_mm2

    # the cached and the uncached paths agree (a plain object has no sqrt_cov_mm2)
    class Plain:
        t_s, mean_mm, cov_mm2 = src.t_s, src.mean_mm, src.cov_mm2

    args = ([2.0, 5.0], src.mean_mm[[100, 250]] + 2.0, [0.5, 1.0])
    for a, b in zip(condition_on_via_points(g, *args), condition_on_via_points(Plain(), *args)):
        np.testing.assert_allclose(a, b, atol=1e-12)


# --- a learned trajectory ---------------------------------------------------------------------------


def contour(phase: np.ndarray) -> np.ndarray:
    a = 1.6 * np.pi * phase
    return np.column_stack([-334.3 + 25 * np.cos(a), 523.5 + 20 * np.sin(a), 102.5 + 0.8 * np.sin(3 * a)])


@pytest.fixture(scope="module")
def learned():
    rng = np.random.default_rng(7)
    demos = []
    for _ in range(5):
        duration = rng.uniform(18.0, 24.0)
        t = np.arange(0.0, duration, 0.02)
        demos.append(np.column_stack([t, contour(t / t[-1]) + rng.normal(scale=0.5, size=(t.size, 3))]))
    return learn_trajectory(demos, n_components=10)


def test_learned_trajectory_adapted_at_three_via_points(learned, tmp_path) -> None:
    model = learned
    ell = correlation_time_s(model)
    sigma_t = np.sqrt(model.gmm.covariances[:, 0, 0])
    assert ell == pytest.approx(np.clip(2 * np.median(sigma_t), 0.5, 5.0))
    t = model.t_s
    idx = np.array([150, 500, 800])
    t_v = t[idx]
    p_v = model.mean_mm[idx] + np.array([[3.0, 0.0, 0.0], [0.0, -4.0, 1.0], [2.0, 2.0, 0.0]])
    sd = 0.5
    mean, cov = condition_on_via_points(model, t_v, p_v, sd)
    np.testing.assert_allclose(mean[idx], p_v, atol=1e-6)
    # the covariance narrows to at most sd^2 at each via-point, and is unchanged far away
    assert np.all(np.linalg.eigvalsh(cov[idx]) <= sd**2 + 1e-12)
    far = np.min(np.abs(t[:, None] - t_v[None, :]), axis=1) >= ell
    assert far.sum() > t.size / 3
    np.testing.assert_array_equal(mean[far], model.mean_mm[far])
    np.testing.assert_array_equal(cov[far], model.cov_mm2[far])
    # the deviation never exceeds the largest correction (single, well-separated via-points)
    dev = np.linalg.norm(mean - model.mean_mm, axis=1)
    assert dev.max() <= np.linalg.norm(p_v - model.mean_mm[idx], axis=1).max() + 1e-9
    # the same from gmr.tsv through GaussianTrajectory (the file keeps 6 decimals)
    path = write_trajectory_tsv(tmp_path / "gmr.tsv", model)
    g = GaussianTrajectory.from_tsv(path)
    table = pd.read_csv(path, sep="\t")
    np.testing.assert_allclose(g.mean_mm, table[["x_mm", "y_mm", "z_mm"]].to_numpy())
    np.testing.assert_allclose(g.cov_mm2[:, 0, 1], table["cov_xy_mm2"].to_numpy())
    m2, c2 = condition_on_via_points(g, t_v, p_v, sd, correlation_time_s=ell)
    np.testing.assert_allclose(m2, mean, atol=1e-5)
    np.testing.assert_allclose(c2, cov, atol=1e-5)
    # GaussianTrajectory.of keeps the numbers (and adapts the same way)
    g2 = GaussianTrajectory.of(model)
    np.testing.assert_array_equal(g2.cov_mm2, model.cov_mm2)
    m3, c3 = condition_on_via_points(g2, t_v, p_v, sd, correlation_time_s=ell)
    np.testing.assert_allclose(m3, mean, atol=1e-12)
    np.testing.assert_allclose(c3, cov, atol=1e-12)


def circle(omega: float, duration_s: float, m: int) -> GaussianTrajectory:
    t = np.linspace(0.0, duration_s, m)
    mean = np.column_stack([20 * np.cos(omega * t), 20 * np.sin(omega * t), np.zeros(m)])
    return GaussianTrajectory(t_s=t, mean_mm=mean, cov_mm2=np.broadcast_to(np.eye(3), (m, 3, 3)).copy())


def test_correlation_time_without_the_mixture_is_the_rice_length_of_the_velocity() -> None:
    # a circle at angular rate omega: |v - v_bar| = 20 omega (over whole turns), |a| = 20 omega^2 -> 1 / omega
    omega = 2 * np.pi / 8.0
    assert correlation_time_s(circle(omega, 24.0, 1201)) == pytest.approx(1 / omega, rel=2e-3)
    # the same on a 1 kHz grid (measured on 50 Hz, so not the finer differences)
    assert correlation_time_s(circle(omega, 24.0, 24001)) == pytest.approx(1 / omega, rel=2e-3)
    # clipped: up to 0.5 s; down to T/4 (here 2 s) and to 5 s; a straight line gets the upper end
    assert correlation_time_s(circle(2 * np.pi / 1.0, 10.0, 1001)) == pytest.approx(0.5)
    assert correlation_time_s(circle(2 * np.pi / 60.0, 8.0, 401)) == pytest.approx(2.0)
    assert correlation_time_s(circle(2 * np.pi / 60.0, 120.0, 6001)) == pytest.approx(5.0)
    t = np.linspace(0.0, 12.0, 601)
    line = GaussianTrajectory(t_s=t, mean_mm=np.outer(t, [1.0, 2.0, 0.0]), cov_mm2=np.tile(np.eye(3), (601, 1, 1)))
    assert correlation_time_s(line) == pytest.approx(3.0)


# --- bad input ----------------------------------------------------------------------------------


@pytest.fixture
def traj() -> GaussianTrajectory:
    return smooth_trajectory(np.random.default_rng(5))


def test_no_via_points_returns_copies(traj) -> None:
    mean, cov = condition_on_via_points(traj, [], np.empty((0, 3)), 1.0)
    np.testing.assert_array_equal(mean, traj.mean_mm)
    np.testing.assert_array_equal(cov, traj.cov_mm2)
    assert mean is not traj.mean_mm and not np.shares_memory(cov, traj.cov_mm2)


@pytest.mark.parametrize(
    "t_v, p_v, sd, match",
    [
        ([10.5], [[0.0, 0.0, 0.0]], 1.0, r"via-point 0: time 10.5 s is outside the trajectory's time range \[0, 10\]"),
        ([1.0, -0.1], [[0, 0, 0], [0, 0, 0]], 1.0, r"via-point 1: time -0.1 s is outside"),
        ([1.0], [[0.0, 0.0, 0.0]], 0.0, r"via-point 0 \(t = 1 s\): sd_mm must be positive"),
        ([1.0, 2.0], [[0, 0, 0], [0, 0, 0]], [1.0, -1.0], r"via-point 1 \(t = 2 s\): sd_mm must be positive"),
        ([1.0], [[0.0, 0.0, 0.0]], np.inf, r"sd_mm must be positive and finite"),
        ([1.0], [[0.0, np.nan, 0.0]], 1.0, r"via-point 0 \(t = 1 s\): point .* NaN"),
        ([np.nan], [[0.0, 0.0, 0.0]], 1.0, r"via-point 0: time nan is not finite"),
        ([1.0, 2.0], [[0.0, 0.0, 0.0]], 1.0, r"points_mm must have shape \(2, 3\)"),
        ([1.0], [[0.0, 0.0]], 1.0, r"points_mm must have shape \(1, 3\)"),
        ([1.0, 2.0], [[0, 0, 0], [0, 0, 0]], [1.0, 1.0, 1.0], r"sd_mm must be a scalar or have shape \(2,\)"),
        ([[1.0]], [[0.0, 0.0, 0.0]], 1.0, r"via-point times t_s must have shape \(n,\)"),
    ],
)
def test_bad_via_points_raise(traj, t_v, p_v, sd, match) -> None:
    with pytest.raises(ValueError, match=match):
        condition_on_via_points(traj, t_v, p_v, sd)


def test_bad_trajectory_and_correlation_time_raise(traj) -> None:
    with pytest.raises(ValueError, match=r"mean_mm must have shape \(501, 3\)"):
        GaussianTrajectory(t_s=traj.t_s, mean_mm=traj.mean_mm[:, :2], cov_mm2=traj.cov_mm2)
    with pytest.raises(ValueError, match=r"t_s must increase strictly"):
        GaussianTrajectory(t_s=traj.t_s[::-1], mean_mm=traj.mean_mm, cov_mm2=traj.cov_mm2)
    with pytest.raises(ValueError, match=r"must have t_s \(m,\), mean_mm"):
        condition_on_via_points(object(), [1.0], [[0, 0, 0]], 1.0)
    with pytest.raises(ValueError, match=r"correlation_time_s must be finite and at least 3 grid samples"):
        condition_on_via_points(traj, [1.0], [traj.mean_mm[50]], 1.0, correlation_time_s=0.02)


def test_near_coincident_conflicting_via_points_raise(traj) -> None:
    t = traj.t_s
    # 0.04 s apart (the correlation time is 1 s) and 6 mm apart in their corrections
    p_v = traj.mean_mm[[200, 202]] + np.array([[3.0, 0, 0], [-3.0, 0, 0]])
    with pytest.raises(ValueError, match=r"via-points 0 \(t = 4 s\) and 1 \(t = 4.04 s\) conflict"):
        condition_on_via_points(traj, t[[200, 202]], p_v, 0.5, correlation_time_s=1.0)
    # coincident and agreeing: fine, passes through the point
    same = traj.mean_mm[[200, 200]] + np.array([[3.0, 0, 0], [3.0, 0, 0]])
    mean, _ = condition_on_via_points(traj, t[[200, 200]], same, 0.5, correlation_time_s=1.0)
    np.testing.assert_allclose(mean[200], same[0], atol=1e-6)
    # coincident and conflicting
    with pytest.raises(ValueError, match=r"conflict"):
        condition_on_via_points(traj, t[[200, 200]], p_v, 0.5, correlation_time_s=1.0)


def test_a_zero_tube_and_times_off_an_end_by_rounding(traj) -> None:
    flat = GaussianTrajectory(t_s=traj.t_s, mean_mm=traj.mean_mm, cov_mm2=np.zeros_like(traj.cov_mm2))
    end = traj.t_s[-1] * (1 + 1e-12)  # off the end by rounding only: taken as the end
    p_v = traj.mean_mm[[0, -1]] + np.array([[1.0, 0, 0], [0, 2.0, 0]])
    mean, cov = condition_on_via_points(flat, [0.0, end], p_v, 0.5, correlation_time_s=1.0)
    np.testing.assert_allclose(mean[[0, -1]], p_v, atol=1e-9)
    np.testing.assert_array_equal(cov, 0.0)  # nothing to narrow
    with pytest.raises(ValueError, match="outside the trajectory's time range"):
        condition_on_via_points(flat, [traj.t_s[-1] + 1e-6], p_v[:1], 0.5)
