"""Shared fixtures of the AR tests: the paper's protocol, the simulated rig's ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from study.ar.feasibility import FeasibilityLimits, RcmEvaluator
from study.ar.messages import HeadsetFrames
from study.protocol import load_protocol
from study.sim.rig import SimulatedRig, stylus_pose_from_tip


@pytest.fixture(scope="session")
def proto():
    return load_protocol()


@pytest.fixture(scope="session")
def rig():
    return SimulatedRig.default()


@pytest.fixture
def evaluator(proto, rig):
    return RcmEvaluator(FeasibilityLimits.from_protocol(proto), rig.tracker2base, rig.tip_in_stylus_mm)


@pytest.fixture(scope="session")
def headset_frames(proto, rig):
    return HeadsetFrames(rig.tracker2base, rig.tracker2headset, proto.rcm.point_mm)


def _aimed_pose(tip_mm, rcm_mm, rig, tilt_deg=0.0):
    """The probe marker pose with the tip at ``tip_mm`` and the shaft aimed at the RCM (tilted by ``tilt_deg``)."""
    tip_mm = np.asarray(tip_mm, dtype=float)
    d = np.asarray(rcm_mm, dtype=float) - tip_mm
    d /= np.linalg.norm(d)
    if tilt_deg:
        perp = np.cross(d, [1.0, 0.0, 0.0])
        perp /= np.linalg.norm(perp)
        a = np.radians(tilt_deg)
        d = np.cos(a) * d + np.sin(a) * perp
    return stylus_pose_from_tip(tip_mm, d, rig)


@pytest.fixture(scope="session")
def aim(rig):
    """``aim(tip_mm, rcm_mm, tilt_deg=0)`` -> stylus2tracker on the simulated rig."""
    return lambda tip_mm, rcm_mm, tilt_deg=0.0: _aimed_pose(tip_mm, rcm_mm, rig, tilt_deg)
