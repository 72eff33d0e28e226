"""Rigid-transform helpers: properties on seeded random poses and validation messages."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from study import geometry as g

RNG_SEED = 20261214


@pytest.fixture
def poses():
    return g.random_transforms(200, np.random.default_rng(RNG_SEED), translation_scale=500.0)


def test_inverse_composes_to_identity(poses):
    inv = g.invert(poses)
    np.testing.assert_allclose(poses @ inv, np.broadcast_to(np.eye(4), poses.shape), atol=1e-12)
    np.testing.assert_allclose(inv @ poses, np.broadcast_to(np.eye(4), poses.shape), atol=1e-12)
    # against numpy's general inverse, an independent computation
    np.testing.assert_allclose(inv, np.linalg.inv(poses), atol=1e-9)


def test_compose_follows_a2b_naming(poses):
    a2b, b2c, c2d = poses[0], poses[1], poses[2]
    a2d = g.compose(c2d, b2c, a2b)
    p_in_a = np.array([12.0, -4.5, 300.0])
    step = g.transform_points(c2d, g.transform_points(b2c, g.transform_points(a2b, p_in_a)))
    np.testing.assert_allclose(g.transform_points(a2d, p_in_a), step, atol=1e-9)
    # associativity and inverse of a product
    np.testing.assert_allclose(g.invert(a2d), g.compose(g.invert(a2b), g.invert(b2c), g.invert(c2d)), atol=1e-9)


def test_transform_points_broadcasts(poses):
    pts = np.random.default_rng(1).normal(size=(200, 3))
    out = g.transform_points(poses, pts)
    for i in (0, 57, 199):
        np.testing.assert_allclose(out[i], poses[i, :3, :3] @ pts[i] + poses[i, :3, 3])


def test_quaternion_scalar_first_round_trip(poses):
    q = g.quaternion_from_matrix(poses[:, :3, :3])
    assert q.shape == (200, 4)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)
    np.testing.assert_allclose(g.matrix_from_quaternion(q), poses[:, :3, :3], atol=1e-12)


def test_quaternion_order_against_hand_computation():
    # 90 degrees about z: (w, x, y, z) = (cos 45, 0, 0, sin 45)
    q = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    R = g.matrix_from_quaternion(q)
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    # scipy's scalar-last reading of the same numbers would be a different rotation
    assert not np.allclose(Rotation.from_quat(q).as_matrix(), R)


def test_pq_round_trip(poses):
    np.testing.assert_allclose(g.transform_from_pq(g.pq_from_transform(poses)), poses, atol=1e-12)


def test_rotation_angle():
    R = Rotation.from_rotvec([0.0, 0.0, np.radians(30.0)]).as_matrix()
    assert g.rotation_angle_deg(R) == pytest.approx(30.0)


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        (np.eye(3), r"shape \(4, 4\)"),
        (np.diag([1.0, 1.0, 1.0, 2.0]), "bottom row 0 0 0 1"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "orthonormal"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), r"proper rotation \(det \+1\)"),
        (np.full((4, 4), np.nan), "finite"),
    ],
)
def test_check_transform_names_shape_and_property(matrix, message):
    with pytest.raises(ValueError, match=message):
        g.check_transform(matrix, name="tool2tracker")


def test_check_transforms_names_the_index(poses):
    bad = poses.copy()
    bad[3, :3, :3] *= 1.01
    with pytest.raises(ValueError, match=r"poses\[3\] rotation block"):
        g.check_transforms(bad, name="poses")


def test_zero_quaternion_rejected():
    with pytest.raises(ValueError, match="non-zero quaternion"):
        g.matrix_from_quaternion([0.0, 0.0, 0.0, 0.0])
