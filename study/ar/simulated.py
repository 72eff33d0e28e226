"""M2 demonstrations on the simulated rig: a simulated participant's probe motion as tracker frames.

For the simulated study (``study demo``) and tests: :func:`simulated_probe_frames` samples a
:class:`~study.sim.participant.DemoMotion` at the tracker's rate, adds the tracker's position noise
(isotropic, ``noise_rms_mm`` is the 3-D RMS) and turns each sample into the probe-marker pose the
tracker would report (``stylus2tracker`` through the rig's ground truth).  Feed the frames to
:func:`study.ar.live.replay_demo` (every frame solved, no pacing) or to a
:class:`~study.ar.live.ReplaySource` (paced, through the live loop's threads).
"""

from __future__ import annotations

import numpy as np

from study.ar.live import frames_from_motion
from study.devices.base import PoseFrame
from study.sim.participant import DemoMotion
from study.sim.rig import SimulatedRig, stylus_pose_from_tip

__all__ = ["simulated_probe_frames"]


def simulated_probe_frames(
    motion: DemoMotion,
    rig: SimulatedRig,
    rate_hz: float,
    rng: np.random.Generator,
    *,
    noise_rms_mm: float = 0.25,
    first_frame: int = 1,
) -> list[list[PoseFrame]]:
    """Tracker frames (one probe record each) of a simulated demonstration.

    Parameters
    ----------
    motion : DemoMotion
        The person's true tip motion and shaft direction in {B}.
    rig : SimulatedRig
        Ground truth that maps {B} to the tracker frame.
    rate_hz : float
        Tracker frame rate.
    rng : numpy.random.Generator
        For the measurement noise.
    noise_rms_mm : float
        3-D RMS of the position noise.
    """
    if rate_hz <= 0:
        raise ValueError(f"rate_hz: expected > 0, got {rate_hz}")
    t = np.arange(0.0, motion.duration_s, 1.0 / rate_hz)
    tip, shaft = motion.at(t)
    tip = tip + rng.normal(scale=noise_rms_mm / np.sqrt(3.0), size=tip.shape)
    return frames_from_motion(
        tip, shaft, lambda p, d: stylus_pose_from_tip(p, d, rig), first_frame=first_frame, quality_mm=0.6 * noise_rms_mm
    )
