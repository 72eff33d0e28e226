"""``study demo``: a whole simulated study, end to end, into ``<out>/participants/``.

Enrols N simulated participants (pseudonyms, demographics like the paper's, counterbalanced modality
order) and runs every stage of each one's session with the session runner and the simulated
providers (``study.sim.study.SimulatedStudy``), showing progress on stderr, then writes the study
report (``analysis.report.build_report``) into ``<out>/report/``.  Everything it writes is marked
synthetic.

``--shared-control`` enables the protocol's shared-control condition (``[shared_control]``, issue #20)
for this study: after the reproductions each participant has the condition's adapted runs with the
simulated operator (``sub-<id>/M3/run-<k>``) and its NASA-TLX; each session log's ``session_started``
record names the condition, and its plan ends with ``shared:M3`` and ``tlx:M3``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from study.commands import args as types
from study.errors import StudyError
from study.protocol import Protocol, default_protocol_path, load_protocol, with_shared_control
from study.recording import Clock
from study.session import (
    ParticipantRegistry,
    SessionEvent,
    SessionRunner,
    SessionState,
    StageProviders,
    StepKind,
    run_headless,
)
from study.sim.study import DEMO_FRI_CYCLE_MS, DEMO_SOURCES, SimulatedStudy, review_by_occlusion

DEFAULT_OUT = Path("study-output")


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    p = sub.add_parser("demo", help="run a whole simulated study end to end (the README's main job)")
    p.add_argument(
        "--participants", type=types.positive_int, default=10, help="number of simulated participants (default 10)"
    )
    p.add_argument(
        "--seed", type=types.non_negative_int, default=0, help="random seed of the simulated study (default 0)"
    )
    p.add_argument("--out", type=types.output_dir, default=DEFAULT_OUT, help=f"output folder (default ./{DEFAULT_OUT})")
    p.add_argument(
        "--protocol", default=str(default_protocol_path()), help="protocol file (default: the paper's study)"
    )
    p.add_argument("--no-report", action="store_true", help="write the participants/ tree only, not <out>/report/")
    p.add_argument(
        "--demo-source",
        choices=DEMO_SOURCES,
        default="devices",
        help=(
            "devices (default): M1 hand-guided over FRI from the virtual KRC and M2 over CAPI from the tracker "
            "simulator, both in lock-step; model: both from the participant model, no device protocol (quick looks)"
        ),
    )
    p.add_argument(
        "--fri-cycle-ms",
        type=types.ranged_float(1.0, 10.0, "an FRI cycle of 1-10 ms"),
        default=DEMO_FRI_CYCLE_MS,
        metavar="MS",
        help=(
            "FRI cycle of the lock-step M1 recordings, 1-10 ms (default "
            f"{DEMO_FRI_CYCLE_MS:g}; the protocol's cycle takes too long for a whole study)"
        ),
    )
    p.add_argument(
        "--device-clock",
        choices=[c.value for c in Clock],
        default=Clock.LOCKSTEP.value,
        help=(
            "the simulated devices' clock: lockstep (default) or wall (M1 over FRI in real time "
            "at the protocol's cycle, about 25 s per demo; needs SCHED_FIFO on a busy machine)"
        ),
    )
    p.add_argument(
        "--replay-videos", action="store_true", help="also render reproduction/replay-<k>.gif (about 2 s each)"
    )
    p.add_argument(
        "--shared-control",
        action="store_true",
        help=(
            "enable the protocol's shared-control condition (M3: reproductions adjusted online by the "
            "simulated operator, with its NASA-TLX), off in the paper's protocol"
        ),
    )
    p.add_argument(
        "--jobs",
        type=types.positive_int,
        default=None,
        metavar="N",
        help=(
            "worker processes for the learning and reproductions, which then overlap the next "
            "participant's recordings (default: one per CPU core, 1 with --device-clock wall); "
            "the files are the same for any N"
        ),
    )
    p.set_defaults(func=_run)


def default_jobs(device_clock: Clock) -> int:
    """Workers of a ``study demo`` by default: one per usable core; none besides this process for
    real-time recordings, which must not share the cores with another participant's reproductions."""
    if device_clock is Clock.WALL:
        return 1
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def run_demo(
    out: Path,
    n_participants: int,
    seed: int,
    proto: Protocol,
    *,
    progress: Callable[[str], None] | None = None,
    providers: Callable[[SimulatedStudy], StageProviders] | None = None,
    replay_videos: bool = False,
    demo_source: str = "devices",
    fri_cycle_ms: float | None = None,
    device_clock: Clock = Clock.LOCKSTEP,
    jobs: int = 1,
    devices_done: Callable[[], None] | None = None,
) -> Path:
    """Run a simulated study into ``out/participants``; returns that data root.

    Parameters
    ----------
    out : Path
        Output folder; ``out/participants`` must not hold data yet (nothing is overwritten).
    n_participants : int
        How many simulated participants to enrol and run (>= 1).
    seed : int
        Seeds the whole simulated study.
    proto : Protocol
    progress : callable, optional
        Called with a one-line progress text after each step and demonstration.
    providers : callable, optional
        Builds the stage providers from the :class:`SimulatedStudy` (default: its own
        providers for every stage).
    replay_videos : bool
        Render each reproduction's replay GIF.
    demo_source : {"devices", "model"}
        ``devices``: M1 over FRI from the virtual KRC and M2 over CAPI from the tracker simulator (one
        process each for the study); ``model``: both from the participant model (no device protocol).
    fri_cycle_ms : float, optional
        FRI cycle of the lock-step M1 recordings (default
        :data:`~study.sim.study.DEMO_FRI_CYCLE_MS`).
    device_clock : Clock
        ``WALL``: record M1 over FRI in real time at the protocol's cycle (default ``LOCKSTEP``).
    jobs : int
        Worker processes for the learning and the reproductions (default 1: everything in this
        process, one participant after the other).  With more, the sessions overlap: each one's
        calibration runs while the one before it records, its demonstrations start once the one
        before it has recorded its last, and its learning and reproductions run in the workers
        while the next one records.  The devices still serve one participant at a time in
        enrolment order, so the files are the same for any ``jobs``.
    devices_done : callable, optional
        Called once, when the last participant has recorded the last demonstration (with ``jobs``
        > 1 the learning and reproductions may still be running in the workers then).

    Raises
    ------
    StudyError
        If ``out/participants`` already holds data, or a session does not complete.
    """
    if n_participants < 1:
        raise StudyError(f"--participants must be at least 1, got {n_participants}")
    if jobs < 1:
        raise StudyError(f"--jobs must be at least 1, got {jobs}")
    root = Path(out) / "participants"
    if root.exists() and any(root.iterdir()):
        raise StudyError(f"{root} already holds data; choose another --out folder (data is never overwritten)")
    sim = SimulatedStudy(
        proto,
        seed=seed,
        replay_videos=replay_videos,
        demo_source=demo_source,
        fri_cycle_ms=fri_cycle_ms,
        device_clock=device_clock,
        workers=jobs,
    )
    reg = ParticipantRegistry(root, proto)
    people = [reg.enrol(consent=True, synthetic=True, **sim.demographics(i)) for i in range(n_participants)]
    plan = _Plan([p.participant_id for p in people], progress)
    with sim:
        sim.start_devices()
        if jobs == 1:
            for pid in plan.ids:
                _run_participant(root, proto, sim, pid, providers, plan.event)
            if devices_done is not None:
                devices_done()
        else:
            _run_overlapped(root, proto, sim, plan, providers, devices_done)
    return root


class _Plan:
    """Progress of the whole study: the step counts and the line each event prints (thread-safe)."""

    def __init__(self, ids: list[str], progress: Callable[[str], None] | None) -> None:
        self.ids = ids
        self.progress = progress
        self.total_steps = 0
        self.done_steps = 0
        self._lock = threading.Lock()

    def event(self, pid: str, event: SessionEvent, n_steps: int) -> None:
        r = event.record
        i = f"{self.ids.index(pid) + 1}/{len(self.ids)} {pid}"
        with self._lock:
            self.total_steps = n_steps * len(self.ids)
            if event.kind in ("step_completed", "step_skipped"):
                self.done_steps += 1
                text = f"{i} {r['step']} {event.kind[5:]}"
            elif event.kind in ("demo_completed", "demo_discarded"):
                text = f"{i} {r['modality']} demo {r['demo']} {event.kind[5:]}"
            else:
                return
            if self.progress is not None:
                self.progress(_bar(self.done_steps, self.total_steps, text))


class _Turn:
    """A participant's turn at the simulated devices in overlapped sessions.

    ``recording`` is set when its first demonstration starts and ``done`` after its last
    demonstration step (both also when its session ends, however it ends); ``after`` is the
    turn before it, whose ``done`` its calibration result and its first demonstration wait for.
    """

    def __init__(self, after: _Turn | None) -> None:
        self.after = after
        self.recording = threading.Event()
        self.done = threading.Event()

    def wait(self) -> None:
        if self.after is not None:
            self.after.done.wait()

    def gate(self, providers: StageProviders) -> StageProviders:
        """``providers`` whose calibration returns and whose demonstrations start only in this turn."""
        calibrate, record_demo = providers.calibrate, providers.record_demo

        def calibrate_then_wait(request: Any) -> Any:
            result = calibrate(request)
            self.wait()
            return result

        def record_in_turn(request: Any) -> Any:
            self.wait()
            self.recording.set()
            return record_demo(request)

        return replace(
            providers,
            calibrate=None if calibrate is None else calibrate_then_wait,
            record_demo=None if record_demo is None else record_in_turn,
        )

    def end(self) -> None:
        self.recording.set()
        self.done.set()


def _run_participant(
    root: Path,
    proto: Protocol,
    sim: SimulatedStudy,
    pid: str,
    providers: Callable[[SimulatedStudy], StageProviders] | None,
    event: Callable[[str, SessionEvent, int], None],
    turn: _Turn | None = None,
) -> None:
    """Run one participant's whole session, in its ``turn`` at the devices if given."""
    try:
        stages = (providers or (lambda s: s.providers()))(sim)
        if turn is not None:
            stages = turn.gate(stages)
        runner = SessionRunner(root, proto, pid, stages, rng=sim.rng("tlx-form", pid))
        n_steps = len(runner.steps)
        ids = [step.id for step in runner.steps]
        last_demos = max((i for i, step in enumerate(runner.steps) if step.kind is StepKind.DEMOS), default=-1)

        def report(ev: SessionEvent) -> None:
            event(pid, ev, n_steps)
            if turn is not None and ev.kind in ("step_completed", "step_skipped"):
                if ids.index(ev.record["step"]) >= last_demos:
                    turn.end()

        runner.subscribe(report)
        runner.start()
        state = run_headless(runner, review=review_by_occlusion())
    finally:
        if turn is not None:
            turn.end()
    if state is not SessionState.COMPLETED:
        raise StudyError(f"{pid}: the simulated session ended {state.value}; see {runner.log.path}")


def _run_overlapped(
    root: Path,
    proto: Protocol,
    sim: SimulatedStudy,
    plan: _Plan,
    providers: Callable[[SimulatedStudy], StageProviders] | None,
    devices_done: Callable[[], None] | None = None,
) -> None:
    """Run the sessions overlapped, each participant's demonstrations in its turn (:class:`_Turn`).

    The simulated devices serve one participant at a time in enrolment order, exactly as one after
    the other.  What overlaps: the next participant's calibration (started when the previous one
    starts recording) with the previous one's demonstrations, and its demonstrations with the
    previous ones' learning and reproductions, which ``sim`` runs in its worker processes.
    """
    threads: list[threading.Thread] = []
    failures: list[BaseException] = []

    def session(pid: str, turn: _Turn) -> None:
        try:
            _run_participant(root, proto, sim, pid, providers, plan.event, turn)
        except BaseException as exc:  # raised in the calling thread once every session has ended
            failures.append(exc)

    turn = None
    for pid in plan.ids:
        turn = _Turn(after=turn)
        thread = threading.Thread(target=session, args=(pid, turn), name=f"session-{pid}", daemon=True)
        thread.start()
        threads.append(thread)
        turn.recording.wait()
        if failures:
            break
    if devices_done is not None and turn is not None:
        turn.done.wait()  # (set however the last session ends)
        devices_done()
    for thread in threads:
        thread.join()
    if failures:
        raise failures[0]


def _bar(done: int, total: int, text: str, width: int = 30) -> str:
    filled = int(width * done / max(total, 1))
    return f"[{'#' * filled}{'.' * (width - filled)}] {100 * done / max(total, 1):3.0f}% {text}"


class _ReportAhead:
    """The report's start, made when the devices are done (:func:`run_demo`'s ``devices_done``).

    This process then only waits for the last participant's learning and reproductions in the
    study's workers, so the report's import (on a thread of its own: a report started meanwhile
    waits for the module being imported, as any import does) and its worker processes
    (:class:`analysis.workers.Workers`, whose fork server imports what the fits and the figures
    need) start then, beside that tail, instead of when the report begins.
    """

    def __init__(self) -> None:
        self.workers: Any = None

    def __call__(self) -> None:
        from analysis.workers import Workers

        threading.Thread(target=importlib.import_module, args=("analysis.report",), daemon=True).start()
        self.workers = Workers()

    def close(self) -> None:
        if self.workers is not None:
            self.workers.close()
            self.workers = None


def _run(args: argparse.Namespace) -> int:
    proto = load_protocol(args.protocol)
    if args.shared_control:
        proto = with_shared_control(proto)
        cond = proto.shared_control
        assert cond is not None
        print(
            f"shared-control condition {cond.id} enabled: {cond.repetitions} adapted runs of the trajectory "
            f"learned from {cond.learned_from} per participant",
            file=sys.stderr,
        )
    tty = sys.stderr.isatty()
    last = [0.0]

    def progress(line: str) -> None:
        now = time.monotonic()
        if tty:
            print(f"\r{line[:100]:<100}", end="", file=sys.stderr, flush=True)
        elif now - last[0] > 2.0 or "report" in line:
            print(line, file=sys.stderr, flush=True)
            last[0] = now

    t0 = time.monotonic()
    ahead = None if args.no_report else _ReportAhead()
    try:
        root = run_demo(
            args.out,
            args.participants,
            args.seed,
            proto,
            progress=progress,
            replay_videos=args.replay_videos,
            demo_source=args.demo_source,
            fri_cycle_ms=args.fri_cycle_ms,
            device_clock=Clock(args.device_clock),
            jobs=args.jobs or default_jobs(Clock(args.device_clock)),
            devices_done=ahead,
        )
        if tty:
            print(file=sys.stderr)
        print(
            f"simulated study written to {root} ({args.participants} "
            f"participants, synthetic data, {time.monotonic() - t0:.1f} s)"
        )
        if ahead is None:
            return 0
        from analysis.report import build_report

        progress("writing the study report")
        summary = build_report(root, Path(args.out) / "report", figures=True, workers=ahead.workers)
    finally:
        if ahead is not None:
            ahead.close()
    if tty:
        print(file=sys.stderr)
    print(
        f"study report written to {summary.out_dir / 'report.html'} "
        f"(SYNTHETIC DATA: simulated participants), {time.monotonic() - t0:.1f} s in all"
    )
    return 0
