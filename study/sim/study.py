"""Stage providers for simulated participants (``study demo``, tests, trying the console without a lab).

The simulated setup (:meth:`SimulatedStudy.providers`) has a provider for every stage:

* calibration: the simulated pivot, eye-to-hand and headset procedures on the simulated rig
  (:func:`study.sim.calibration_procedures.run_simulated_calibration`), writing ``calibration.json``;
* demonstrations: the participant model sampled at each device's rate (below);
* NASA-TLX: the answer model of :mod:`study.sim.tlx_model`;
* learning: :func:`study.learning.store.learn_for_participant` (GMM/GMR) on the accepted demos;
* reproduction: :func:`study.sim.scene_reproduce.reproduce_for_participant` (the RCM-constrained
  controller on the learned trajectory, once with eq. (15) as printed and once with task priority,
  each run's PyBullet replay check and, optionally, its replay video);
* shared control (the protocol's optional M3 condition): one run per call of
  :func:`study.robot.shared.reproduce_shared` on the learned ``gmr.tsv`` with the simulated operator
  (:mod:`study.sim.operator`) correcting it towards the contour, written with
  :func:`study.robot.runfile.write_run` (:meth:`SimulatedStudy.shared_control`).

:class:`SimulatedStudy` derives each participant's traits (:mod:`study.sim.participant`) and TLX
answering style (:mod:`study.sim.tlx_model`) from the study seed and the pseudonym, so a resumed
session continues with the same simulated person.  The demonstrations:

* M2 (tracked probe), by default (``demo_source="devices"``): over the real tracker path
  (:class:`study.sim.capi_session.M2CapiSession`): the CAPI simulator process on its lock-step
  clock tracing the participant's demonstration from the recording's ``TSTART``, read by the Polaris
  driver on the unmodified NDI client, through the recording pipeline with the AR stage (tip by
  eq. (1) through the session's calibration, the RCM-constrained configuration and its feasibility,
  the OpenIGTLink stream); one simulator process and connection serve the whole study.  With
  ``demo_source="model"`` the same model poses as a replay source through the same pipeline and
  stage (:meth:`SimulatedStudy._record_model`), without the CAPI link;
* M1 (hand-guided robot), by default (``demo_source="devices"``): the virtual KRC over FRI on loopback in
  lock-step (its simulated clock: the same packets and handshake as a lab session, faster than real
  time), recorded by the FRI recorder (:func:`study.sim.krc.process.simulated_robot_demo`): each
  demonstration is one KRL session MON -> CMD (gravity compensation) -> friClose of a virtual KRC
  process that serves the study's demonstrations one after another
  (:class:`study.sim.krc.process.KrcServer`), at the demo FRI cycle ``fri_cycle_ms``
  (:data:`DEMO_FRI_CYCLE_MS` by default; the protocol's 1 ms cycle does not fit a whole study in the
  time budget, ``docs/session.md``).  With ``device_clock=Clock.WALL`` a KRC process per demonstration in
  real time at the protocol's cycle instead.  With ``demo_source="model"`` (quick looks, or when the demos
  are paced by ``time_scale``) the model with the arm's response
  (:func:`study.sim.participant.arm_response`) and the robot's measurement noise at the protocol's
  FRI rate, through the recording pipeline (:mod:`study.recording`).

Sidecars name the path each recording took in ``source_device``.

Everything written is marked synthetic.  With ``time_scale`` the model's samples are written at the
pace of a real recording (``1.0``) or that many times faster, and the stop event is honoured
mid-demo, like a device recorder (M2 then takes the model path too, paced on the wall clock, through
the same AR stage); without it, a demonstration is written as fast as it goes.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import zlib
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from study.errors import DeviceError
from study.protocol import Modality, Protocol
from study.recording import Clock
from study.session.providers import (
    CalibrationRequest,
    DemoRequest,
    LearningRequest,
    ReproductionRequest,
    SharedControlRequest,
    SharedRunResult,
    StageProviders,
    TlxRequest,
)
from study.sim.participant import ParticipantTraits, arm_response, demonstrate
from study.sim.tlx_model import TlxPerson, answer_tlx

__all__ = [
    "DEMO_FRI_CYCLE_MS",
    "FRI_POSITION_NOISE_RMS_MM",
    "DEMO_SOURCES",
    "LiveArDemos",
    "SimulatedStudy",
    "review_by_occlusion",
]

log = logging.getLogger(__name__)

#: RMS (3D) of the robot's measured tip position (joint-encoder resolution through the kinematic
#: model, about a micrometre).  L_tra at 1 kHz is very sensitive to it: see docs/session.md.
FRI_POSITION_NOISE_RMS_MM = 0.001
MOTION_RATE_HZ = 200.0
#: FRI cycle (ms) of the lock-step M1 recordings of a simulated study (docs/session.md: measured so
#: that ``study demo --participants 10`` stays within its time budget; the protocol's cycle is 1 ms)
DEMO_FRI_CYCLE_MS = 5.0
DEMO_SOURCES = ("devices", "model")


#: niceness of the worker processes (``workers > 1``): their learning and reproductions fill the
#: cores the devices' lock-step round trips leave idle, and never slow those down
WORKER_NICENESS = 10

#: PyBullet's client table is not documented as thread-safe: this process checks one run at a time
_PYBULLET_LOCK = threading.Lock()


def _key(text: str) -> int:
    return zlib.crc32(text.encode("utf-8"))


@dataclass
class SimulatedStudy:
    """The simulated population of one study run.

    Parameters
    ----------
    protocol : Protocol
    seed : int
        Seeds every person and every demonstration (with the pseudonym, modality and demo number).
    time_scale : float, optional
        None: write demos as fast as possible; 1.0: at the pace of a real recording; 10: ten times
        faster than real time.
        With a ``time_scale`` M1 takes the model path (paced) unless ``device_clock=Clock.WALL``.
    fri_noise_rms_mm : float
        Measurement noise of the robot tip (M1) when it is not recorded over FRI.
    replay_videos : bool
        Also render each reproduction's ``replay-<k>.gif`` (about 2 s each).
    demo_source : {"devices", "model"}
        ``devices``: M1 over FRI from the virtual KRC (lock-step unless ``device_clock=Clock.WALL``) and M2
        over CAPI from the tracker simulator (lock-step); ``model``: both from the participant model
        directly, no device protocol (M2 still through the AR stage).
    device_clock : Clock
        The simulated devices' clock: ``LOCKSTEP`` (default), or ``WALL`` to record M1 over FRI in real
        time at the protocol's cycle (about 25 s per demo), one KRC process each.
    fri_cycle_ms : float, optional
        The FRI cycle of lock-step M1 recordings, 1--10 ms (default :data:`DEMO_FRI_CYCLE_MS`).
    workers : int
        1 (default): learn and reproduce in this process; more: in that many worker processes
        (spawned at the first use, once per study, at :data:`WORKER_NICENESS`), each
        reproduction's two runs at once.  The
        results are the same (each is a pure function of its input files and the protocol).

    Call :meth:`close` (or use it as a context manager) to stop the virtual KRC it started; a KRC
    left running ends by itself when this process exits.  It records one demonstration at a time
    (a session runner's demos are sequential; one KRC server serves them all).
    """

    protocol: Protocol
    seed: int = 0
    time_scale: float | None = None
    fri_noise_rms_mm: float = FRI_POSITION_NOISE_RMS_MM
    replay_videos: bool = False
    demo_source: str = "devices"
    device_clock: Clock = Clock.LOCKSTEP
    fri_cycle_ms: float | None = None
    workers: int = 1
    _contour: np.ndarray | None = field(default=None, init=False, repr=False)
    _krc: Any = field(default=None, init=False, repr=False)
    _krc_lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)
    _m2: Any = field(default=None, init=False, repr=False)
    #: held while the tracker simulator starts (a second or two) or is replaced, not the KRC's lock
    _m2_lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)
    _calibration_attempts: dict[str, int] = field(default_factory=dict, init=False, repr=False)
    _pool: Any = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.demo_source not in DEMO_SOURCES:
            raise ValueError(f"demo_source: expected one of {', '.join(DEMO_SOURCES)}, got {self.demo_source!r}")
        self.device_clock = Clock(self.device_clock)
        if self.fri_cycle_ms is not None and not 1.0 <= float(self.fri_cycle_ms) <= 10.0:
            raise ValueError(f"fri_cycle_ms: the FRI cycle is 1-10 ms, got {self.fri_cycle_ms:g}")
        if self.workers < 1:
            raise ValueError(f"workers: at least 1, got {self.workers}")

    @property
    def demo_fri_cycle_ms(self) -> float:
        """The FRI cycle (ms) M1 is recorded at: the protocol's in real time, else the demo cycle."""
        if self.device_clock is Clock.WALL:
            return float(self.protocol.robot.fri_cycle_ms)
        return float(self.fri_cycle_ms if self.fri_cycle_ms is not None else DEMO_FRI_CYCLE_MS)

    def m1_over_fri(self) -> bool:
        """True if M1 demos are recorded over FRI (the devices rig, unpaced or in real time)."""
        return self.demo_source == "devices" and (self.device_clock is Clock.WALL or self.time_scale is None)

    def m2_over_capi(self) -> bool:
        """True if M2 demos are recorded over the CAPI wire (the devices rig, unpaced)."""
        return self.demo_source == "devices" and self.time_scale is None

    def close(self) -> None:
        """Stop the virtual KRC server, the tracker simulator and the workers (safe to call twice)."""
        with self._krc_lock:
            if self._pool is not None:
                self._pool.shutdown(cancel_futures=True)
                self._pool = None
            if self._krc is not None:
                self._krc.stop()
                self._krc = None
        with self._m2_lock:  # (waits for a start in progress, so that no simulator outlives the study)
            if self._m2 is not None:
                self._m2.close()
                self._m2 = None

    def __enter__(self) -> SimulatedStudy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- people ---------------------------------------------------------------------------
    def rng(self, *parts: str | int) -> np.random.Generator:
        """A generator for one purpose, reproducible from the seed and ``parts``."""
        return np.random.default_rng([self.seed, *(_key(p) if isinstance(p, str) else int(p) for p in parts)])

    def traits(self, participant_id: str) -> ParticipantTraits:
        return ParticipantTraits.sample(self.rng("traits", participant_id))

    def tlx_person(self, participant_id: str) -> TlxPerson:
        return TlxPerson.sample(self.rng("tlx-person", participant_id))

    def demographics(self, index: int) -> dict[str, Any]:
        """Age, sex and handedness of the ``index``-th simulated participant (a population like the paper's)."""
        rng = self.rng("demographics", index)
        return {
            "age": int(rng.integers(24, 32)),
            "sex": "f" if rng.random() < 0.2 else "m",
            "handedness": "left" if rng.random() < 0.1 else "right",
        }

    @property
    def contour_mm(self) -> np.ndarray:
        if self._contour is None:
            self._contour = self.protocol.contour.sample(600)
        return self._contour

    # -- devices --------------------------------------------------------------------------
    def device(self, modality: Modality) -> tuple[float, float, str]:
        """(rate Hz, 3D RMS noise mm, source description) of the device that records ``modality``."""
        if "robot" in modality.devices:
            rate = 1000.0 / self.protocol.robot.fri_cycle_ms
            return (
                rate,
                self.fri_noise_rms_mm,
                f"{self.protocol.robot.model} measured tip (simulated participant model, no FRI link)",
            )
        if "tracker" in modality.devices:
            t = self.protocol.tracker
            return t.rate_hz, t.noise_rms_mm, f"{t.type} probe tip (simulated participant model, no CAPI link)"
        raise ValueError(f"modality {modality.id} records from neither the robot nor the tracker ({modality.devices})")

    def _submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Future:
        """Run ``fn(*args, **kwargs)`` in a worker process (``workers > 1``) or here; a future of its result."""
        if self.workers == 1:
            done: Future = Future()
            try:
                done.set_result(fn(*args, **kwargs))
            except Exception as exc:
                done.set_exception(exc)
            return done
        with self._krc_lock:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    self.workers,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=os.nice,  # behind the devices' lock-step chain, which the study waits on
                    initargs=(WORKER_NICENESS,),
                )
            return self._pool.submit(fn, *args, **kwargs)

    # -- providers ------------------------------------------------------------------------
    def providers(self, *, calibrate: bool = True, learn: bool = True, reproduce: bool = True) -> StageProviders:
        """The simulated setup; switch off the slower stages for quick runs (they are then skipped)."""
        return StageProviders(
            calibrate=self.calibrate if calibrate else None,
            record_demo=self.record_demo,
            answer_tlx=self.answer_tlx,
            learn=self.learn if learn else None,
            reproduce=self.reproduce if reproduce else None,
            shared_control=self.shared_control if self.protocol.shared_control is not None else None,
            name="simulated",
        )

    def calibrate(self, request: CalibrationRequest) -> Mapping[str, Any]:
        """Run the simulated calibration procedures (a ``calibrate`` provider)."""
        from study.sim.calibration_procedures import run_simulated_calibration

        pid = request.participant.participant_id
        # a repeated calibration is a new recording with new noise (the first attempt keeps the seed
        # it always had); counted in this process, so a resumed session starts again at attempt 1
        attempt = self._calibration_attempts.get(pid, 0) + 1
        self._calibration_attempts[pid] = attempt
        parts = ("calibration", pid) if attempt == 1 else ("calibration", pid, attempt)
        sections = run_simulated_calibration(request.path, self.protocol, self.rng(*parts))
        keys = ("rms_mm", "max_mm", "residual_rms_mm", "fre_mm", "tre_mm", "accepted")
        brief = {name: {k: v for k, v in sec.items() if k in keys} for name, sec in sections.items()}
        if "hand_eye" in sections and "validation" in sections["hand_eye"]:
            brief["hand_eye"]["validation_median_mm"] = sections["hand_eye"]["validation"].get("median_mm")
        return {"accepted": all(bool(sec.get("accepted")) for sec in sections.values()), "sections": brief}

    def learn(self, request: LearningRequest) -> Mapping[str, Any]:
        """Learn X_d by GMM/GMR from the accepted demos (a ``learn`` provider)."""
        from study.learning.store import learn_for_participant

        summary = self._submit(
            learn_for_participant,
            request.data_root,
            request.participant.participant_id,
            request.modality.id,
            plot=False,
            out_dir=request.out_dir,
        ).result()
        used = set(summary.get("demos", []))
        expected = {p.relative_to(request.data_root).as_posix() for p in request.demo_paths}
        if used and used != expected:
            log.warning("learning used %s, the session accepted %s", sorted(used), sorted(expected))
        return {k: summary.get(k) for k in ("n_components", "demos", "mean_duration_s", "max_std_mm")}

    def reproduce(self, request: ReproductionRequest) -> Mapping[str, Any]:
        """Reproduce X_d under the RCM in simulation with both null-space forms, check each run in
        the PyBullet scene and write ``run-<k>`` (eq. (15) as printed) and ``run-<k+1>`` (task
        priority): a ``reproduce`` provider, :func:`study.sim.scene_reproduce.reproduce_for_participant`
        with :data:`~study.sim.scene_reproduce.STUDY_FORMS`.

        A trajectory the controller cannot start (no feasible manual insertion) is a result, not a
        crash: it is returned as ``{"reproduced": False, "reason": ...}`` and logged.
        """
        from study.robot.errors import ReproductionError
        from study.robot.runfile import next_run_number, run_path
        from study.sim.scene_reproduce import STUDY_FORMS, reproduce_for_participant

        k = next_run_number(request.out_dir)
        meta = {"participant_id": request.participant.participant_id, "modality": request.modality.id}
        runs = [  # one run per form, run-<k+i>, as reproduce_for_participant(..., forms=STUDY_FORMS) writes them
            self._submit(
                reproduce_for_participant,
                request.gmr_path,
                request.out_dir,
                self.protocol,
                k=k + i,
                replay=self.replay_videos,
                forms=(form,),
                meta=meta,
            )
            for i, form in enumerate(STUDY_FORMS)
        ]
        try:
            summaries = [summary for run in runs for summary in run.result()]
        except ReproductionError as exc:
            log.warning("%s: %s", request.gmr_path, exc)
            return {"reproduced": False, "reason": str(exc)}
        runs = [
            {
                "run": run_path(request.out_dir, k + i).relative_to(request.data_root).as_posix(),
                **{key: summary.get(key) for key in ("secondary", "e_tra_max_mm", "e_rcm_max_mm", "completed")},
                "replay_check_ok": (summary.get("check") or {}).get("ok"),
            }
            for i, summary in enumerate(summaries)
        ]
        return {"reproduced": True, "runs": runs}

    def shared_control(self, request: SharedControlRequest) -> SharedRunResult:
        """One run of the shared-control condition with the simulated operator (a ``shared_control`` provider).

        The learned trajectory of ``request.gmr_path`` is reproduced by
        :func:`study.robot.shared.reproduce_shared` at the protocol's control period while the
        simulated operator (:func:`study.sim.operator.simulated_operator`) adds via-points on the
        contour where the trajectory strays more than the condition's ``correction_threshold_mm``
        from it; in one repetition of each participant (drawn from the seed) it also holds for
        about 1 s.  The run is written to ``request.run_path`` marked synthetic.

        Raises
        ------
        ReproductionError
            If the learned trajectory cannot be started (no manual insertion at X_d(0)).
        """
        from study.learning import GaussianTrajectory
        from study.robot.kinematics import LWR4
        from study.robot.runfile import write_run
        from study.robot.shared import reproduce_shared
        from study.sim.operator import simulated_operator
        from study.sim.scene import SceneGeometry, check_run
        from study.sim.scene_reproduce import settings_from_protocol

        cond = request.condition
        pid = request.participant.participant_id
        trajectory = GaussianTrajectory.from_tsv(request.gmr_path)
        hold_repetition = int(self.rng("shared-hold", pid).integers(1, cond.repetitions + 1))
        operator = simulated_operator(
            self.protocol,
            trajectory,
            self.rng("shared-operator", pid, request.repetition),
            repetition=request.repetition,
            hold_repetition=hold_repetition,
        )
        gmr = request.gmr_path.relative_to(request.data_root).as_posix()
        run = reproduce_shared(
            trajectory,
            self.protocol.rcm.point_mm,
            np.radians(self.protocol.robot.home_deg),
            operator=operator,
            robot=LWR4(self.protocol.tool.shaft_length_mm / 1000.0),
            settings=settings_from_protocol(self.protocol),
            sd_mm=cond.via_point_sd_mm,
            shared_meta={"condition": cond.id, "gmr": gmr},
        )
        # the PyBullet check of every reproduction: joint and velocity limits, collisions, the wall (one
        # at a time in this process: overlapped sessions may reach this step together)
        with _PYBULLET_LOCK:
            check = check_run(run, SceneGeometry.from_protocol(self.protocol)).summary()
        write_run(
            run,
            request.run_path,
            {
                "participant_id": pid,
                "modality": cond.id,
                "learned_from": cond.learned_from,
                "repetition": request.repetition,
                "source": gmr,
                "synthetic": True,
                "protocol": self.protocol.name,
                "home_deg": self.protocol.robot.home_deg,
                "operator": "simulated_operator",
                "replay_check": check,
            },
        )
        summary = {
            key: value
            for key, value in run.summary().items()
            if key in ("duration_s", "e_tra_max_mm", "e_rcm_max_mm", "completed", "stopped_reason")
        }
        summary["replay_check_ok"] = check["ok"]
        return SharedRunResult(path=request.run_path, shared_control=run.shared, summary=summary)

    def record_demo(self, request: DemoRequest) -> Mapping[str, Any]:
        """Record one simulated demonstration to ``request.path`` (a ``record_demo`` provider).

        M1: over FRI from the virtual KRC (lock-step, or real time with ``device_clock=Clock.WALL``), or
        with ``demo_source="model"`` or a ``time_scale`` the model with the arm's response.  M2 (unpaced,
        with a complete calibration): over CAPI from the tracker simulator through the recording
        pipeline with the AR stage, every frame solved under the RCM and recorded with its joint and
        feasibility columns; with ``demo_source="model"`` the model's samples through the same stage
        (or eq. (1) alone without the headset registration).
        """
        pid = request.participant.participant_id
        modality = request.modality
        rng = self.rng("demo", pid, modality.id, request.demo_number)
        traits = self.traits(pid)
        if "robot" in modality.devices and self.m1_over_fri():
            return self._record_over_fri(request, traits, rng)
        if "tracker" in modality.devices and self.m2_over_capi() and self._ar_calibration(request) is not None:
            return self._record_over_capi(request, traits, rng)
        motion = demonstrate(
            self.contour_mm,
            self.protocol.rcm.point_mm,
            traits,
            modality.name,
            rng,
            repetition=request.repetition,
            rate_hz=MOTION_RATE_HZ,
        )
        return self._record_model(request, motion, traits, rng)

    def start_devices(self) -> None:
        """Start the simulated devices the study's demonstrations will use, before the first one asks.

        The virtual KRC server's start (an interpreter and its imports) then overlaps the first
        participant's calibration, and the tracker simulator's (started on a thread of its own) the
        first recordings, instead of each delaying the first demonstration that needs it.  What they
        record is the same: on the lock-step clock only the recordings move the devices' time.  A
        simulator that fails to start here is logged and started again by its first demonstration,
        which then reports the error.
        """
        devices = {d for m in self.protocol.modalities for d in m.devices}
        if "robot" in devices and self.m1_over_fri() and self.device_clock is Clock.LOCKSTEP:
            self._krc_server(self.demo_fri_cycle_ms)
        if "tracker" in devices and self.m2_over_capi():
            threading.Thread(target=self._start_m2_ahead, name="tracker-simulator-start", daemon=True).start()

    def _start_m2_ahead(self) -> None:
        try:
            self._m2_session()
        except Exception as exc:  # noqa: BLE001 - the first M2 demonstration starts it again and reports
            log.info("the tracker simulator did not start ahead of the first M2 demonstration: %s", exc)

    def _m2_session(self) -> Any:
        """The running M2 CAPI session of this study (started here if there is none)."""
        from study.sim.capi_session import M2CapiSession

        with self._m2_lock:
            if self._m2 is None:
                self._m2 = M2CapiSession(self.protocol, seed=self.seed).start()
            return self._m2

    def _record_over_capi(
        self, request: DemoRequest, traits: ParticipantTraits, rng: np.random.Generator
    ) -> Mapping[str, Any]:
        """M2 over the real tracker path: CAPI simulator process (lock-step clock) -> the Polaris
        driver on the unmodified NDI client -> the recording pipeline with the AR stage (eq. (1), RCM
        solve, OpenIGTLink).  One simulator process and tracker connection serve the whole study."""
        session = self._m2_session()
        meta = {
            **request.sidecar,
            "calibration": request.calibration_path.relative_to(request.data_root).as_posix(),
            "simulation": self._simulation_meta(
                traits,
                self.protocol.tracker.noise_rms_mm,
                "probe marker pose from the CAPI simulator (lock-step clock), "
                "eq. (1) through the session's calibration",
            ),
        }
        try:
            summary = session.record(
                request.path,
                calibration_path=request.calibration_path,
                demo_seed=int(rng.integers(0, 2**31 - 1)),
                repetition=request.repetition,
                traits=traits,
                meta=meta,
                stop_event=request.stop_event,
            )
        except Exception:
            with self._m2_lock:  # a lost link: the next demo starts a fresh simulator
                if self._m2 is session:
                    self._m2 = None
            session.close()
            raise
        return {key: summary[key] for key in ("duration_s", "stopped_early", "invalid_fraction", "fraction_feasible")}

    def _simulation_meta(self, traits: ParticipantTraits, noise_rms: float, positions: str) -> dict[str, Any]:
        return {
            "model": "study.sim.participant",
            "measurement_noise_rms_mm": noise_rms,
            "seed": self.seed,
            "traits": {
                "speed_factor": traits.speed_factor,
                "precision_factor": traits.precision_factor,
                "tremor_factor": traits.tremor_factor,
                "learning_rate": traits.learning_rate,
            },
            "positions": positions,
        }

    def _ar_calibration(self, request: DemoRequest) -> Any:
        from study.calibration.store import load_calibration

        if not request.calibration_path.exists():
            return None
        cal = load_calibration(request.calibration_path)
        if cal.tracker2base is None or cal.tip_in_stylus_mm is None or cal.tracker2headset is None:
            return None
        from study.ar.stage import ArCalibration

        return ArCalibration.from_file(request.calibration_path)

    def _record_over_fri(
        self, request: DemoRequest, traits: ParticipantTraits, rng: np.random.Generator
    ) -> Mapping[str, Any]:
        """M1 from the virtual KRC over FRI on loopback: lock-step from the study's KRC server,
        or (``device_clock=Clock.WALL``) a KRC process of its own in real time."""
        from study.sim.krc.process import simulated_robot_demo

        pid = request.participant.participant_id
        cycle_ms = self.demo_fri_cycle_ms
        lockstep = self.device_clock is Clock.LOCKSTEP
        clock = "lock-step (simulated clock)" if lockstep else "real time"
        meta = {
            **request.sidecar,
            "source_device": (
                f"{self.protocol.robot.model} (FRI 1.x over UDP 127.0.0.1, virtual KRC, {clock}, {cycle_ms:g} ms cycle)"
            ),
            "calibration": "none",
            "simulation": {
                **self._simulation_meta(
                    traits, 0.0, "tool tip by forward kinematics of the joints the virtual KRC measured"
                ),
                "model": "study.sim.krc (virtual KRC, admittance arm guided by study.sim.participant)",
                "fri_clock": "lockstep" if lockstep else "wall",
                "fri_cycle_ms": cycle_ms,
                "protocol_fri_cycle_ms": float(self.protocol.robot.fri_cycle_ms),
            },
        }
        seed = int(rng.integers(0, 2**31 - 1))
        # lock-step: a KRL session of the study's KRC server; real time: a KRC process of its own
        summary, report = simulated_robot_demo(
            request.path,
            traits,
            seed=seed,
            repetition=request.repetition,
            cycle_ms=cycle_ms,
            protocol=self.protocol.path,
            modality=request.modality.id,
            extra_meta=meta,
            fifo=not lockstep,
            server=self._krc_server(cycle_ms) if lockstep else None,
            stop_event=request.stop_event,
            max_seconds=600.0 if lockstep else 120.0,
        )
        log.info(
            "%s %s demo %d over FRI (%s, %g ms): %d rows, %s",
            pid,
            request.modality.id,
            request.demo_number,
            clock,
            cycle_ms,
            summary.n_rows,
            summary.stop_reason,
        )
        return {
            "fri_cycle_ms": cycle_ms,
            "fri_clock": "lockstep" if lockstep else "wall",
            "duration_s": summary.duration_s,
            "stopped_early": not summary.clean_stop or summary.stop_reason == "stopped by the operator",
            "krc_answer_rate": report.get("answer_rate") if isinstance(report, dict) else None,
        }

    def _krc_server(self, cycle_ms: float) -> Any:
        """The running KRC server of this study (started at the first M1 demo, restarted if it died).

        One process for the whole study, as the lab's controller stays on between participants;
        every demonstration is a KRL session of its own (:class:`~study.sim.krc.process.KrcServer`).
        """
        from study.sim.krc.process import KrcServer

        with self._krc_lock:
            srv = self._krc
            if srv is not None and (srv.cycle_ms != cycle_ms or not srv.running):
                srv.stop()
                srv = None
            if srv is None:
                srv = KrcServer(cycle_ms=cycle_ms, protocol=self.protocol.path, lockstep=True).start()
                self._krc = srv
            return srv

    def _record_model(
        self, request: DemoRequest, motion: Any, traits: ParticipantTraits, rng: np.random.Generator
    ) -> Mapping[str, Any]:
        """The participant model's samples through the recording pipeline, without a device protocol.

        M2 with a complete calibration: the probe marker poses on the simulated rig with the
        tracker's noise, through the AR stage (eq. (1), RCM solve, verdict); with the pivot and
        eye-to-hand only, through eq. (1) (:class:`~study.recording.PoseRows`); without them, and for
        M1 (the arm's response to the hand, with the robot's measurement noise), the tip in {B}
        (:class:`~study.recording.TipRows`).  Unpaced on the lock-step clock, or paced at
        ``time_scale`` on the wall clock (the operator's stop is honoured mid-demo).
        """
        from study.ar.stage import ArCalibration, ArStageSpec
        from study.calibration.store import load_calibration
        from study.devices.base import FrameStatus, PoseFrame
        from study.recording import Clock, PipelineSpec, Placement, PoseRows, TipRows, record
        from study.sim.rig import SimulatedRig
        from study.sim.sources import ReplaySource, simulated_probe_frames

        modality = request.modality
        rate, noise_rms, source = self.device(modality)
        cal = load_calibration(request.calibration_path) if request.calibration_path.exists() else None
        calibrated = cal is not None and cal.tracker2base is not None and cal.tip_in_stylus_mm is not None
        rel_cal = request.calibration_path.relative_to(request.data_root).as_posix()
        stage: Any
        if "tracker" in modality.devices and calibrated:
            first = int(rng.integers(1000, 100000))
            frames = simulated_probe_frames(
                motion, SimulatedRig.default(), rate, rng, noise_rms_mm=noise_rms, first_frame=first, occlusion=True
            )
            assert cal is not None
            if cal.tracker2headset is not None:
                stage = ArStageSpec(self.protocol, ArCalibration.from_file(request.calibration_path)).build()
                how = "AR stage"
            else:
                stage = PoseRows(cal)
                how = "eq. (1)"
            source = f"{self.protocol.tracker.type} probe (simulated participant model through the {how}, no CAPI link)"
            positions = (
                "probe marker pose on the simulated rig with tracker "
                "noise, mapped by eq. (1) through the session's calibration"
            )
            calibration = rel_cal
        else:
            if "robot" in modality.devices:
                motion = arm_response(motion)  # the arm's inertia between the hand and the measured tip
            t = np.arange(0.0, motion.duration_s, 1.0 / rate)
            tip, _ = motion.at(t)
            tip = tip + rng.normal(scale=noise_rms / np.sqrt(3.0), size=tip.shape)
            hidden = motion.occluded_at(t) if "tracker" in modality.devices else np.zeros(len(t), dtype=bool)
            first = int(rng.integers(1000, 100000))
            frames = []
            for i in range(len(t)):
                pose = None if hidden[i] else np.eye(4)
                if pose is not None:
                    pose[:3, 3] = tip[i]
                status = FrameStatus.MISSING if hidden[i] else FrameStatus.OK
                frames.append([PoseFrame(first + i, 0.0, "tip", pose, float("nan"), status)])
            stage = TipRows()
            positions = "true tip in {B} plus measurement noise"
            calibration = "none"
        meta = {
            **request.sidecar,
            "source_device": source,
            "rate_hz": rate,
            "frame": "base",
            "calibration": calibration,
            "synthetic": True,
            "simulation": self._simulation_meta(traits, noise_rms, positions),
        }
        paced = self.time_scale is not None
        replay = ReplaySource(frames, rate, speed=self.time_scale if paced else None, name="simulated participant")
        tool = frames[0][0].tool_id if frames else "probe"
        spec = PipelineSpec(replay, stage, clock=Clock.WALL if paced else Clock.LOCKSTEP, tool_id=tool)
        result = record(spec, request.path, meta, placement=Placement.IN_PROCESS, stop_event=request.stop_event)
        if result.error is not None:
            raise DeviceError(f"{request.path}: the simulated demonstration failed: {result.error}")
        out: dict[str, Any] = {
            "duration_s": result.duration_s,
            "stopped_early": result.stop_reason == "stopped by the operator",
            "invalid_fraction": result.n_invalid / max(result.n_rows, 1),
        }
        if "feasibility" in result.sidecar:
            out["fraction_feasible"] = result.sidecar["feasibility"].get("fraction_feasible")
        return out

    def answer_tlx(self, request: TlxRequest) -> None:
        """Fill in the NASA-TLX as the simulated person would (an ``answer_tlx`` provider)."""
        pid = request.participant.participant_id
        person = self.tlx_person(pid)
        answer_tlx(request.form, person, request.modality.name, self.rng("tlx", pid, request.modality.id))


def review_by_occlusion(max_invalid_fraction: float = 0.15):
    """A simulated operator's review: discard a demo whose markers were hidden too long.

    Returns a callable ``review(request, meta) -> reason or None`` for
    :func:`study.session.autopilot.run_headless`.
    """

    def review(request: DemoRequest, meta: Mapping[str, Any]) -> str | None:
        n, bad = meta.get("n_rows") or 0, meta.get("n_invalid") or 0
        if n and bad / n > max_invalid_fraction:
            return f"probe markers occluded for {100.0 * bad / n:.0f} % of the samples"
        return None

    return review


class LiveArDemos:
    """The simulated rig's M2 ``record_demo`` provider in real time: the lab's M2 path against the CAPI simulator.

    Each demonstration of the simulated participant (the same person, seeds and repetition as
    :class:`SimulatedStudy` draws for it) is queued on a CAPI simulator process on its wall clock and
    recorded as the lab console records a Polaris (:class:`~study.sim.capi_session.M2CapiSession`
    with ``Clock.WALL``): the recording pipeline with the AR stage in a capture process of its own,
    through the real driver and the participant's ``calibration.json`` (the rig's ground truth if
    the calibration was skipped), every solved frame streamed on ``server``.  The recording ends
    when the person reaches the end dot or the operator stops it.

    Parameters
    ----------
    study : SimulatedStudy
    server : HeadsetServer, optional
        Where the frames are published (the console's headset server).
    rig : SimulatedRig, optional
        Ground truth the simulated tracker sees (default :meth:`SimulatedRig.default`).
    """

    def __init__(self, study: SimulatedStudy, server: Any = None, rig: Any = None) -> None:
        from study.sim.rig import SimulatedRig

        self.study = study
        self.server = server
        self.rig = rig or SimulatedRig.default()
        self.session: Any = None  # the M2CapiSession, started with the first demonstration
        self._lock = threading.Lock()

    @property
    def latest(self) -> Any:
        """The newest frame the capture process solved (None before the first)."""
        return getattr(self.session, "latest", None)

    def __call__(self, request: DemoRequest) -> Mapping[str, Any]:
        from study.recording import Clock
        from study.sim.capi_session import M2CapiSession
        from study.sim.sources import rig_calibration

        proto = self.study.protocol
        pid = request.participant.participant_id
        rng = self.study.rng("demo", pid, request.modality.id, request.demo_number)  # SimulatedStudy's seeds
        calibration = None if request.calibration_path.exists() else rig_calibration(self.rig)
        meta = {
            **request.sidecar,
            "calibration": (
                request.calibration_path.relative_to(request.data_root).as_posix()
                if calibration is None
                else "none (simulated rig ground truth)"
            ),
        }
        with self._lock:  # one recording at a time streams to the server
            if self.session is None:
                self.session = M2CapiSession(proto, seed=self.study.seed, clock=Clock.WALL, server=self.server)
            try:
                summary = self.session.record(
                    request.path,
                    calibration_path=request.calibration_path,
                    calibration=calibration,
                    demo_seed=int(rng.integers(0, 2**31 - 1)),
                    repetition=request.repetition,
                    traits=self.study.traits(pid),
                    meta=meta,
                    stop_event=request.stop_event,
                )
            except DeviceError:
                self.close()  # the next demonstration starts a fresh simulator
                raise
        return {
            key: summary[key]
            for key in ("duration_s", "stopped_early", "invalid_fraction", "fraction_feasible", "clean_stop")
        }

    def close(self) -> None:
        """Stop the simulator (safe to call twice)."""
        if self.session is not None:
            self.session.close()
            self.session = None
