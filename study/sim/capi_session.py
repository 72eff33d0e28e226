"""M2 demonstrations of a simulated study over the real CAPI wire, faster than real time or in real time.

The path of one demonstration is the lab's::

    CAPI simulator process --(BX over a serial pty, or TCP)--> PolarisTracker (scikit-surgerynditracker)
        --> the recording pipeline with the AR stage (eq. (1), RCM-constrained configuration,
            feasibility, OpenIGTLink stream) --> demo-<k>.tsv with q1_rad .. q7_rad, feasible, ...

with two simulated-study settings: the simulator runs on its **lock-step clock** (one frame per
TX/BX request, ``ScenarioConfig(clock="lockstep")``) and the driver polls **unpaced**
(``PolarisConfig(paced=False)``), so a demonstration records as fast as the processes go with the
device frame numbers (and so ``t_s``) of a real-time recording; and each ``TSTART:`` begins the next
queued demonstration (``demo_mode="per_tstart"``), so one recording is one demonstration, from the
start dot to the end dot.  The simulated operator stops the recording after the demonstration's
frames (the simulator says how many when the demonstration is queued).

:class:`M2CapiSession` keeps one simulator process, one tracker connection (``TSTOP:``/``TSTART:``
between demonstrations) and one OpenIGTLink server on a free loopback port, and records
demonstrations one after another; :func:`record_m2_over_capi` records one with a session of its own.

Every demonstration is recorded by the one recording pipeline (:func:`study.recording.record`)
with the AR stage (:class:`~study.ar.stage.ArStage`).  With ``clock=Clock.WALL`` (the operator
console's simulated rig) the same demonstrations are recorded as in the lab: the simulator on its
**wall clock**, and the pipeline in a process of its own (``Placement.CHILD``, the lab console's M2
path) with the driver polling on the device's clock; the connection is the child's, made for each
demonstration (its ``TSTART:`` begins the queued one), and the solved frames are published on the
console's headset server.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from study.ar.server import HeadsetServer
from study.ar.stage import ArCalibration, ArStage, ArStageSpec
from study.devices.polaris import PolarisConfig, PolarisTracker
from study.errors import DeviceError
from study.protocol import Protocol, load_protocol
from study.recording import Clock, PipelineSpec, Placement, Scheduling, record
from study.sim.capi import ScenarioConfig, SessionDemo, SimulatorHandle, start_simulator
from study.sim.participant import ParticipantTraits

__all__ = ["M2CapiSession", "record_m2_over_capi"]

log = logging.getLogger(__name__)

_MODELS = {"polaris_vicra": "vicra", "polaris_vega": "vega"}


def _process_cpu_s(pid: int) -> float | None:
    """CPU time (user + system, s) of another process so far, from /proc (None where unavailable)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


class M2CapiSession:
    """One simulator process, tracker connection and headset server for M2 demonstrations in a row.

    Parameters
    ----------
    protocol : Protocol or path-like, optional
        The study protocol: tracker model and rate, ROM files, noise, RCM, limits, headset units.
    traits : ParticipantTraits, optional
        The simulated participant (each :meth:`record` may bring its own).
    transport : {"pty", "tcp"}, optional
        ``pty``: the serial path (client type ``polaris``), as the protocol's Vicra on USB; ``tcp``:
        the network path (client type ``vega``).  Default: serial for a Vicra, TCP for a Vega.
    seed : int
        Seeds the simulator's per-frame measurement noise.
    contour_fraction : float
        Trace only the leading fraction of the contour (short tests).
    stream : bool
        Stream every frame over OpenIGTLink (a server on a free loopback port), as in the lab.
    clock : Clock
        ``LOCKSTEP`` (the simulated study) or ``WALL``: in real time through a capture process (above).
    server : HeadsetServer, optional
        Publish on this (started) server instead of one of the session's own; the session leaves
        it running when it closes.

    Examples
    --------
    >>> with M2CapiSession(load_protocol(), traits=traits) as session:
    ...     summary = session.record("sub-01/M2/demo-1.tsv", calibration_path="sub-01/calibration.json",
    ...                              demo_seed=123, repetition=1, meta={"modality": "M2"})
    """

    def __init__(
        self,
        protocol: Protocol | str | Path | None = None,
        *,
        traits: ParticipantTraits | None = None,
        transport: str | None = None,
        seed: int = 0,
        contour_fraction: float = 1.0,
        stream: bool = True,
        clock: Clock = Clock.LOCKSTEP,
        server: HeadsetServer | None = None,
    ) -> None:
        self.clock = Clock(clock)
        self.protocol = protocol if isinstance(protocol, Protocol) else load_protocol(protocol)
        t = self.protocol.tracker
        if t.type not in _MODELS:
            raise ValueError(f"protocol tracker type {t.type!r}: the CAPI simulator knows {', '.join(_MODELS)}")
        self.model = _MODELS[t.type]
        self.transport = transport or ("pty" if self.model == "vicra" else "tcp")
        if self.transport not in ("pty", "tcp"):
            raise ValueError(f"transport must be 'pty' or 'tcp', got {self.transport!r}")
        self.scenario = ScenarioConfig(
            model=self.model,
            rate_hz=float(t.rate_hz),
            seed=int(seed),
            noise_rms_mm=float(t.noise_rms_mm),
            demo_mode="per_tstart",
            clock=self.clock.value,
            traits=traits,
            contour_fraction=contour_fraction,
            protocol=str(self.protocol.path) if getattr(self.protocol, "path", None) else None,
            first_frame=1000 + int(seed) % 90000,
        )
        self.stream = stream or server is not None
        self.sim: SimulatorHandle | None = None
        self.config: PolarisConfig | None = None
        self.tracker: PolarisTracker | None = None  # the lock-step connection (real time: the capture process's own)
        self.latest: Any = None  # the newest solved frame (ArFrame) of the recording in progress
        self.capture_pid: int | None = None  # wall clock: the process id of the last capture process
        self.server: HeadsetServer | None = server
        self._own_server = server is None
        self.n_recorded = 0
        self.start_s: float | None = None  # wall time the last simulator start took
        self._stages: dict[tuple[str, float], tuple[ArCalibration, ArStage]] = {}
        self._lock = threading.Lock()

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> M2CapiSession:
        """Start the simulator process and the headset server (a running session is left as it is)."""
        if self.sim is not None and self.sim.alive():
            return self
        self._drop_devices()
        t0 = time.perf_counter()
        self.sim = start_simulator(self.scenario, port=0, transport=self.transport)
        self.start_s = time.perf_counter() - t0
        t = self.protocol.tracker
        roms = (Path(t.probe_rom), Path(t.reference_rom))
        paced = self.clock is Clock.WALL
        if self.transport == "pty":
            self.config = PolarisConfig(
                kind="polaris",
                rom_files=roms,
                serial_port=self.sim.pty_name,
                rate_hz=float(t.rate_hz),
                model=t.type,
                paced=paced,
            )
        else:
            self.config = PolarisConfig(
                kind="vega",
                rom_files=roms,
                host=self.sim.host,
                port=int(self.sim.port or 0),
                rate_hz=float(t.rate_hz),
                model=t.type,
                paced=paced,
            )
        if self.clock is Clock.LOCKSTEP:
            self.tracker = PolarisTracker(self.config)
        if self.stream and self.server is None:
            self.server = HeadsetServer(0, "127.0.0.1")
            self.server.start()
        log.info(
            "M2 CAPI session: simulator pid %d on %s (%s), started in %.2f s",
            self.sim.pid,
            self.sim.address,
            self.model,
            self.start_s,
        )
        return self

    def _drop_devices(self) -> None:
        if self.tracker is not None:
            try:
                self.tracker.close()
            except (DeviceError, OSError) as exc:
                log.info("closing the tracker: %s", exc)
            self.tracker = None
        self._stages.clear()
        if self.sim is not None:
            self.sim.stop()
            self.sim = None

    def close(self) -> None:
        """Close the tracker, stop the simulator and the headset server (safe to call twice)."""
        with self._lock:
            self._drop_devices()
            if self.server is not None and self._own_server:
                self.server.stop()
                self.server = None

    def __enter__(self) -> M2CapiSession:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def igtl_port(self) -> int | None:
        """The OpenIGTLink server's port (None without a stream)."""
        return None if self.server is None else self.server.port

    # -- recording ------------------------------------------------------------------------
    def _stage_for(self, calibration_path: Path) -> tuple[ArCalibration, ArStage]:
        """The participant's calibration and AR stage, kept across their demonstrations (the solver's warm start)."""
        key = (str(calibration_path), calibration_path.stat().st_mtime)
        cached = self._stages.get(key)
        if cached is None:
            calibration = ArCalibration.from_file(calibration_path)
            publish = self.server.publish if self.server is not None else None
            spec = ArStageSpec(self.protocol, calibration)
            cached = (calibration, spec.build(publish, self._on_frame, pack_lazily=True))  # packed for a client only
            self._stages = {key: cached}
        return cached

    def _on_frame(self, frame: Any) -> None:
        self.latest = frame

    def record(
        self,
        path: str | Path,
        *,
        calibration_path: str | Path,
        demo_seed: int,
        repetition: int = 1,
        meta: Mapping[str, Any] | None = None,
        traits: ParticipantTraits | None = None,
        stop_event: threading.Event | None = None,
        calibration: ArCalibration | None = None,
    ) -> dict[str, Any]:
        """Record one M2 demonstration over the CAPI wire to ``path``; returns a summary.

        Parameters
        ----------
        path : path-like
            The new ``demo-<k>.tsv`` (never overwritten).
        calibration_path : path-like
            The participant's ``calibration.json`` with the pivot, hand-eye and headset results
            (eq. (1) and the stream need all three).
        demo_seed : int
            Seeds the demonstration's motion (``demonstrate(..., np.random.default_rng(demo_seed))``).
        repetition : int
            1-based (the participant model's practice effect).
        meta : mapping, optional
            Sidecar entries (the session's keys); ``source_device``, ``synthetic``, ``calibration``
            and ``capi_simulation`` are added unless given.
        traits : ParticipantTraits, optional
            The person (default: the session's).
        stop_event : threading.Event, optional
            The operator's stop: the recording ends cleanly at once.
        calibration : ArCalibration, optional
            Real time only: use these transforms instead of ``calibration_path`` (the simulated rig's
            ground truth when the calibration step was skipped).

        Returns
        -------
        dict
            ``n_rows``, ``n_invalid``, ``invalid_fraction``, ``fraction_feasible``, ``duration_s``
            (by frame numbers), ``n_frames_planned``, ``clean_stop``, ``stop_reason``, ``stopped_early``,
            ``wall_s``, ``cpu_s`` (this process; in real time the capture process's is not counted),
            ``simulator_cpu_s``, ``sidecar``.

        Raises
        ------
        DeviceError
            The simulator or the tracker connection failed; rows written before the failure are kept
            (``clean_stop: false``) and the next call starts a fresh simulator.
        StudyError
            The calibration lacks a section the AR stage needs.
        """
        calibration_path = Path(calibration_path)
        with self._lock:
            wall0, cpu0 = time.perf_counter(), time.process_time()
            self.start()
            assert self.sim is not None and self.config is not None
            sim_cpu0 = _process_cpu_s(self.sim.pid)
            # the calibration before the demo is queued: a bad one costs nothing
            ar_calibration, stage = (
                (calibration, None) if calibration is not None else self._stage_for(calibration_path)
            )
            demo = SessionDemo(int(demo_seed), int(repetition), traits)
            try:
                n_frames = self.sim.queue_demo(demo)
                if self.tracker is not None and self.tracker.connected:
                    self.tracker.restart_tracking()  # TSTOP, TSTART: the queued demonstration begins
                elif self.tracker is not None:
                    self.tracker.connect()  # ... ending with TSTART
            except DeviceError:
                self._drop_devices()
                raise
            t = self.protocol.tracker
            clock = self.clock.value
            wall = self.clock is Clock.WALL
            how = "wall clock, the recording pipeline in its own process" if wall else "lock-step clock"
            side_meta = {
                "source_device": f"{self.config.describe()}, CAPI simulator ({how}, one demonstration per TSTART)",
                "synthetic": True,
                "calibration": calibration.source if calibration is not None else str(calibration_path),
                **dict(meta or {}),
            }
            side_meta.setdefault(
                "capi_simulation",
                {
                    "model": "study.sim.capi per_tstart demonstration of study.sim.participant (M2)",
                    "clock": clock,
                    "transport": self.transport,
                    "tracker_model": self.model,
                    "rate_hz": float(t.rate_hz),
                    "noise_rms_mm": float(t.noise_rms_mm),
                    "demo_seed": int(demo_seed),
                    "repetition": int(repetition),
                    "contour_fraction": self.scenario.contour_fraction,
                },
            )
            publish = self.server.publish if self.server is not None else None
            if self.clock is Clock.WALL:  # the lab console's M2 path: the driver in a capture process
                spec = PipelineSpec(self.config, ArStageSpec(self.protocol, ar_calibration), clock=Clock.WALL)
                result = record(
                    spec,
                    path,
                    side_meta,
                    placement=Placement.CHILD,
                    scheduling=Scheduling.FIFO,
                    stop_event=stop_event,
                    n_frames=n_frames,
                    publish=publish,
                    on_frame=self._on_frame,
                    on_pid=lambda pid: setattr(self, "capture_pid", pid),
                )
            else:
                if stage is None:
                    stage = ArStageSpec(self.protocol, ar_calibration).build(publish, self._on_frame, pack_lazily=True)
                spec = PipelineSpec(self.tracker, stage, clock=Clock.LOCKSTEP, close_source=False)
                result = record(spec, path, side_meta, stop_event=stop_event, n_frames=n_frames)
            side, error = result.sidecar, result.error
            sim_cpu1 = _process_cpu_s(self.sim.pid) if self.sim is not None else None
            if error is not None:
                self._drop_devices()
                raise DeviceError(
                    f"{path}: the tracker connection failed during the M2 demonstration ({error}); "
                    f"the {side.get('n_rows', 0)} rows recorded are kept"
                ) from None
            self.n_recorded += 1
            n_rows = int(side.get("n_rows") or 0)
            n_invalid = int(side.get("n_invalid") or 0)
            rate = float(t.rate_hz)
            summary = {
                "n_rows": n_rows,
                "n_invalid": n_invalid,
                "invalid_fraction": n_invalid / max(n_rows, 1),
                "fraction_feasible": (side.get("feasibility") or {}).get("fraction_feasible"),
                "duration_s": max(n_rows - 1, 0) / rate,
                "n_frames_planned": n_frames,
                "clean_stop": bool(side.get("clean_stop")),
                "stop_reason": side.get("stop_reason"),
                "stopped_early": n_rows < n_frames,
                "wall_s": time.perf_counter() - wall0,
                "cpu_s": time.process_time() - cpu0,
                "simulator_cpu_s": None if sim_cpu0 is None or sim_cpu1 is None else sim_cpu1 - sim_cpu0,
                "sidecar": side,
            }
            log.info(
                "%s: %d rows over CAPI (%s, %s clock) in %.2f s wall, %.2f s CPU",
                path,
                n_rows,
                self.transport,
                clock,
                summary["wall_s"],
                summary["cpu_s"],
            )
            return summary


def record_m2_over_capi(
    path: str | Path,
    *,
    protocol: Protocol | str | Path | None = None,
    calibration_path: str | Path,
    traits: ParticipantTraits,
    demo_seed: int,
    repetition: int = 1,
    meta: Mapping[str, Any] | None = None,
    session: M2CapiSession | None = None,
    stop_event: threading.Event | None = None,
) -> dict[str, Any]:
    """Record one simulated M2 demonstration over the CAPI wire (:meth:`M2CapiSession.record`).

    With ``session`` the demonstration is recorded on it (one simulator process for many
    demonstrations); without, a session is started for this one demonstration and closed after it
    (a simulator start costs about a second).
    """
    if session is not None:
        return session.record(
            path,
            calibration_path=calibration_path,
            demo_seed=demo_seed,
            repetition=repetition,
            meta=meta,
            traits=traits,
            stop_event=stop_event,
        )
    with M2CapiSession(protocol, traits=traits) as own:
        return record_m2_over_capi(
            path,
            calibration_path=calibration_path,
            traits=traits,
            demo_seed=demo_seed,
            repetition=repetition,
            meta=meta,
            session=own,
            stop_event=stop_event,
        )
