"""The setups the console runs: the simulated rig (simulators started for you) or the lab's devices.

No Qt here.  :class:`ConsoleRig` owns what the console starts and stops:

* the **headset stream**: an OpenIGTLink :class:`~study.ar.server.HeadsetServer` on loopback, which
  the embedded hologram (and a HoloLens on the lab network) connects to;
* with the simulated rig, the **device simulators**, each its own process speaking the real wire
  protocol: the Polaris CAPI simulator over TCP and the virtual KRC over FRI 1.x/UDP, so the Devices
  panel checks them with the real drivers (:mod:`study.console.devcheck`).

The session's stage providers come from :meth:`ConsoleRig.providers`.  With the lab rig: the
calibration file checked against the protocol (:func:`check_calibration_file`), M2 through the live
AR loop on the Polaris driver (:class:`TrackerLiveDemos`), M1 over FRI (:class:`FriDemos`).  With the simulated rig they
are :class:`~study.session.SimulatedStudy`'s (calibration procedures, simulated participant, TLX
answers, GMM/GMR, reproduction controller), except that M2 demonstrations are recorded through the
live AR loop as in the lab (:class:`LiveArDemos`): the simulated participant's demonstration comes
from a CAPI simulator process in real time, and the live loop records it in a process of its own
through the real driver, solving the RCM-constrained configuration for every frame, streaming it to
the headset server and writing the ``feasible`` and joint columns.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


from study.ar.feasibility import ArFrame
from study.ar.live import ArCalibration
from study.ar.server import HeadsetServer
from study.errors import DeviceError
from study.protocol import Protocol
from study.session import DemoRequest, SimulatedStudy, StageProviders
from study.sim.rig import SimulatedRig

__all__ = ["ConsoleRig", "FriDemos", "LiveArDemos", "TrackerLiveDemos", "check_calibration_file"]

log = logging.getLogger(__name__)

class LiveArDemos:
    """The simulated rig's M2 ``record_demo`` provider: the lab's M2 path against the CAPI simulator, in real time.

    Each demonstration of the simulated participant (the same person, seeds and repetition as
    :class:`~study.session.SimulatedStudy` draws for it) is queued on a CAPI simulator process on its
    wall clock, and recorded as the lab console records a Polaris: the live AR loop in a process of
    its own (:class:`~study.ar.process.LiveLoopProcess`) reads it through the real driver, maps it
    through the participant's ``calibration.json`` (eq. 1; the rig's ground truth if the calibration
    was skipped), solves the RCM configuration for every frame and records it, while every solved
    frame is streamed on ``server``.  The recording ends when the person reaches the end dot or the
    operator stops it.  (:class:`~study.ar.simulated_session.M2CapiSession` with ``realtime=True``.)

    Parameters
    ----------
    study : SimulatedStudy
    server : HeadsetServer, optional
        Where the frames are published (the console's headset server).
    rig : SimulatedRig, optional
        Ground truth the simulated tracker sees (default :meth:`SimulatedRig.default`).
    """

    def __init__(self, study: SimulatedStudy, server: HeadsetServer | None = None, rig: SimulatedRig | None = None) -> None:
        self.study = study
        self.server = server
        self.rig = rig or SimulatedRig.default()
        self.session: Any = None  # the M2CapiSession, started with the first demonstration
        self._lock = threading.Lock()

    @property
    def latest(self) -> ArFrame | None:
        """The newest frame the capture process solved (None before the first)."""
        capture = getattr(self.session, "capture", None)
        return capture.latest if capture is not None else None

    def __call__(self, request: DemoRequest) -> Mapping[str, Any]:
        from study.ar.simulated_session import M2CapiSession

        proto = self.study.protocol
        pid = request.participant.participant_id
        rng = self.study.rng("demo", pid, request.modality.id, request.demo_number)  # SimulatedStudy's seeds
        calibration = None if request.calibration_path.exists() else ArCalibration.from_rig(self.rig)
        meta = {**request.sidecar, "calibration": (request.calibration_path.relative_to(request.data_root).as_posix()
                                                   if calibration is None else "none (simulated rig ground truth)")}
        with self._lock:  # one recording at a time streams to the server
            if self.session is None:
                self.session = M2CapiSession(proto, seed=self.study.seed, realtime=True, server=self.server)
            try:
                summary = self.session.record(
                    request.path, calibration_path=request.calibration_path, calibration=calibration,
                    demo_seed=int(rng.integers(0, 2**31 - 1)), repetition=request.repetition, traits=self.study.traits(pid),
                    meta=meta, stop_event=request.stop_event,
                )
            except DeviceError:
                self.close()  # the next demonstration starts a fresh simulator
                raise
        return {key: summary[key] for key in ("duration_s", "stopped_early", "invalid_fraction", "fraction_feasible", "clean_stop")}

    def close(self) -> None:
        """Stop the simulator (safe to call twice)."""
        if self.session is not None:
            self.session.close()
            self.session = None


class TrackerLiveDemos:
    """An M2 ``record_demo`` provider for a real Polaris (or the CAPI simulator): the AR live loop on the driver.

    The loop runs in a process of its own (:class:`~study.ar.process.LiveLoopProcess`), so nothing the
    console does (painting, plots, the session runner) can make it miss a tracker frame: it reads the
    tracker through :class:`~study.devices.polaris.PolarisTracker`, maps the probe through the
    participant's ``calibration.json`` (eq. 1), solves the RCM configuration for every frame and
    records until the operator stops; each solved frame comes back to be published on ``server`` and
    shown (:attr:`latest`).  A tracker that drops out (or a capture process that dies) ends the
    recording with ``clean_stop: false`` and raises :class:`~study.errors.DeviceError`, so the runner
    flags the demo and the repetition can be recorded again.

    Parameters
    ----------
    config : PolarisConfig
        The tracker (``PolarisConfig.from_protocol`` for the lab).
    server : HeadsetServer, optional
    calibration : ArCalibration, optional
        Use these transforms instead of the participant's ``calibration.json`` (the simulator's
        ground truth in tests).
    realtime : bool
        Run the capture process under ``SCHED_FIFO`` where the OS allows it (the default; normal
        scheduling with a warning where it does not).
    """

    def __init__(self, config: Any, server: HeadsetServer | None = None, calibration: ArCalibration | None = None,
                 *, realtime: bool = True) -> None:
        self.config = config
        self.server = server
        self.calibration = calibration
        self.realtime = realtime
        self.capture: Any = None  # the LiveLoopProcess of the recording in progress

    @property
    def latest(self) -> ArFrame | None:
        """The newest frame the capture process solved (None before the first)."""
        return self.capture.latest if self.capture is not None else None

    def __call__(self, request: DemoRequest) -> Mapping[str, Any]:
        from study.ar.process import LiveLoopProcess

        if self.calibration is not None:
            calibration, cal_name = self.calibration, self.calibration.source
        else:
            calibration = ArCalibration.from_file(request.calibration_path)  # StudyError naming the missing steps
            cal_name = request.calibration_path.relative_to(request.data_root).as_posix()
        self.capture = LiveLoopProcess(self.config, request.protocol, calibration, self.server, realtime=self.realtime)
        meta = {**request.sidecar, "source_device": self.config.describe(), "rate_hz": self.config.rate_hz, "frame": "base",
                "calibration": cal_name}
        result = self.capture.record(request.path, meta, stop_event=request.stop_event)
        if result.error is not None:
            raise DeviceError(f"the tracker stopped during the demonstration: {result.error}")
        stats = result.stats
        return {"frames": stats["frames_received"], "frames_dropped": stats["frames_dropped"],
                "feasible_fraction": stats["frames_feasible"] / max(stats["frames_solved"], 1),
                "clean_stop": bool(result.sidecar.get("clean_stop"))}


class FriDemos:
    """An M1 ``record_demo`` provider for the robot: kinesthetic recording over FRI until the operator stops.

    :func:`study.devices.fri.recorder.record_robot_demo` in gravity compensation on the remote port,
    in a process of its own (:func:`~study.devices.fri.recorder.record_robot_demo_in_child`, under
    ``SCHED_FIFO`` where the OS allows it), so that the console's work never makes an FRI answer late;
    with the request's stop event; ``max_seconds`` is a safety limit.  A recording that does not end
    cleanly (the KRC's quality dropped, the link was lost) raises :class:`~study.errors.DeviceError`
    with the recorder's reason, so the runner flags it and the repetition can be recorded again.
    """

    def __init__(self, port: int, *, max_seconds: float = 300.0, realtime: bool = True) -> None:
        self.port = int(port)
        self.max_seconds = float(max_seconds)
        self.realtime = realtime
        self.latest = None

    def __call__(self, request: DemoRequest) -> Mapping[str, Any]:
        from study.devices.fri.recorder import record_robot_demo_in_child

        summary = record_robot_demo_in_child(
            request.path, port=self.port, seconds=self.max_seconds, protocol=request.protocol, modality=request.modality.id,
            mode="gravity_compensation", synthetic=bool(request.participant.synthetic),
            extra_meta={**request.sidecar, "calibration": "none"}, stop_event=request.stop_event, realtime=self.realtime,
        )
        if not summary.clean_stop:
            raise DeviceError(f"the robot recording ended early: {summary.stop_reason} ({summary.n_rows} rows kept)")
        return {"duration_s": summary.duration_s, "lost_packets": summary.n_missing, "length_mm": summary.length_mm}


def check_calibration_file(request: Any) -> Mapping[str, Any]:
    """A ``calibrate`` provider for the lab: check the participant's ``calibration.json`` against the protocol.

    The lab runs the procedures with ``study calibrate pivot|hand-eye|headset --poses FILE
    --participant sub-XX`` (recorded poses); this step reads the file and accepts it only if every
    section is there and within the protocol's thresholds (pivot RMS, eye-to-hand validation median,
    headset FRE).  A missing file raises StudyError saying which commands to run.
    """
    from study.calibration.store import load_calibration
    from study.errors import StudyError

    path = request.path
    if not path.exists():
        pid = request.participant.participant_id
        raise StudyError(
            f"{path} does not exist: run `study calibrate pivot|hand-eye|headset --poses FILE --participant {pid} "
            f"--data {request.data_root}` with the recorded poses, then run this step again"
        )
    cal = load_calibration(path).sections
    acc = request.protocol.calibration
    checks = {
        "pivot": ("rms_mm", lambda s: s.get("rms_mm"), acc.accept_pivot_rms_mm),
        "hand_eye": ("validation median", lambda s: (s.get("validation") or {}).get("median_mm"), acc.accept_hand_eye_median_mm),
        "headset": ("fre_mm", lambda s: s.get("fre_mm"), acc.accept_headset_fre_mm),
    }
    sections: dict[str, Any] = {}
    for name, (what, get, limit) in checks.items():
        sec = cal.get(name)
        if not isinstance(sec, dict):
            sections[name] = {"accepted": False, "reason": "missing: run that calibration step"}
            continue
        value = get(sec)
        ok = isinstance(value, (int, float)) and float(value) <= limit
        sections[name] = {"accepted": bool(ok), what: value, "threshold_mm": limit}
    return {"accepted": all(v["accepted"] for v in sections.values()), "sections": sections}


@dataclass
class ConsoleRig:
    """What the console starts: the headset server and, for the simulated rig, the simulators.

    Parameters
    ----------
    protocol : Protocol
    kind : {"simulated", "real"}
    seed : int
        Seed of the simulated participants.
    time_scale : float or None
        Pace of the simulated M1 demos (1.0 = real time, None = as fast as possible).
    live_ar : bool
        Record simulated M2 demos through the live AR loop (real time) rather than directly.
    headset_port : int or None
        OpenIGTLink port; None = the protocol's (0 picks a free one).
    robot_over_fri : bool
        Record simulated M1 demos from the virtual KRC over FRI in real time (``SimulatedStudy``'s
        ``realtime_devices``).  Without it, unpaced sessions (``time_scale=None``) record M1 over FRI
        in lock-step with the virtual KRC, paced ones from the participant model.
    replay_videos : bool
        Render each reproduction's PyBullet replay (``replay-<k>.gif``, shown on the learning page).
    """

    protocol: Protocol
    kind: str = "simulated"
    seed: int = 0
    time_scale: float | None = 1.0
    live_ar: bool = True
    headset_port: int | None = None
    robot_over_fri: bool = False
    replay_videos: bool = False
    server: HeadsetServer | None = field(default=None, init=False)
    tracker_sim: Any = field(default=None, init=False)
    krc: Any = field(default=None, init=False)
    robot_port: int | None = field(default=None, init=False)
    live: Any = field(default=None, init=False)  # the M2 recorder of the open session (LiveArDemos or TrackerLiveDemos)

    def __post_init__(self) -> None:
        if self.kind not in ("simulated", "real"):
            raise ValueError(f"rig: expected 'simulated' or 'real', got {self.kind!r}")
        self.study = SimulatedStudy(
            self.protocol, seed=self.seed, time_scale=self.time_scale,
            realtime_devices=self.robot_over_fri, replay_videos=self.replay_videos,
        )

    # -- headset stream ------------------------------------------------------------------------
    def start_headset(self) -> HeadsetServer:
        """Start the OpenIGTLink server (idempotent); DeviceError if the port is taken."""
        if self.server is None:
            port = self.protocol.headset.igtl_port if self.headset_port is None else self.headset_port
            try:
                self.server = HeadsetServer(port, self.protocol.headset.bind_address).start()
            except OSError as exc:
                raise DeviceError(
                    f"cannot open the headset stream on {self.protocol.headset.bind_address}:{port}: {exc}; "
                    "is another console or `study ar-stream` running?"
                ) from None
        return self.server

    # -- simulators ----------------------------------------------------------------------------
    def start_simulators(self) -> dict[str, str]:
        """Start the CAPI tracker simulator and the virtual KRC (each its own process); returns addresses."""
        from study.sim.capi import ScenarioConfig, start_simulator
        from study.sim.krc.process import KrcProcess, free_udp_port

        if self.tracker_sim is None or not self.tracker_sim.alive:
            self.tracker_sim = start_simulator(ScenarioConfig(model="vega", protocol=str(self.protocol.path)), port=0)
        if self.krc is None or not self.krc.running:
            self.robot_port = free_udp_port()
            self.krc = KrcProcess(
                remote_port=self.robot_port, participant=False, cycle_ms=self.protocol.robot.fri_cycle_ms,
                max_seconds=8 * 3600.0, protocol=self.protocol.path,
            ).start()
        return {"tracker": f"127.0.0.1:{self.tracker_sim.port}", "robot": f"udp 127.0.0.1:{self.robot_port}"}

    @property
    def tracker_address(self) -> tuple[str, int] | None:
        if self.kind == "simulated":
            return ("127.0.0.1", int(self.tracker_sim.port)) if self.tracker_sim is not None and self.tracker_sim.alive else None
        return (self.protocol.tracker.host, self.protocol.tracker.port)

    @property
    def tracker_rate_hz(self) -> float | None:
        if self.kind == "simulated" and self.tracker_sim is not None:
            return float(self.tracker_sim.scenario.frame_rate_hz)
        return None

    def robot_port_for_use(self) -> int:
        """The FRI port to talk to the robot on; with the simulated rig (re)starts the virtual KRC first."""
        if self.kind == "simulated":
            self.start_simulators()
            assert self.robot_port is not None
            return self.robot_port
        return self.protocol.robot.fri_port

    @property
    def fri_port(self) -> int | None:
        if self.kind == "simulated":
            return self.robot_port if self.krc is not None and self.krc.running else None
        return self.protocol.robot.fri_port

    def stop(self) -> None:
        """Stop everything this rig started (safe to call twice), the simulated study's virtual KRC too."""
        close = getattr(self.study, "close", None)
        if close is not None:
            try:
                close()
            except Exception as exc:
                log.warning("stopping the simulated study's devices: %s", exc)
        if isinstance(self.live, LiveArDemos):
            self.live.close()
        for attr, what in (("tracker_sim", "the tracker simulator"), ("krc", "the virtual KRC")):
            device = getattr(self, attr)
            if device is None:
                continue
            try:
                device.stop()
            except Exception as exc:
                log.warning("stopping %s: %s", what, exc)
            setattr(self, attr, None)
        if self.server is not None:
            self.server.stop()
            self.server = None

    # -- providers -----------------------------------------------------------------------------
    def _lab_providers(self) -> StageProviders:
        """The lab's devices: calibration checked from file, M2 through the live loop on the Polaris, M1 over FRI.

        Learning and reproduction are the same computations as for simulated participants (on the
        recorded demos; the reproduction runs in simulation, the robot is only moved by "send to robot").
        """
        from study.devices.polaris import PolarisConfig

        m2 = TrackerLiveDemos(PolarisConfig.from_protocol(self.protocol), self.start_headset())
        m1 = FriDemos(self.protocol.robot.fri_port)
        self.live = m2

        def record_demo(request: DemoRequest) -> Mapping[str, Any] | None:
            if "tracker" in request.modality.devices:
                return m2(request)
            return m1(request)

        return StageProviders(
            calibrate=check_calibration_file, record_demo=record_demo, answer_tlx=None,
            learn=self.study.learn, reproduce=self.study.reproduce, name="lab (console)",
        )

    def providers(self, participant: Any) -> StageProviders:
        """The stage providers for ``participant``: the lab's (``kind="real"``) or the simulated rig's.

        Raises
        ------
        DeviceError
            With the simulated rig, for a real (non-synthetic) participant.
        """
        if self.kind == "real":
            return self._lab_providers()
        if not participant.synthetic:
            raise DeviceError(
                f"{participant.participant_id} is a real participant: the simulated rig writes synthetic data and only "
                "runs sessions of synthetic participants (tick 'simulated participant' when enrolling)"
            )
        base = self.study.providers()
        if not self.live_ar:
            return base
        self.live = LiveArDemos(self.study, self.start_headset())
        fast = base.record_demo
        live = self.live

        def record_demo(request: DemoRequest) -> Mapping[str, Any] | None:
            if "tracker" in request.modality.devices:
                return live(request)
            assert fast is not None
            return fast(request)

        return StageProviders(
            calibrate=base.calibrate, record_demo=record_demo, answer_tlx=base.answer_tlx,
            learn=base.learn, reproduce=base.reproduce, name="simulated (M2 through the live AR loop)",
        )
