"""Recordings of the simulated tracker without the wire: what the recorder would write, instantly.

A whole simulated study (``study demo``: 10 participants x 6 demonstrations) cannot wait for every
demonstration in real time.  :func:`synthesize_tracker_demo` writes the rows the live path
(simulator process -> real client -> :func:`~study.devices.tracker_recorder.record_tracker_demo`)
would write for the same scenario frames, through the same row maker and the same
:class:`~study.data.DemoWriter`; only the wire's quantisation (0.01 mm in TX, float32 in BX) and
the host's reception times differ (``host_time_s`` is the frame's time on the scenario clock).
The sidecar says ``"synthetic": true`` and ``"source_device"`` names the offline path.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from study.calibration.store import CalibrationSet
from study.data.demo import DemoWriter
from study.devices.base import FrameStatus, PoseFrame
from study.devices.tracker_recorder import TRACKER_COLUMNS, TrackerRowMaker, resolve_calibration
from study.sim.capi.scenario import TrackerScenario

__all__ = ["synthesize_tracker_demo"]


def synthesize_tracker_demo(
    scenario: TrackerScenario,
    path: str | Path,
    frames: Iterable[int],
    *,
    calibration: CalibrationSet | str | Path | None = None,
    meta: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``demo-<k>.tsv`` for the scenario's ``frames`` (e.g. ``scenario.demo_frames(k)``).

    Parameters
    ----------
    scenario : TrackerScenario
    path : path-like
        The TSV to create (never overwritten).
    frames : iterable of int
        Device frame numbers, increasing.
    calibration : CalibrationSet or path or None
        As for the live recorder: with pivot and eye-to-hand the tip is written in {B} (eq. 1).
    meta : mapping
        Extra sidecar entries (``modality``, ...).

    Returns
    -------
    dict
        The final sidecar.
    """
    cal, cal_name = resolve_calibration(calibration)
    maker = TrackerRowMaker(cal, scenario.rate_hz)
    model = scenario.config.tracker_model
    sidecar: dict[str, Any] = {
        "source_device": f"{model.name.lower().replace(' ', '_')} (CAPI simulator scenario, offline: no wire)",
        "rate_hz": scenario.rate_hz,
        "frame": maker.frame,
        "point": maker.point,
        "tool": "probe",
        "calibration": cal_name,
        "synthetic": True,
        "scenario": scenario.config.to_json(),
    }
    sidecar.update(meta or {})
    with DemoWriter(path, TRACKER_COLUMNS, sidecar) as writer:
        for k in frames:
            sample = scenario.frame(int(k))[scenario.tools.index("probe")]
            frame = PoseFrame(
                frame_number=int(k),
                host_time_s=scenario.time_s(int(k)),
                tool_id="probe",
                pose_mm=sample.pose_mm if sample.status is FrameStatus.OK else None,
                quality=sample.rms_mm,
                status=sample.status,
            )
            writer.write_row(maker.row(frame))
    return writer.meta
