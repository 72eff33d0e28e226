"""The closed-form rotation -> quaternion (one matrix per device cycle) against the scipy-based conversion."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from study.geometry import matrix_from_quaternion, quaternion_from_matrix, quaternion_from_rotation


def test_matches_geometry_on_random_rotations():
    R = Rotation.random(5000, random_state=3).as_matrix()
    mine = np.array([quaternion_from_rotation(r) for r in R])
    np.testing.assert_allclose(mine, quaternion_from_matrix(R), atol=1e-12)
    assert np.all(mine[:, 0] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(mine, axis=1), 1.0, atol=1e-14)


@pytest.mark.parametrize(
    ("R", "expected"),
    [
        (np.eye(3), (1.0, 0.0, 0.0, 0.0)),
        (np.diag([1.0, -1.0, -1.0]), (0.0, 1.0, 0.0, 0.0)),  # half turns: w = 0, the axis positive
        (np.diag([-1.0, 1.0, -1.0]), (0.0, 0.0, 1.0, 0.0)),
        (np.diag([-1.0, -1.0, 1.0]), (0.0, 0.0, 0.0, 1.0)),
        (
            np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
            (np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)),
        ),  # +90 deg about z
    ],
)
def test_hand_computed_cases(R, expected):
    np.testing.assert_allclose(quaternion_from_rotation(R), expected, atol=1e-15)
    np.testing.assert_allclose(quaternion_from_rotation(R), quaternion_from_matrix(R), atol=1e-15)


@settings(max_examples=300, deadline=None)
@given(
    axis=st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda a: np.linalg.norm(a) > 1e-3),
    angle=st.floats(np.pi - 1e-6, np.pi),
)
def test_near_half_turns_round_trip(axis, angle):
    """Near 180 degrees (trace -> -1) the largest-diagonal branches keep full accuracy."""
    a = np.asarray(axis) / np.linalg.norm(axis)
    R = Rotation.from_rotvec(a * angle).as_matrix()
    q = np.array(quaternion_from_rotation(R))
    assert q[0] >= 0.0
    np.testing.assert_allclose(matrix_from_quaternion(q), R, atol=1e-12)
