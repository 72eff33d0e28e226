"""Point registration (eq. 5): exact recovery, FRE, Fitzpatrick's TRE against Monte Carlo, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from study.calibration import expected_tre_mm, register_points
from study.geometry import random_transforms, transform_points


def test_noise_free_registration_recovers_the_transform_to_1e_9():
    rng = np.random.default_rng(0)
    for a2b in random_transforms(5, rng, translation_scale=800.0):
        p = rng.uniform(-150, 150, size=(8, 3))
        r = register_points(p, transform_points(a2b, p))
        np.testing.assert_allclose(r.a2b, a2b, atol=1e-9)
        assert r.fre_mm < 1e-9


def test_fre_is_the_rms_of_residual_distances_and_rotation_is_proper():
    rng = np.random.default_rng(1)
    p = rng.uniform(-100, 100, size=(6, 3))
    p[:, 2] *= 0.01  # nearly planar: where an unguarded SVD can return a reflection
    q = p + rng.normal(scale=20.0, size=p.shape)
    r = register_points(p, q)
    d = np.linalg.norm(q - transform_points(r.a2b, p), axis=1)
    assert r.fre_mm == pytest.approx(np.sqrt(np.mean(d**2)))
    assert np.linalg.det(r.a2b[:3, :3]) == pytest.approx(1.0)


def test_tre_formula_matches_monte_carlo():
    rng = np.random.default_rng(2)
    fid = np.array([[0, 0, 0], [120, 0, 10], [0, 90, -20], [100, 80, 30], [50, 40, 80.0]])
    target = np.array([200.0, 150.0, -50.0])
    fle = 1.0
    sq = []
    for _ in range(3000):
        r = register_points(fid, fid + rng.normal(scale=fle / np.sqrt(3), size=fid.shape))
        sq.append(np.sum((transform_points(r.a2b, target) - target) ** 2))
    assert np.sqrt(np.mean(sq)) == pytest.approx(expected_tre_mm(fid, target, fle_mm=fle), rel=0.1)


def test_fle_estimate_from_fre_and_tre_method():
    rng = np.random.default_rng(3)
    fid = rng.uniform(-100, 100, size=(8, 3))
    r = register_points(fid, fid + rng.normal(scale=1.0, size=fid.shape))
    assert r.fle_mm == pytest.approx(r.fre_mm * np.sqrt(8 / 6))
    assert r.tre_mm(np.zeros(3)) == pytest.approx(expected_tre_mm(fid, np.zeros(3), fle_mm=r.fle_mm))


def test_fewer_than_three_points():
    p = np.array([[0, 0, 0], [1, 0, 0.0]])
    with pytest.raises(ValueError, match="got 2 point pairs, need at least 3 non-collinear"):
        register_points(p, p)


def test_collinear_points():
    p = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear.*at least 3 non-collinear points"):
        register_points(p, p + 1.0)


def test_shape_mismatch_and_nan():
    p = np.random.default_rng(0).normal(size=(5, 3))
    with pytest.raises(ValueError, match="pass paired rows"):
        register_points(p, p[:4])
    q = p.copy()
    q[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        register_points(p, q)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        register_points(p[:, :2], p[:, :2])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 12))
def test_registration_properties(seed, n):
    rng = np.random.default_rng(seed)
    a2b = random_transforms(1, rng, translation_scale=500.0)[0]
    p = rng.uniform(-200, 200, size=(n, 3))
    q = transform_points(a2b, p) + rng.normal(scale=1.0, size=p.shape)
    forward, backward = register_points(p, q), register_points(q, p)
    # swapping the point sets inverts the transform; the FRE is the same both ways
    np.testing.assert_allclose(forward.a2b @ backward.a2b, np.eye(4), atol=1e-6)
    assert forward.fre_mm == pytest.approx(backward.fre_mm, rel=1e-6)
    assert np.linalg.det(forward.a2b[:3, :3]) == pytest.approx(1.0)
    # the least-squares optimum: no small rotation or shift lowers the cost
    cost = np.sum((q - transform_points(forward.a2b, p)) ** 2)
    for _ in range(5):
        d = np.eye(4)
        d[:3, :3] = Rotation.from_rotvec(rng.normal(scale=1e-3, size=3)).as_matrix()
        d[:3, 3] = rng.normal(scale=1e-2, size=3)
        assert np.sum((q - transform_points(d @ forward.a2b, p)) ** 2) >= cost - 1e-9
