"""filtered_length against known arc lengths across rate and noise, the never-bridge rule, short pieces,
and rate_noise_table."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import butter, sosfiltfilt
from scipy.spatial.transform import Rotation

from analysis.metrics import (
    FILTER_CUTOFF_HZ,
    FILTER_ORDER,
    FILTER_RATE_HZ,
    demo_metrics,
    filtered_length,
    rate_noise_table,
    trajectory_length,
)

RADIUS_MM = 15.0
SPEED_MM_S = 10.0


def circle(t: np.ndarray) -> np.ndarray:
    """A circle of radius 15 mm in a tilted plane, traced at 10 mm/s: its length is 10 mm/s x time."""
    w = SPEED_MM_S / RADIUS_MM
    flat = np.column_stack([RADIUS_MM * np.cos(w * t), RADIUS_MM * np.sin(w * t), np.zeros_like(t)])
    out: np.ndarray = flat @ Rotation.from_euler("xy", [30, 20], degrees=True).as_matrix().T + [5.0, -3.0, 40.0]
    return out


def tremor(t: np.ndarray, rms_mm: float, seed: int) -> np.ndarray:
    """Tremor-like motion: 24 sinusoids per axis with random frequency in 8-12 Hz and random phase
    (a continuous-time signal, so every rate samples the same tremor); 3D RMS ``rms_mm``."""
    rng = np.random.default_rng(seed)
    f = rng.uniform(8.0, 12.0, size=(24, 3))
    ph = rng.uniform(0, 2 * np.pi, size=(24, 3))
    amp = rms_mm / math.sqrt(3) * math.sqrt(2 / 24)
    out: np.ndarray = (amp * np.sin(2 * np.pi * f[None] * t[:, None, None] + ph[None])).sum(axis=1)
    return out


@pytest.mark.parametrize("rate_hz", [20.0, 60.0, 200.0])
@pytest.mark.parametrize("noise_mm", [0.0, 0.1, 0.25])
def test_filtered_length_of_a_circle_within_3_percent(rate_hz, noise_mm):
    period_s = 2 * math.pi * RADIUS_MM / SPEED_MM_S  # one full turn, 9.42 s
    t = np.arange(int(period_s * rate_hz) + 1) / rate_hz
    true_mm = SPEED_MM_S * t[-1]
    rng = np.random.default_rng([int(rate_hz), int(noise_mm * 100)])
    p = circle(t) + tremor(t, 0.15, seed=3) + rng.normal(0.0, noise_mm, size=(len(t), 3))
    assert filtered_length(t, p) == pytest.approx(true_mm, rel=0.03)
    if noise_mm == 0.25 and rate_hz >= 60:
        # eq. (16) on the same samples is far off: the test above is not passing by accident
        assert trajectory_length(p) > 1.5 * true_mm


def test_filtered_length_of_a_noise_free_circle_is_close_to_exact():
    t = np.arange(0, 9.0, 0.01)
    assert filtered_length(t, circle(t)) == pytest.approx(SPEED_MM_S * t[-1], rel=2e-3)


def line(t: np.ndarray) -> np.ndarray:
    return np.column_stack([10.0 * t, 2.0 * t, np.full_like(t, 7.0)])


def test_a_gap_is_never_bridged():
    # a straight line at |v| = sqrt(104) mm/s for 10 s at 20 Hz; the middle (4 s < t < 6 s) hidden
    t = np.arange(201) / 20.0
    p = line(t)
    speed = math.hypot(10.0, 2.0)
    hidden = (t > 4.0) & (t < 6.0)
    visible = 4.0 * speed + 4.0 * speed  # pieces 0-4 s and 6-10 s
    bridged = 10.0 * speed
    p_nan = p.copy()
    p_nan[hidden] = np.nan
    for pts, mask in ((p, ~hidden), (p_nan, None), (p_nan, ~hidden)):
        assert filtered_length(t, pts, mask) == pytest.approx(visible, rel=1e-4)
    assert abs(filtered_length(t, p) - bridged) < 1e-3 * bridged  # the same line with nothing hidden


def test_a_gap_in_a_curve_is_not_bridged_either():
    # the circle with a quarter hidden: the pieces' arc lengths, not the chord across the gap
    t = np.arange(0, 9.0, 1 / 20)
    hidden = (t > 3.0) & (t < 5.0)
    p = circle(t)
    first = t[t <= 3.0][-1] - t[0]
    second = t[-1] - t[t >= 5.0][0]
    assert filtered_length(t, p, ~hidden) == pytest.approx(SPEED_MM_S * (first + second), rel=3e-3)


def test_one_valid_sample_is_an_error():
    t = np.arange(5.0)
    valid = np.array([0, 0, 1, 0, 0], dtype=bool)
    with pytest.raises(ValueError, match="at least 2 valid samples, got 1 of 5"):
        filtered_length(t, line(t), valid)


def test_short_pieces_by_hand():
    # two valid samples, a hole, one valid sample, a hole, a long straight piece
    t = np.arange(40) * 0.05
    p = line(t)
    valid = np.ones(40, dtype=bool)
    valid[[2, 4]] = False  # pieces: samples 0-1 (2 samples), 3 (1 sample), 5-39 (35 samples, 1.7 s)
    speed = math.hypot(10.0, 2.0)
    expected = speed * 0.05 + 0.0 + speed * (t[39] - t[5])  # two-sample piece: the distance between them
    assert filtered_length(t, p, valid) == pytest.approx(expected, rel=1e-4)


def test_a_piece_shorter_than_one_cutoff_period_is_its_fitted_chord():
    # 6 samples over 0.25 s (< 1 / 2.5 Hz): the chord of the least-squares line, not the noisy polyline
    t = np.arange(6) * 0.05
    assert t[-1] < 1 / FILTER_CUTOFF_HZ
    jitter = np.array([[0.3, 0, 0], [-0.3, 0, 0], [0.3, 0, 0], [-0.3, 0, 0], [0.3, 0, 0], [-0.3, 0, 0]])
    p = line(t) + jitter
    # hand computation: x = 10 t + zig-zag; the least-squares slope of the zig-zag over t = 0..0.25 s
    tc = t - t.mean()
    slope_x = 10.0 + float(tc @ jitter[:, 0]) / float(tc @ tc)
    expected = math.hypot(slope_x, 2.0) * t[-1]
    assert filtered_length(t, p) == pytest.approx(expected, rel=1e-12)
    assert filtered_length(t, p) < trajectory_length(p)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"cutoff_hz": 60.0}, "0 < cutoff_hz < rate_hz / 2"),
        ({"cutoff_hz": 0.0}, "0 < cutoff_hz < rate_hz / 2"),
        ({"rate_hz": float("nan")}, "0 < cutoff_hz < rate_hz / 2"),
        ({"order": 0}, "order must be a positive integer"),
        ({"order": 1.5}, "order must be a positive integer"),
    ],
)
def test_bad_filter_parameters(kwargs, match):
    t = np.arange(10.0)
    with pytest.raises(ValueError, match=match):
        filtered_length(t, line(t), **kwargs)


def test_demo_metrics_carries_the_filtered_length():
    t = np.arange(0, 9.0, 0.05)
    valid = np.ones(len(t), dtype=bool)
    valid[50:60] = False
    m = demo_metrics(t, circle(t), valid)
    assert m.L_tra_filtered_mm == filtered_length(t, circle(t), valid)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), shift_s=st.floats(-100.0, 100.0))
def test_filtered_length_invariant_under_rigid_motion_and_time_shift(seed, shift_s):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.03, 0.07, 120))  # jittered ~20 Hz
    p = np.cumsum(rng.normal(size=(120, 3)), axis=0)
    valid = rng.random(120) > 0.1
    R = Rotation.random(random_state=seed).as_matrix()
    q = p @ R.T + rng.normal(size=3) * 100
    ref = filtered_length(t, p, valid)
    assert filtered_length(t + shift_s, q, valid) == pytest.approx(ref, rel=1e-7, abs=1e-9)


def test_rate_noise_table_meets_the_target():
    df = rate_noise_table()
    assert list(df.columns) == ["rate_hz", "noise_mm", "L_tra_raw_pct", "L_tra_filtered_pct"]
    assert sorted(zip(df.rate_hz, df.noise_mm)) == sorted((r, n) for r in (20.0, 60.0, 200.0) for n in (0, 0.1, 0.25))
    assert (df.L_tra_filtered_pct - 100).abs().max() < 3.0
    assert np.ptp(df.L_tra_filtered_pct) < 3.0
    assert np.ptp(df.L_tra_raw_pct) > 20.0  # raw eq. (16) moves with rate and noise
    # the noise-free 200 Hz cell: raw L_tra counts the tremor, the filtered length does not
    cell = df[(df.rate_hz == 200.0) & (df.noise_mm == 0.0)].iloc[0]
    assert cell.L_tra_raw_pct > 105.0 and abs(cell.L_tra_filtered_pct - 100.0) < 0.5
    assert rate_noise_table().equals(df)  # fixed seed: the same table every time


def scipy_filtered_length(t: np.ndarray, p: np.ndarray, ok: np.ndarray) -> float:
    """The documented steps with scipy's own calls: runs of valid samples, resampled, sosfiltfilt, eq. (16)."""
    edges = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
    total = 0.0
    for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
        tt, pp = t[a:b], p[a:b]
        span = float(tt[-1] - tt[0]) if len(tt) > 1 else 0.0
        if len(tt) < 2 or span * FILTER_CUTOFF_HZ < 1.0:
            total += filtered_length(tt, pp) if len(tt) > 1 else 0.0  # short runs: the chord, tested above
            continue
        n = int(round(span * FILTER_RATE_HZ)) + 1
        grid = np.linspace(tt[0], tt[-1], n)
        q = np.column_stack([np.interp(grid, tt, pp[:, k]) for k in range(3)])
        sos = butter(FILTER_ORDER, FILTER_CUTOFF_HZ, btype="low", fs=(n - 1) / span, output="sos")
        pad = min(n - 1, int(np.ceil(FILTER_RATE_HZ / FILTER_CUTOFF_HZ)))
        q = sosfiltfilt(sos, q, axis=0, padtype="odd", padlen=pad)
        total += float(np.sum(np.linalg.norm(np.diff(q, axis=0), axis=1)))
    return total


@pytest.mark.parametrize("rate_hz", [20.0, 60.0, 1000.0])
def test_filtered_length_equals_scipy_sosfiltfilt_to_the_bit(rate_hz):
    # jittered clocks (a new filter for every run) and repeated runs of one length (the cached filter)
    rng = np.random.default_rng(int(rate_hz))
    for _ in range(5):
        n = int(rate_hz * rng.uniform(2.0, 6.0))
        t = np.cumsum(rng.uniform(0.9, 1.1, n)) / rate_hz
        p = circle(t) + rng.normal(0.0, 0.2, (n, 3))
        ok = rng.random(n) > 0.03
        assert filtered_length(t, p, ok) == scipy_filtered_length(t, p, ok)
        assert filtered_length(t, p, ok) == filtered_length(t, p, ok)  # the cache returns what it designed
        t_exact = np.arange(n) / rate_hz
        assert filtered_length(t_exact, p, ok) == scipy_filtered_length(t_exact, p, ok)
