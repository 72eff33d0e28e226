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
import sys
import time
from collections.abc import Callable
from pathlib import Path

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
    p.set_defaults(func=_run)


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

    Raises
    ------
    StudyError
        If ``out/participants`` already holds data, or a session does not complete.
    """
    if n_participants < 1:
        raise StudyError(f"--participants must be at least 1, got {n_participants}")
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
    )
    with sim:
        _run_participants(root, proto, sim, n_participants, providers, progress)
    return root


def _run_participants(
    root: Path,
    proto: Protocol,
    sim: SimulatedStudy,
    n_participants: int,
    providers: Callable[[SimulatedStudy], StageProviders] | None,
    progress: Callable[[str], None] | None,
) -> None:
    build = providers or (lambda s: s.providers())
    reg = ParticipantRegistry(root, proto)
    people = [reg.enrol(consent=True, synthetic=True, **sim.demographics(i)) for i in range(n_participants)]
    total_steps = 0
    done_steps = 0
    for i, person in enumerate(people, start=1):
        runner = SessionRunner(
            root, proto, person.participant_id, build(sim), rng=sim.rng("tlx-form", person.participant_id)
        )
        total_steps = len(runner.steps) * n_participants
        if progress is not None:

            def report(event: SessionEvent, i: int = i, pid: str = person.participant_id) -> None:
                nonlocal done_steps
                r = event.record
                if event.kind in ("step_completed", "step_skipped"):
                    done_steps += 1
                    progress(_bar(done_steps, total_steps, f"{i}/{n_participants} {pid} {r['step']} {event.kind[5:]}"))
                elif event.kind in ("demo_completed", "demo_discarded"):
                    progress(
                        _bar(
                            done_steps,
                            total_steps,
                            f"{i}/{n_participants} {pid} {r['modality']} demo {r['demo']} {event.kind[5:]}",
                        )
                    )

            runner.subscribe(report)
        runner.start()
        state = run_headless(runner, review=review_by_occlusion())
        if state is not SessionState.COMPLETED:
            raise StudyError(
                f"{person.participant_id}: the simulated session ended {state.value}; see {runner.log.path}"
            )


def _bar(done: int, total: int, text: str, width: int = 30) -> str:
    filled = int(width * done / max(total, 1))
    return f"[{'#' * filled}{'.' * (width - filled)}] {100 * done / max(total, 1):3.0f}% {text}"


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
    )
    if tty:
        print(file=sys.stderr)
    print(
        f"simulated study written to {root} ({args.participants} "
        f"participants, synthetic data, {time.monotonic() - t0:.1f} s)"
    )
    if args.no_report:
        return 0
    from analysis.report import build_report

    progress("writing the study report")
    summary = build_report(root, Path(args.out) / "report", figures=True)
    if tty:
        print(file=sys.stderr)
    print(
        f"study report written to {summary.out_dir / 'report.html'} "
        f"(SYNTHETIC DATA: simulated participants), {time.monotonic() - t0:.1f} s in all"
    )
    return 0
