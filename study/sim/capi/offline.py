"""Recordings of the simulated tracker without the wire: what the recorder would write, instantly.

A whole simulated study (``study demo``: 10 participants x 6 demonstrations) cannot wait for every
demonstration in real time.  :func:`synthesize_tracker_demo` writes the rows the live path
(simulator process -> real client -> the recording pipeline with :class:`~study.recording.PoseRows`)
would write for the same scenario frames, through the same pipeline and stage (a lock-step replay);
only the wire's quantisation (0.01 mm in TX, float32 in BX) and the host's reception times differ
(``host_time_s`` is the frame's time on the scenario clock).
The sidecar says ``"synthetic": true`` and ``"source_device"`` names the offline path.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from study.calibration.store import CalibrationSet
from study.devices.base import FrameStatus, PoseFrame
from study.recording import Clock, Pipeline, PoseRows, resolve_calibration
from study.sim.capi.scenario import TrackerScenario
from study.sim.sources import ReplaySource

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
    model = scenario.config.tracker_model
    sidecar: dict[str, Any] = {
        "source_device": f"{model.name.lower().replace(' ', '_')} (CAPI simulator scenario, offline: no wire)",
        "rate_hz": scenario.rate_hz,
        "tool": "probe",
        "calibration": cal_name,
        "synthetic": True,
        "scenario": scenario.config.to_json(),
        **dict(meta or {}),
    }
    probe = scenario.tools.index("probe")
    replay: list[list[PoseFrame]] = []
    for k in frames:
        sample = scenario.frame(int(k))[probe]
        ok = sample.status is FrameStatus.OK
        replay.append(
            [
                PoseFrame(
                    int(k),
                    scenario.time_s(int(k)),
                    "probe",
                    sample.pose_mm if ok else None,
                    sample.rms_mm,
                    sample.status,
                )
            ]
        )
    source = ReplaySource(replay, scenario.rate_hz, speed=None, restamp=False, name="scenario frames")
    result = Pipeline(source, PoseRows(cal), clock=Clock.LOCKSTEP).record(path, sidecar)
    return result.sidecar
