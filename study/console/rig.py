"""The setups the console runs: the simulated rig (simulators started for you) or the lab's devices.

No Qt here.  :class:`ConsoleRig` owns what the console starts and stops:

* the **headset stream**: an OpenIGTLink :class:`~study.ar.server.HeadsetServer` on loopback, which
  the embedded hologram (and a HoloLens on the lab network) connects to;
* with the simulated rig, the **device simulators**, each its own process speaking the real wire
  protocol: the Polaris CAPI simulator over TCP and the virtual KRC over FRI 1.x/UDP, so the Devices
  panel checks them with the real drivers (:mod:`study.console.devcheck`).

The session's stage providers come from :meth:`ConsoleRig.providers`.  With the lab rig, those of
:mod:`study.session.lab`: the calibration file checked against the protocol
(:func:`~study.session.lab.check_calibration_file`), M2 through the recording pipeline with the AR
stage on the Polaris driver in a capture process (:class:`~study.session.lab.TrackerLiveDemos`), M1
over FRI (:class:`~study.session.lab.FriDemos`).  With the simulated rig they are
:class:`~study.sim.study.SimulatedStudy`'s (calibration procedures, simulated participant, TLX
answers, GMM/GMR, reproduction controller), except that M2 demonstrations are recorded as in the lab
(:class:`~study.sim.study.LiveArDemos`): the simulated participant's demonstration comes from a CAPI
simulator process in real time, recorded in a capture process through the real driver.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from study.ar.server import HeadsetServer
from study.errors import DeviceError
from study.protocol import Protocol
from study.recording import Clock
from study.session import DemoRequest, StageProviders
from study.session.lab import FriDemos, TrackerLiveDemos, check_calibration_file
from study.sim.study import LiveArDemos, SimulatedStudy

#: the console's rigs: the simulators started on loopback, or the lab's devices
RIG_KINDS = ("simulated", "lab")

__all__ = ["RIG_KINDS", "ConsoleRig", "FriDemos", "LiveArDemos", "TrackerLiveDemos", "check_calibration_file"]

log = logging.getLogger(__name__)


@dataclass
class ConsoleRig:
    """What the console starts: the headset server and, for the simulated rig, the simulators.

    Parameters
    ----------
    protocol : Protocol
    kind : {"simulated", "lab"}
        The rig: the simulators started here, or the lab's devices.
    seed : int
        Seed of the simulated participants.
    time_scale : float or None
        Pace of the simulated M1 demos (1.0 = real time, None = as fast as possible).
    live_ar : bool
        Record simulated M2 demos as the lab does (real time, a capture process) rather than directly.
    headset_port : int or None
        OpenIGTLink port; None = the protocol's (0 picks a free one).
    device_clock : Clock
        ``WALL``: record simulated M1 demos from the virtual KRC over FRI in real time (``SimulatedStudy``'s
        ``device_clock``).  With ``LOCKSTEP`` (the default), unpaced sessions (``time_scale=None``)
        record M1 over FRI in lock-step with the virtual KRC, paced ones from the participant model.
    replay_videos : bool
        Render each reproduction's PyBullet replay (``replay-<k>.gif``, shown on the learning page).
    """

    protocol: Protocol
    kind: str = "simulated"
    seed: int = 0
    time_scale: float | None = 1.0
    live_ar: bool = True
    headset_port: int | None = None
    device_clock: Clock = Clock.LOCKSTEP
    replay_videos: bool = False
    server: HeadsetServer | None = field(default=None, init=False)
    tracker_sim: Any = field(default=None, init=False)
    krc: Any = field(default=None, init=False)
    robot_port: int | None = field(default=None, init=False)
    live: Any = field(default=None, init=False)  # the M2 recorder of the open session (LiveArDemos or TrackerLiveDemos)

    def __post_init__(self) -> None:
        if self.kind not in RIG_KINDS:
            raise ValueError(f"rig: expected 'simulated' or 'lab', got {self.kind!r}")
        self.study = SimulatedStudy(
            self.protocol,
            seed=self.seed,
            time_scale=self.time_scale,
            device_clock=Clock(self.device_clock),
            replay_videos=self.replay_videos,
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
                remote_port=self.robot_port,
                participant=False,
                cycle_ms=self.protocol.robot.fri_cycle_ms,
                max_seconds=8 * 3600.0,
                protocol=self.protocol.path,
            ).start()
        return {"tracker": f"127.0.0.1:{self.tracker_sim.port}", "robot": f"udp 127.0.0.1:{self.robot_port}"}

    @property
    def tracker_address(self) -> tuple[str, int] | None:
        if self.kind == "simulated":
            return (
                ("127.0.0.1", int(self.tracker_sim.port))
                if self.tracker_sim is not None and self.tracker_sim.alive
                else None
            )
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
        """The lab's devices: calibration checked from file, M2 through the AR stage on the Polaris, M1 over FRI.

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
            calibrate=check_calibration_file,
            record_demo=record_demo,
            answer_tlx=None,
            learn=self.study.learn,
            reproduce=self.study.reproduce,
            name="lab (console)",
        )

    def providers(self, participant: Any) -> StageProviders:
        """The stage providers for ``participant``: the lab's (``kind="lab"``) or the simulated rig's.

        Raises
        ------
        DeviceError
            With the simulated rig, for a real (non-synthetic) participant.
        """
        if self.kind == "lab":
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
            calibrate=base.calibrate,
            record_demo=record_demo,
            answer_tlx=base.answer_tlx,
            learn=base.learn,
            reproduce=base.reproduce,
            name="simulated (M2 through the live AR loop)",
        )
