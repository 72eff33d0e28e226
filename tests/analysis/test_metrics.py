"""Metrics of eqs. (16)-(17) against hand computations, the invalid-sample rule, and invariances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from analysis.metrics import (
    average_velocity,
    demo_metrics,
    error_summary,
    rcm_error,
    total_time,
    tracking_error,
    trajectory_length,
    valid_time,
)


def square(side: float, per_edge: int) -> np.ndarray:
    corners = np.array([[0, 0, 0], [side, 0, 0], [side, side, 0], [0, side, 0], [0, 0, 0]], dtype=float)
    pts = [corners[0]]
    for a, b in zip(corners[:-1], corners[1:]):
        for f in np.linspace(0, 1, per_edge + 1)[1:]:
            pts.append(a + f * (b - a))
    return np.array(pts)


def test_square_of_known_side_has_length_four_sides():
    p = square(25.0, 7)
    assert trajectory_length(p) == pytest.approx(100.0, abs=1e-12)


def test_straight_line_at_known_speed():
    v = 12.5  # mm/s
    t = np.linspace(0.0, 8.0, 161)
    p = np.column_stack([v * t, np.zeros_like(t), np.full_like(t, 3.0)])
    assert trajectory_length(p) == pytest.approx(100.0)
    assert total_time(t) == pytest.approx(8.0)
    assert average_velocity(p, t) == pytest.approx(v)


def test_gap_of_one_sample_by_hand():
    # samples at 0, 1, 2, 3, 4 s; sample 2 hidden.  Valid segments 0-1 (3 mm, 1 s) and 3-4 (12 mm, 1 s)
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    p = np.array([[0.0, 0, 0], [3, 0, 0], [50, 50, 50], [3, 4, 0], [3, 4, 12]])
    valid = np.array([1, 1, 0, 1, 1], dtype=bool)
    m = demo_metrics(t, p, valid)
    assert m.T_tot_s == 4.0  # the clock runs through the occlusion
    assert m.T_valid_s == 2.0
    assert m.L_tra_mm == 15.0  # 1-2 and 2-3 touch the hidden sample: not counted, not bridged
    assert m.V_avg_mm_s == 15.0 / 4.0
    assert m.V_valid_mm_s == 15.0 / 2.0
    assert (m.n_samples, m.n_invalid, m.n_gaps, m.gap_s) == (5, 1, 1, 2.0)
    assert total_time(t) == 4.0 and valid_time(t, valid) == 2.0
    assert average_velocity(p, t, valid) == 15.0 / 4.0


def test_gap_adds_time_to_t_tot_but_no_length():
    # a line at 10 mm/s sampled at 10 Hz, samples 20..29 occluded (valid = 0, positions NaN).
    # Old rule (before T_tot became t_last - t_first): T_tot was 4.9 s, the valid time; it is 6.0 s now.
    t = np.arange(0, 61) / 10.0
    p = np.column_stack([10.0 * t, np.zeros_like(t), np.zeros_like(t)])
    valid = np.ones(len(t), dtype=bool)
    valid[20:30] = False
    p_nan = p.copy()
    p_nan[~valid] = np.nan
    # valid segments: 0-19 (19 segments) and 30-60 (30 segments), each 1 mm and 0.1 s
    for pts, mask in ((p_nan, None), (p, valid), (p_nan, valid)):
        assert trajectory_length(pts, mask) == pytest.approx(49.0)
        assert total_time(t) == pytest.approx(6.0)
        assert valid_time(t, mask, pts) == pytest.approx(4.9)
        assert average_velocity(pts, t, mask) == pytest.approx(49.0 / 6.0)
    m = demo_metrics(t, p_nan, valid)
    assert m.n_samples == 61 and m.n_invalid == 10
    assert m.invalid_fraction == pytest.approx(10 / 61)
    assert m.n_gaps == 1
    assert (m.T_tot_s, m.T_valid_s) == pytest.approx((6.0, 4.9))
    assert m.gap_s == pytest.approx(m.T_tot_s - m.T_valid_s)  # 11 segments touch the gap
    assert m.V_valid_mm_s == pytest.approx(10.0)  # the speed while the tool was seen
    assert m.V_avg_mm_s == pytest.approx(49.0 / 6.0)
    assert m.L_tra_mm + 11 * 1.0 == pytest.approx(trajectory_length(p))  # the bridge is not counted
    assert m.L_tra_filtered_mm == pytest.approx(49.0, rel=1e-3)  # two straight pieces, 19 + 30 mm


def test_leading_and_trailing_invalid_samples_count_as_gaps():
    # old rule: T_tot 3.5 s (valid segments only); new rule: T_tot = 4.5 - 0 s, T_valid 3.5 s
    t = np.arange(10) * 0.5
    p = np.column_stack([t, t, t])
    valid = np.array([0, 1, 1, 1, 1, 1, 1, 1, 1, 0], dtype=bool)
    m = demo_metrics(t, p, valid)
    assert m.n_gaps == 2
    assert m.T_tot_s == pytest.approx(4.5)
    assert m.T_valid_s == pytest.approx(3.5)
    assert m.L_tra_mm == pytest.approx(7 * 0.5 * math.sqrt(3))


def test_t_tot_ignores_nan_time_stamps():
    assert total_time(np.array([np.nan, 1.0, 2.5, 4.0, np.nan])) == 3.0


def test_tracking_error_hand_computed():
    d = np.array([[0.0, 0, 0], [1, 1, 1], [5, 0, 0]])
    a = np.array([[3.0, 4, 0], [1, 1, 1], [5, 0, 2]])
    np.testing.assert_allclose(tracking_error(d, a), [5.0, 0.0, 2.0])


def test_rcm_offset_of_known_size():
    # the shaft runs along z through (3, 4, *): the RCM at the origin is 5 mm from it
    tip = np.array([[3.0, 4.0, -100.0], [3.0, 4.0, -50.0]])
    axis = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -0.5]])  # any length, either sign
    np.testing.assert_allclose(rcm_error(np.zeros(3), tip, axis), [5.0, 5.0])
    np.testing.assert_allclose(rcm_error(np.zeros(3), tip, np.array([0.0, 0.0, 1.0])), [5.0, 5.0])
    # a shaft through the RCM has no error
    tip2 = np.array([[10.0, -20.0, 30.0]])
    assert rcm_error(np.array([1.0, 2.0, 3.0]), tip2, tip2 - [1.0, 2.0, 3.0])[0] == pytest.approx(0.0, abs=1e-12)


def test_error_summary():
    s = error_summary(np.array([3.0, 4.0, np.nan]))
    assert (s.max_mm, s.mean_mm, s.n) == (4.0, 3.5, 2)
    assert s.rms_mm == pytest.approx(math.sqrt(12.5))


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: trajectory_length(np.zeros((4, 2))), r"shape \(n, 3\)"),
        (lambda: trajectory_length(np.zeros((1, 3))), "at least 2 valid samples"),
        (lambda: total_time(np.array([0.0, 1.0, 0.5])), "must not decrease"),
        (lambda: total_time(np.array([1.0, np.nan])), "at least 2 finite time stamps"),
        (lambda: valid_time(np.arange(3.0), np.array([1, 0, 0])), "at least 2 valid samples"),
        (lambda: valid_time(np.arange(3.0), None, np.zeros((4, 3))), "must match row for row"),
        (lambda: average_velocity(np.zeros((3, 3)), np.zeros(3)), "T_tot is 0"),
        (lambda: demo_metrics(np.arange(3.0), np.zeros((3, 3)), np.array([1, 0, 1])), "no two consecutive valid"),
        (lambda: demo_metrics(np.zeros(3), np.zeros((3, 3))), "T_tot is 0"),
        (lambda: average_velocity(np.zeros((3, 3)), np.arange(4.0)), "must match row for row"),
        (lambda: tracking_error(np.zeros((3, 3)), np.zeros((2, 3))), "same shape"),
        (lambda: rcm_error(np.zeros(2), np.zeros((2, 3)), np.ones((2, 3))), r"rcm_mm: expected shape \(3,\)"),
        (lambda: rcm_error(np.zeros(3), np.ones((2, 3)), np.zeros((2, 3))), "zero vector"),
        (lambda: error_summary(np.array([np.nan])), "no finite"),
    ],
)
def test_bad_input_raises_clear_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


coords = st.floats(-500, 500, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), shift=st.tuples(coords, coords, coords))
def test_metrics_invariant_under_rigid_motion(seed, shift):
    rng = np.random.default_rng(seed)
    n = 50
    t = np.cumsum(rng.uniform(0.01, 0.1, n))
    p = np.cumsum(rng.normal(size=(n, 3)), axis=0) * 5
    valid = rng.random(n) > 0.15
    R = Rotation.random(random_state=seed % (2**32 - 1)).as_matrix()
    q = p @ R.T + np.array(shift)
    if valid.sum() >= 2 and (valid[1:] & valid[:-1]).any():
        assert trajectory_length(q, valid) == pytest.approx(trajectory_length(p, valid), rel=1e-9, abs=1e-9)
        assert valid_time(t, valid) == pytest.approx(valid_time(t, valid, q))
    # eq. (17): both errors are distances, unchanged when the whole scene moves rigidly
    desired = p + rng.normal(size=p.shape)
    rcm = rng.normal(size=3) * 100
    axis = rng.normal(size=(n, 3))
    e_tra = tracking_error(desired, p)
    e_rcm = rcm_error(rcm, p, axis)
    np.testing.assert_allclose(tracking_error(desired @ R.T + shift, q), e_tra, rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(rcm_error(R @ rcm + shift, q, axis @ R.T), e_rcm, rtol=1e-7, atol=1e-7)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.floats(0.1, 10.0))
def test_length_scales_linearly_and_velocity_with_time_scaling(seed, scale):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.01, 0.1, 30))
    p = rng.normal(size=(30, 3)) * 10
    assert trajectory_length(scale * p) == pytest.approx(scale * trajectory_length(p))
    assert average_velocity(p, t * scale) == pytest.approx(average_velocity(p, t) / scale)
