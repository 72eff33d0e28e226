"""Simulated pose sources: pre-sampled tracker frames played back as a device would hand them out.

A :class:`ReplaySource` is a :class:`~study.devices.base.PoseSource` like the Polaris driver, so the
recording pipeline (:mod:`study.recording`) records it the same way: paced (``speed``, on the
pipeline's wall clock) or unpaced (on its lock-step clock, every frame solved, as fast as it goes).
:func:`simulated_probe_frames` samples a simulated participant's demonstration
(:class:`~study.sim.participant.DemoMotion`) at the tracker's rate with the tracker's noise and turns
each sample into the probe-marker pose the tracker would report on the simulated rig.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from study.ar.stage import ArCalibration
from study.devices.base import FrameStatus, PoseFrame, SourceExhausted
from study.errors import DeviceError
from study.sim.participant import DemoMotion
from study.sim.rig import SimulatedRig, stylus_pose_from_tip

__all__ = ["ReplaySource", "frames_from_motion", "rig_calibration", "simulated_probe_frames"]


class ReplaySource:
    """Plays back a sequence of device frames; after the last one :meth:`read` raises :class:`SourceExhausted`.

    Each frame is re-stamped with the host's monotonic time when it is handed out, as a driver would
    stamp reception.

    Parameters
    ----------
    frames : sequence of list of PoseFrame
        One list (one record per tool) per device frame.
    rate_hz : float
        The device's frame rate (``t_s`` follows it).
    speed : float or None
        Play back at ``speed`` times real time (1.0: the device's pace); None: unpaced, each frame
        handed out as soon as it is asked for (a lock-step clock).
    restamp : bool
        Stamp ``host_time_s`` with the host's clock when a frame is handed out (False: keep the
        frames' own times, e.g. a scenario's clock).
    """

    def __init__(
        self,
        frames: Sequence[list[PoseFrame]],
        rate_hz: float,
        *,
        speed: float | None = 1.0,
        restamp: bool = True,
        name: str = "replay",
    ) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz: expected > 0, got {rate_hz}")
        if speed is not None and not speed > 0:
            raise ValueError(f"speed: expected > 0 or None (unpaced), got {speed}")
        self._frames = list(frames)
        self.rate_hz = float(rate_hz)
        self.speed = speed
        self.restamp = restamp
        self.name = name
        self._i = 0
        self._next_t: float | None = None
        self._open = False

    @property
    def connected(self) -> bool:
        return self._open

    @property
    def description(self) -> str:
        return f"{self.name} ({len(self._frames)} frames at {self.rate_hz:g} Hz)"

    def connect(self) -> None:
        self._open = True
        self._next_t = time.monotonic()

    def read(self, timeout_s: float = 1.0) -> list[PoseFrame]:
        if not self._open:
            raise DeviceError(f"{self.name}: not connected; call connect() first")
        if self._i >= len(self._frames):
            raise SourceExhausted(f"the end of the {self.name} ({len(self._frames)} frames)")
        if self.speed is not None:
            assert self._next_t is not None
            delay = self._next_t - time.monotonic()
            if delay > timeout_s:
                raise DeviceError(f"{self.name}: no frame within {timeout_s} s")
            if delay > 0:
                time.sleep(delay)
            self._next_t += 1.0 / (self.rate_hz * self.speed)
        now = time.monotonic()
        out = [
            PoseFrame(
                f.frame_number,
                now if self.restamp else f.host_time_s,
                f.tool_id,
                f.pose_mm,
                f.quality,
                f.status,
                f.device_time_s,
                f.joints_rad,
            )
            for f in self._frames[self._i]
        ]
        self._i += 1
        return out

    def close(self) -> None:
        self._open = False


def frames_from_motion(
    tip_in_base_mm: np.ndarray,
    shaft_dir_in_base: np.ndarray,
    stylus_pose: Callable[[np.ndarray, np.ndarray], np.ndarray],
    *,
    first_frame: int = 1,
    quality_mm: float = 0.1,
    missing: np.ndarray | None = None,
    tool_id: str = "probe",
) -> list[list[PoseFrame]]:
    """Probe frames for a sampled motion (e.g. a simulated participant resampled at the tracker rate).

    Parameters
    ----------
    tip_in_base_mm, shaft_dir_in_base : ndarray, shape (n, 3)
    stylus_pose : callable
        ``(tips (n, 3), dirs (n, 3)) -> stylus2tracker (n, 4, 4)``, e.g.
        ``lambda p, d: stylus_pose_from_tip(p, d, rig)``.
    missing : ndarray of bool, shape (n,), optional
        Frames in which the probe is occluded (reported MISSING).
    """
    poses = np.asarray(stylus_pose(np.asarray(tip_in_base_mm, float), np.asarray(shaft_dir_in_base, float)))
    n = len(poses)
    missing = np.zeros(n, dtype=bool) if missing is None else np.asarray(missing, dtype=bool)
    out = []
    for i in range(n):
        if missing[i]:
            f = PoseFrame(first_frame + i, 0.0, tool_id, None, float("nan"), FrameStatus.MISSING)
        else:
            f = PoseFrame(first_frame + i, 0.0, tool_id, poses[i], quality_mm, FrameStatus.OK)
        out.append([f])
    return out


def simulated_probe_frames(
    motion: DemoMotion,
    rig: SimulatedRig,
    rate_hz: float,
    rng: np.random.Generator,
    *,
    noise_rms_mm: float = 0.25,
    first_frame: int = 1,
    occlusion: bool = False,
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
        For the measurement noise (isotropic, ``noise_rms_mm`` is the 3-D RMS).
    occlusion : bool
        Report the probe MISSING where the person's hand hides its markers (``motion.occluded_at``).
    """
    if rate_hz <= 0:
        raise ValueError(f"rate_hz: expected > 0, got {rate_hz}")
    t = np.arange(0.0, motion.duration_s, 1.0 / rate_hz)
    tip, shaft = motion.at(t)
    tip = tip + rng.normal(scale=noise_rms_mm / np.sqrt(3.0), size=tip.shape)
    return frames_from_motion(
        tip,
        shaft,
        lambda p, d: stylus_pose_from_tip(p, d, rig),
        first_frame=first_frame,
        quality_mm=0.6 * noise_rms_mm,
        missing=motion.occluded_at(t) if occlusion else None,
    )


def rig_calibration(rig: SimulatedRig) -> ArCalibration:
    """The ground truth of a simulated rig as the AR stage's calibration (marked as such in sidecars)."""
    return ArCalibration(rig.tracker2base, rig.tip_in_stylus_mm, rig.tracker2headset, "ground truth (simulated)")
