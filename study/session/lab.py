"""The lab's stage providers: calibration checked from file, M2 and M1 recorded from the real devices.

* :func:`check_calibration_file`: the participant's ``calibration.json`` (made with ``study
  calibrate ... --poses FILE``) against the protocol's thresholds;
* :class:`TrackerLiveDemos`: M2 through the recording pipeline with the AR stage on the Polaris
  driver, in a capture process of its own (:func:`study.recording.record`, ``Placement.CHILD``);
* :class:`FriDemos`: M1, the kinesthetic recording over FRI, in a process of its own.

A recording that does not end cleanly raises :class:`~study.errors.DeviceError`, so the runner flags
the demo and the repetition can be recorded again.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

from study.ar.feasibility import ArFrame
from study.ar.server import HeadsetServer
from study.ar.stage import ArCalibration, ArStageSpec
from study.errors import DeviceError, StudyError
from study.recording import Clock, PipelineSpec, Placement, Scheduling, record
from study.session.providers import CalibrationRequest, DemoRequest

__all__ = ["FriDemos", "TrackerLiveDemos", "check_calibration_file"]


class TrackerLiveDemos:
    """An M2 ``record_demo`` provider for a real Polaris (or the CAPI simulator): the AR stage on the driver.

    The pipeline runs in a process of its own, so nothing the console does (painting, plots, the
    session runner) can make it miss a tracker frame: it reads the tracker through
    :class:`~study.devices.polaris.PolarisTracker`, maps the probe through the participant's
    ``calibration.json`` (eq. 1), solves the RCM configuration for every frame and records until the
    operator stops; each solved frame comes back to be published on ``server`` and shown
    (:attr:`latest`).

    Parameters
    ----------
    config : PolarisConfig
        The tracker (``PolarisConfig.from_protocol`` for the lab).
    server : HeadsetServer, optional
    calibration : ArCalibration, optional
        Use these transforms instead of the participant's ``calibration.json`` (tests).
    scheduling : Scheduling
        ``FIFO`` (the default) where the OS allows it, normal scheduling with a warning where not.
    """

    def __init__(
        self,
        config: Any,
        server: HeadsetServer | None = None,
        calibration: ArCalibration | None = None,
        *,
        scheduling: Scheduling = Scheduling.FIFO,
    ) -> None:
        self.config = config
        self.server = server
        self.calibration = calibration
        self.scheduling = scheduling
        self.latest: ArFrame | None = None
        self.started = threading.Event()  # set once the capture process has connected the tracker

    def _on_frame(self, frame: ArFrame) -> None:
        self.latest = frame

    def __call__(self, request: DemoRequest) -> Mapping[str, Any]:
        if self.calibration is not None:
            calibration, cal_name = self.calibration, self.calibration.source
        else:
            calibration = ArCalibration.from_file(request.calibration_path)  # StudyError naming the missing steps
            cal_name = request.calibration_path.relative_to(request.data_root).as_posix()
        self.latest = None
        self.started.clear()
        meta = {
            **request.sidecar,
            "source_device": self.config.describe(),
            "rate_hz": self.config.rate_hz,
            "frame": "base",
            "calibration": cal_name,
        }
        spec = PipelineSpec(self.config, ArStageSpec(request.protocol, calibration), clock=Clock.WALL)
        result = record(
            spec,
            request.path,
            meta,
            placement=Placement.CHILD,
            scheduling=self.scheduling,
            stop_event=request.stop_event,
            publish=self.server.publish if self.server is not None else None,
            on_frame=self._on_frame,
            started=self.started,
        )
        if result.error is not None:
            raise DeviceError(f"the tracker stopped during the demonstration: {result.error}")
        feasibility = result.sidecar.get("feasibility") or {}
        return {
            "frames": result.stats.get("frames_received"),
            "frames_dropped": result.frames_dropped,
            "fraction_feasible": feasibility.get("fraction_feasible"),
            "clean_stop": result.clean_stop,
        }


class FriDemos:
    """An M1 ``record_demo`` provider for the robot: kinesthetic recording over FRI until the operator stops.

    :func:`study.recording.robot.record_robot_demo` in gravity compensation on the remote port,
    in a process of its own (:func:`~study.recording.robot.record_robot_demo_in_child`, under
    ``SCHED_FIFO`` where the OS allows it), so that the console's work never makes an FRI answer late;
    with the request's stop event; ``max_seconds`` is a safety limit.
    """

    def __init__(self, port: int, *, max_seconds: float = 300.0, scheduling: Scheduling = Scheduling.FIFO) -> None:
        self.port = int(port)
        self.max_seconds = float(max_seconds)
        self.scheduling = scheduling
        self.latest = None

    def __call__(self, request: DemoRequest) -> Mapping[str, Any]:
        from study.recording.robot import record_robot_demo_in_child

        summary = record_robot_demo_in_child(
            request.path,
            port=self.port,
            seconds=self.max_seconds,
            protocol=request.protocol,
            modality=request.modality.id,
            mode="gravity_compensation",
            synthetic=bool(request.participant.synthetic),
            extra_meta={**request.sidecar, "calibration": "none"},
            stop_event=request.stop_event,
            scheduling=self.scheduling,
        )
        if not summary.clean_stop:
            raise DeviceError(f"the robot recording ended early: {summary.stop_reason} ({summary.n_rows} rows kept)")
        return {"duration_s": summary.duration_s, "lost_packets": summary.n_missing, "length_mm": summary.length_mm}


def check_calibration_file(request: CalibrationRequest) -> Mapping[str, Any]:
    """A ``calibrate`` provider for the lab: check the participant's ``calibration.json`` against the protocol.

    The lab runs the procedures with ``study calibrate pivot|hand-eye|headset --poses FILE
    --participant sub-XX`` (recorded poses); this step reads the file and accepts it only if every
    section is there and within the protocol's thresholds (pivot RMS, eye-to-hand validation median,
    headset FRE).  A missing file raises StudyError saying which commands to run.
    """
    from study.session.review import review_calibration

    report = review_calibration(request.path, request.protocol)
    if report is None:
        pid = request.participant.participant_id
        raise StudyError(
            f"{request.path} does not exist: run `study calibrate pivot|hand-eye|headset --poses FILE "
            f"--participant {pid} --data {request.data_root}` with the recorded poses, then run this step again"
        )
    return report.summary()
