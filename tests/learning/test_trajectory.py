"""learn_trajectory: the whole pipeline on demos with a known ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from study.learning import learn_trajectory


def known_curve(phase: np.ndarray) -> np.ndarray:
    """The ground-truth path, mm, as a function of phase in [0, 1]."""
    a = 1.6 * np.pi * phase
    return np.column_stack([-334.3 + 25 * np.cos(a), 523.5 + 20 * np.sin(a), 102.5 + 0.8 * np.sin(3 * a)])


def noisy_demos(rng: np.random.Generator, n_demos: int = 6, noise_mm: float = 0.5, rate_hz: float = 100.0):
    demos = []
    for _ in range(n_demos):
        duration = rng.uniform(15.0, 25.0)  # different durations and speeds
        t = np.arange(0.0, duration, 1.0 / rate_hz)
        p = known_curve(t / t[-1]) + rng.normal(scale=noise_mm, size=(t.size, 3))
        demos.append(np.column_stack([t + rng.uniform(0, 2), p]))  # and different start times
    return demos


def test_returns_the_known_curve_within_the_noise() -> None:
    rng = np.random.default_rng(0)
    demos = noisy_demos(rng)
    model = learn_trajectory(demos, n_components=12)
    mean_duration = np.mean([d[-1, 0] - d[0, 0] for d in demos])
    assert model.t_s[0] == 0.0 and model.t_s[-1] == pytest.approx(mean_duration)
    assert model.mean_mm.shape == (model.t_s.size, 3) and model.cov_mm2.shape == (model.t_s.size, 3, 3)
    truth = known_curve(model.t_s / model.t_s[-1])
    err = np.linalg.norm(model.mean_mm - truth, axis=1)
    # noise 0.5 mm per axis: the error of the learned mean stays a fraction of one sample's 0.87 mm
    assert np.median(err) < 0.3 and err.max() < 1.0
    # the tube is about the noise: 1 sigma per axis near 0.5 mm (plus the curve's bending within a component)
    assert 0.35 < np.median(model.std_mm) < 0.9
    assert np.all(np.linalg.eigvalsh(model.cov_mm2) > 0)


def test_bic_chooses_and_keeps_the_curve() -> None:
    model = learn_trajectory(noisy_demos(np.random.default_rng(1)), k_range=(1, 8))
    assert sorted(model.bic) == list(range(1, 9))
    assert model.n_components == min(model.bic, key=model.bic.get)
    assert model.bic[1] > model.bic[model.n_components]


def test_gaps_are_excluded_not_interpolated() -> None:
    rng = np.random.default_rng(2)
    demos = noisy_demos(rng)
    valid = [np.ones(len(d), dtype=bool) for d in demos]
    # an occlusion in demo 2; its positions are NaN and a wild value that must never be used
    gap = slice(400, 900)
    demos[1][gap, 1:] = np.nan
    demos[1][450, 1:] = 1e6
    valid[1][gap] = False
    model = learn_trajectory(demos, n_components=10, valid=valid, max_samples_per_demo=10_000)
    assert model.n_invalid == (0, 500, 0, 0, 0, 0)
    assert model.n_samples_used[1] == len(demos[1]) - 500
    assert np.all(np.abs(model.mean_mm - known_curve(model.t_s / model.t_s[-1])) < 1.5)
    assert model.durations_s[1] == pytest.approx(demos[1][-1, 0] - demos[1][0, 0])


def test_leading_invalid_samples_do_not_stretch_the_phase() -> None:
    rng = np.random.default_rng(3)
    demos = noisy_demos(rng, n_demos=3)
    valid = [np.ones(len(d), dtype=bool) for d in demos]
    valid[0][:200] = False
    model = learn_trajectory(demos, n_components=6, valid=valid)
    assert model.durations_s[0] == pytest.approx(demos[0][-1, 0] - demos[0][200, 0])


def test_dtw_alignment_runs_and_follows_the_curve() -> None:
    model = learn_trajectory(noisy_demos(np.random.default_rng(4), n_demos=4), n_components=10, align="dtw")
    assert model.align == "dtw" and model.settings["reference_demo"].startswith("demo ")
    d = np.linalg.norm(model.mean_mm[:, None, :] - known_curve(np.linspace(0, 1, 2000))[None], axis=2).min(axis=1)
    assert np.median(d) < 0.4


def test_bad_input_names_the_demo_and_problem() -> None:
    demos = noisy_demos(np.random.default_rng(5), n_demos=3)
    with pytest.raises(ValueError, match="at least 2 demonstrations.*got 1"):
        learn_trajectory(demos[:1])
    short = [demos[0], demos[1][:1]]
    with pytest.raises(ValueError, match="demo 2: has 1 valid sample"):
        learn_trajectory(short)
    nan = [d.copy() for d in demos]
    nan[2][10, 2] = np.nan
    with pytest.raises(ValueError, match="demo b: .*NaN.*row 10.*flag them invalid"):
        learn_trajectory(nan, names=["a", "b", "c"][:1] + ["x", "b"])
    with pytest.raises(ValueError, match="n_components=500 is more than"):
        learn_trajectory(demos, n_components=500, max_samples_per_demo=100)
    with pytest.raises(ValueError, match=r"demo 1: expected shape \(T, 4\)"):
        learn_trajectory([demos[0][:, :3], demos[1]])
    backwards = [demos[0][::-1], demos[1]]
    with pytest.raises(ValueError, match="demo 1: time t_s does not increase"):
        learn_trajectory(backwards)
    with pytest.raises(ValueError, match="align must be one of"):
        learn_trajectory(demos, align="spline")
