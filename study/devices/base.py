"""The device interface every pose source implements, and the frame records it returns.

A real driver and its simulator are separate classes; both satisfy :class:`PoseSource` and return
:class:`PoseFrame` records, so recorders, the live AR loop and the console never know which is which.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Protocol, runtime_checkable

import numpy as np

from study.errors import DeviceError

__all__ = ["CorruptFrameError", "DeviceDegraded", "FrameStatus", "PoseFrame", "PoseSource", "SourceExhausted"]


class CorruptFrameError(DeviceError):
    """One reply from the device failed its integrity check (a CRC): that frame is lost, the link is not.

    Drivers raise a subclass of it (the NDI client's ``CapiCrcError``), so the recording pipeline
    counts lost frames without knowing which device it reads.
    """


class DeviceDegraded(DeviceError):
    """The device still answers but has left the state a recording needs (FRI quality below OK, out of command mode)."""


class SourceExhausted(DeviceError):
    """A source has no more frames (the end of a replay, a scripted participant who finished): a clean end.

    Its message says why, as the recording's ``stop_reason`` after ``"stopped: "``.
    """


class FrameStatus(str, Enum):
    """Per-tool tracking state of one frame (the NDI port states; ``ok`` for a robot frame)."""

    OK = "ok"
    MISSING = "missing"  # occluded: the tool is in the volume but not seen
    DISABLED = "disabled"
    OUT_OF_VOLUME = "out-of-volume"


@dataclass(frozen=True, eq=False)
class PoseFrame:
    """One measurement of one tool (or of the robot flange).

    Attributes
    ----------
    frame_number : int
        The device's own frame counter (NDI frame number, FRI ``sendSeqCount`` unwrapped); a gap
        means dropped frames.
    host_time_s : float
        ``time.monotonic()`` on the host when the frame was received.
    tool_id : str
        Which tool: ``"probe"``, ``"reference"``, ``"flange"``, ...
    pose_mm : ndarray, shape (4, 4), or None
        ``tool2tracker`` (or ``flange2base``) in millimetres; None unless ``status`` is OK.
    quality : float
        Device quality: NDI RMS marker error (mm) or the FRI quality enum value.
    status : FrameStatus
    device_time_s : float or None
        The device's own time stamp if it has one (FRI ``timestamp``).
    joints_rad : ndarray, shape (7,), or None
        Measured joint positions of a robot frame.
    """

    frame_number: int
    host_time_s: float
    tool_id: str
    pose_mm: np.ndarray | None
    quality: float
    status: FrameStatus
    device_time_s: float | None = None
    joints_rad: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.status is FrameStatus.OK and self.pose_mm is not None


@runtime_checkable
class PoseSource(Protocol):
    """What the platform needs of a tracker or a robot to record and stream from it."""

    def connect(self) -> None:
        """Open the device; raise :class:`~study.errors.DeviceError` with a checklist on failure."""

    def read(self, timeout_s: float = 1.0) -> list[PoseFrame]:
        """Block until the next device frame (one record per tool) or raise DeviceError on timeout."""

    def close(self) -> None:
        """Stop streaming and release the device; safe to call twice."""
