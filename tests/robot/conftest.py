"""Shared fixtures of the robot tests: the protocol, the arm, a realistic learned trajectory."""

from __future__ import annotations

import numpy as np
import pytest

from study.protocol import load_protocol
from study.robot import LWR4


def contour_trajectory(proto, speed_mm_s: float = 10.0, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """The protocol's contour traced at a mean ``speed_mm_s`` with a minimum-jerk time law.

    Returns t_s (n,) and X_d (n, 3) mm, like a gmr.tsv.
    """
    c = proto.contour.sample(400)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    tau = np.linspace(0.0, 1.0, n)
    s = (10 * tau**3 - 15 * tau**4 + 6 * tau**5) * arc[-1]
    X = np.column_stack([np.interp(s, arc, c[:, k]) for k in range(3)])
    duration = arc[-1] / speed_mm_s  # mean speed; a minimum-jerk law peaks at 1.875x that
    return tau * duration, X


@pytest.fixture(scope="session")
def proto():
    return load_protocol()


@pytest.fixture(scope="session")
def robot(proto) -> LWR4:
    return LWR4(proto.tool.shaft_length_mm / 1000.0)


@pytest.fixture(scope="session")
def trajectory():
    """The :func:`contour_trajectory` factory (test modules cannot import conftest under importlib mode)."""
    return contour_trajectory
