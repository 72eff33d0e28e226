"""LabStreamingLayer (pylsl) outlets and inlets for pose frames.

A lab can run the tracker on one PC (the paper's PC-2) and the console on another, and record the
tracker in step with its other LSL streams (eye trackers, physiology): :class:`LslPoseOutlet`
publishes every device frame, :class:`LslPoseSource` is a :class:`~study.devices.base.PoseSource`
over an LSL inlet, so the recording pipeline (:mod:`study.recording`) records from it
unchanged.

Stream layout (one stream per device, ``type = "RigidBody"``, double precision, nominal rate the
tracker's): channel 0 is the device frame number, then 9 channels per tool
``<tool>_status <tool>_quality <tool>_qw <tool>_qx <tool>_qy <tool>_qz <tool>_x_mm <tool>_y_mm <tool>_z_mm``
(``tool2tracker``; status 0 ok, 1 missing, 2 disabled, 3 out of volume; pose ``nan`` unless ok).
The channel labels, units and tool names are in the stream's ``desc`` (XDF conventions), and the
time stamp of a sample is the host reception time of its frame on the LSL clock.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from study.devices.base import FrameStatus, PoseFrame
from study.errors import DeviceError
from study.geometry import matrix_from_quaternion, quaternion_from_matrix

__all__ = ["LSL_STATUS", "LslPoseOutlet", "LslPoseSource", "channel_labels"]

log = logging.getLogger(__name__)

LSL_STATUS = {FrameStatus.OK: 0, FrameStatus.MISSING: 1, FrameStatus.DISABLED: 2, FrameStatus.OUT_OF_VOLUME: 3}
_STATUS_FROM_CODE = {v: k for k, v in LSL_STATUS.items()}
_PER_TOOL = ("status", "quality", "qw", "qx", "qy", "qz", "x_mm", "y_mm", "z_mm")
_UNITS = {
    "status": "code",
    "quality": "mm",
    "qw": "",
    "qx": "",
    "qy": "",
    "qz": "",
    "x_mm": "mm",
    "y_mm": "mm",
    "z_mm": "mm",
}


def channel_labels(tool_ids: Sequence[str]) -> list[str]:
    """``["frame", "probe_status", "probe_quality", ..., "reference_z_mm"]``."""
    return ["frame"] + [f"{tool}_{c}" for tool in tool_ids for c in _PER_TOOL]


def _clock_offset_s() -> float:
    """``lsl_local_clock - time.monotonic`` (0 on Linux, where both are CLOCK_MONOTONIC)."""
    import pylsl

    return pylsl.local_clock() - time.monotonic()


class LslPoseOutlet:
    """Publish pose frames as one LSL stream.

    Parameters
    ----------
    name : str
        Stream name (what an inlet resolves), e.g. ``"polaris"``.
    tool_ids : sequence of str
    rate_hz : float
        Nominal rate (the tracker's).
    source_id : str
        A stable id so that inlets recover after the outlet restarts.
    """

    def __init__(self, name: str, tool_ids: Sequence[str], rate_hz: float, source_id: str | None = None) -> None:
        import pylsl

        self.tool_ids = tuple(tool_ids)
        labels = channel_labels(self.tool_ids)
        info = pylsl.StreamInfo(
            name, "RigidBody", len(labels), float(rate_hz), pylsl.cf_double64, source_id or f"study-{name}"
        )
        desc = info.desc()
        desc.append_child_value("manufacturer", "NDI (via study.devices)")
        desc.append_child_value("tools", ",".join(self.tool_ids))
        desc.append_child_value("frame", "tool2tracker, mm, quaternion scalar first")
        channels = desc.append_child("channels")
        for label in labels:
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", "count" if label == "frame" else _UNITS[label.split("_", 1)[1]])
        self._outlet = pylsl.StreamOutlet(info)
        self._offset = _clock_offset_s()
        self.n_pushed = 0

    def push(self, frames: Sequence[PoseFrame]) -> None:
        """Publish one device frame (one record per tool, any order; missing tools are sent as disabled)."""
        by_tool = {f.tool_id: f for f in frames}
        if not frames:
            return
        sample = [float(frames[0].frame_number)]
        for tool in self.tool_ids:
            f = by_tool.get(tool)
            if f is None:
                sample += [float(LSL_STATUS[FrameStatus.DISABLED]), math.nan] + [math.nan] * 7
                continue
            sample += [float(LSL_STATUS[f.status]), float(f.quality)]
            if f.ok:
                q = quaternion_from_matrix(np.asarray(f.pose_mm)[:3, :3])
                sample += [float(v) for v in q] + [float(v) for v in np.asarray(f.pose_mm)[:3, 3]]
            else:
                sample += [math.nan] * 7
        self._outlet.push_sample(sample, frames[0].host_time_s + self._offset)
        self.n_pushed += 1

    def have_consumers(self) -> bool:
        return bool(self._outlet.have_consumers())

    def close(self) -> None:
        self._outlet = None


class LslPoseSource:
    """A :class:`~study.devices.base.PoseSource` reading pose frames from an LSL stream.

    Parameters
    ----------
    name : str
        The stream name to resolve.
    rate_hz : float, optional
        Default: the stream's nominal rate.
    resolve_timeout_s : float
        How long :meth:`connect` looks for the stream.
    """

    def __init__(self, name: str, *, rate_hz: float | None = None, resolve_timeout_s: float = 5.0) -> None:
        self.name = name
        self._rate = rate_hz
        self.resolve_timeout_s = resolve_timeout_s
        self._inlet: Any = None
        self.tool_ids: tuple[str, ...] = ()
        self.description = f"LSL stream {name!r}"
        self.frames_dropped = 0
        self._last_frame: int | None = None
        self._correction = 0.0
        self._offset = 0.0

    @property
    def connected(self) -> bool:
        return self._inlet is not None

    @property
    def rate_hz(self) -> float:
        return float(self._rate) if self._rate else math.nan

    def connect(self) -> None:
        """Resolve the stream by name and open an inlet.

        Raises
        ------
        DeviceError
            If no stream of that name answers within ``resolve_timeout_s`` (with what to check).
        """
        import pylsl

        if self._inlet is not None:
            return
        found = pylsl.resolve_byprop("name", self.name, 1, self.resolve_timeout_s)
        if not found:
            raise DeviceError(
                f"no LSL stream named {self.name!r} found within {self.resolve_timeout_s:g} s. Check that the "
                "tracker PC is publishing it (study record tracker --publish-lsl NAME), that both PCs are on the "
                "same network, and that the firewall lets LSL's multicast and TCP/UDP ports 16571-16604 through."
            )
        info = found[0]
        inlet = pylsl.StreamInlet(info, max_buflen=30, recover=True)
        full = inlet.info(timeout=self.resolve_timeout_s)
        tools = full.desc().child_value("tools")
        labels = []
        ch = full.desc().child("channels").child("channel")
        while not ch.empty():
            labels.append(ch.child_value("label"))
            ch = ch.next_sibling()
        self.tool_ids = tuple(t for t in tools.split(",") if t) if tools else ()
        if not self.tool_ids or labels != channel_labels(self.tool_ids):
            raise DeviceError(
                f"LSL stream {self.name!r} is not a pose stream of this platform (channels {labels[:4]}...)"
            )
        if not self._rate:
            self._rate = full.nominal_srate() or None
        self.description = f"LSL stream {self.name!r} from {full.hostname()} ({full.source_id()})"
        inlet.open_stream(timeout=self.resolve_timeout_s)
        self._correction = inlet.time_correction(timeout=self.resolve_timeout_s)
        self._offset = _clock_offset_s()
        self._inlet = inlet

    def read(self, timeout_s: float = 1.0) -> list[PoseFrame]:
        """The next frame's records (one per tool); DeviceError if nothing arrives in ``timeout_s``."""
        if self._inlet is None:
            raise DeviceError(f"{self.description}: read() before connect()")
        sample, ts = self._inlet.pull_sample(timeout=timeout_s)
        if sample is None:
            raise DeviceError(f"{self.description}: no sample for {timeout_s:g} s; is the tracker PC still publishing?")
        host_time = ts + self._correction - self._offset  # on this PC's monotonic clock
        frame = int(sample[0])
        if self._last_frame is not None and frame > self._last_frame + 1:
            self.frames_dropped += frame - self._last_frame - 1
        self._last_frame = frame
        out = []
        for i, tool in enumerate(self.tool_ids):
            c = sample[1 + 9 * i : 10 + 9 * i]
            status = _STATUS_FROM_CODE.get(int(c[0]), FrameStatus.DISABLED)
            pose = None
            if status is FrameStatus.OK:
                pose = np.eye(4)
                pose[:3, :3] = matrix_from_quaternion(c[2:6])
                pose[:3, 3] = c[6:9]
            out.append(
                PoseFrame(
                    frame_number=frame,
                    host_time_s=host_time,
                    tool_id=tool,
                    pose_mm=pose,
                    quality=float(c[1]),
                    status=status,
                )
            )
        return out

    def close(self) -> None:
        inlet, self._inlet = self._inlet, None
        if inlet is not None:
            inlet.close_stream()
