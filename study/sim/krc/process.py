"""Start and stop the virtual KRC as its own process (tests, benchmarks, ``study demo``).

Example::

    with KrcProcess(remote_port=port, cycle_ms=2.0, seed=3, repetition=2, traits=traits) as krc:
        summary = record_robot_demo(path, port=port, seconds=60, until_finished=True, close_krc=True)
    print(krc.report["answer_rate"])
"""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

from study.errors import DeviceError
from study.protocol import default_protocol_path
from study.sim.krc.faults import FaultConfig
from study.sim.krc.krc import LOCKSTEP_STALL_S
from study.sim.participant import ParticipantTraits

__all__ = ["KrcProcess", "KrcServer", "free_udp_port", "simulated_robot_demo"]

log = logging.getLogger(__name__)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _terminate(proc: subprocess.Popen, timeout_s: float) -> None:
    """SIGTERM (the process still writes its report), SIGKILL if it has not ended within ``timeout_s``."""
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_s)


class KrcProcess:
    """A virtual KRC child process sending to ``127.0.0.1:remote_port``.

    Parameters
    ----------
    remote_port : int
        The port the remote client binds.
    cycle_ms : float
        FRI cycle, 1--10 ms.
    traits : ParticipantTraits, optional
        The scripted participant; ``None`` with ``participant=False`` gives an arm without a hand.
    seed, repetition : int
        The demonstration's seed and repetition number.
    contour_fraction : float
        Trace only this leading fraction of the contour (short runs).
    faults : FaultConfig, optional
    max_seconds : float, optional
        The process ends by itself after this long (a safety net; default 600 s).
    protocol : path-like, optional
    krc_port : int, optional
        The KRC's own port (default: a free one).
    log_packets : bool
        Keep the per-packet log (``packet_log`` after :meth:`stop`).
    fifo : bool
        Run the KRC's loop under ``SCHED_FIFO`` (where the OS allows it).
    exit_if_unanswered_s : float or None
        The process ends by itself once its remote has been silent this long (an orphan never lingers).
    """

    def __init__(
        self,
        remote_port: int,
        *,
        cycle_ms: float = 1.0,
        traits: ParticipantTraits | None = None,
        participant: bool = True,
        seed: int = 0,
        repetition: int = 1,
        contour_fraction: float = 1.0,
        faults: FaultConfig | None = None,
        max_seconds: float | None = 600.0,
        protocol: str | Path | None = None,
        krc_port: int | None = None,
        log_packets: bool = False,
        fifo: bool = False,
        exit_if_unanswered_s: float | None = 15.0,
        lockstep: bool = False,
    ) -> None:
        self.remote_port = int(remote_port)
        self.krc_port = int(krc_port) if krc_port is not None else free_udp_port()
        self._tmp = tempfile.TemporaryDirectory(prefix="virtual-krc-")
        self.report_path = Path(self._tmp.name) / "report.json"
        self.log_path = Path(self._tmp.name) / "packets.tsv" if log_packets else None
        traits = traits or ParticipantTraits()
        faults = faults or FaultConfig()
        args = [
            sys.executable,
            "-m",
            "study.sim.krc",
            "--port",
            str(self.remote_port),
            "--krc-port",
            str(self.krc_port),
            "--cycle-ms",
            repr(float(cycle_ms)),
            "--protocol",
            str(protocol or default_protocol_path()),
            "--report",
            str(self.report_path),
            "--seed",
            str(seed),
            "--repetition",
            str(repetition),
            "--contour-fraction",
            repr(float(contour_fraction)),
            "--speed-factor",
            repr(traits.speed_factor),
            "--precision-factor",
            repr(traits.precision_factor),
            "--tremor-factor",
            repr(traits.tremor_factor),
            "--drop-msr",
            repr(faults.drop_msr),
            "--drop-cmd",
            repr(faults.drop_cmd),
            "--reorder-msr",
            repr(faults.reorder_msr),
            "--late-cmd-fraction",
            repr(faults.late_cmd_fraction),
            "--late-cmd-ms",
            repr(faults.late_cmd_s * 1000.0),
            "--krc-stall-every",
            str(faults.krc_stall_every),
            "--krc-stall-ms",
            repr(faults.krc_stall_s * 1000.0),
            "--fault-seed",
            str(faults.seed),
            "--faults-after-s",
            repr(faults.start_after_s),
        ]
        if faults.silent_after_s is not None:
            args += ["--silent-after-s", repr(faults.silent_after_s)]
        if not participant:
            args.append("--no-participant")
        if fifo:
            args.append("--fifo")
        if lockstep:
            args.append("--lockstep")
        if exit_if_unanswered_s is not None:
            args += ["--exit-if-unanswered-s", repr(float(exit_if_unanswered_s))]
        if max_seconds is not None:
            args += ["--seconds", repr(float(max_seconds))]
        if self.log_path is not None:
            args += ["--log", str(self.log_path)]
        self.args = args
        self.proc: subprocess.Popen | None = None
        self.report: dict[str, Any] | None = None
        self.packet_log: Any = None  # (n, 13) array of the per-slot log after the run
        self._stderr_path = Path(self._tmp.name) / "stderr.txt"

    def start(self) -> KrcProcess:
        env = dict(os.environ)
        self._stderr = open(self._stderr_path, "w")
        self.proc = subprocess.Popen(self.args, stdout=subprocess.DEVNULL, stderr=self._stderr, env=env)
        log.info("virtual KRC started (pid %d) sending to 127.0.0.1:%d", self.proc.pid, self.remote_port)
        return self

    def wait(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """Wait for the process to end by itself (after friClose or silence) and read its report."""
        assert self.proc is not None
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return self.stop()
        return self._collect()

    def stop(self, timeout_s: float = 5.0) -> dict[str, Any]:
        """Ask the process to end (SIGTERM: it still writes its report), kill it if it does not."""
        if self.proc is None:
            raise DeviceError("the virtual KRC was never started")
        if self.proc.poll() is None:
            _terminate(self.proc, timeout_s)
        return self._collect()

    def _collect(self) -> dict[str, Any]:
        if self.report is not None:
            return self.report
        if hasattr(self, "_stderr"):
            self._stderr.close()
        if not self.report_path.exists():
            err = self._stderr_path.read_text() if self._stderr_path.exists() else ""
            raise DeviceError(
                f"the virtual KRC ended (exit code {self.proc.returncode if self.proc else '?'}) "
                f"without a report: {err.strip()[-500:]}"
            )
        self.report = json.loads(self.report_path.read_text())
        if self.log_path is not None and self.log_path.exists():
            import numpy as np

            self.packet_log = np.loadtxt(self.log_path, delimiter="\t", skiprows=1, ndmin=2)
        return self.report

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def __enter__(self) -> KrcProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        if self.proc is None:
            return
        try:
            if self.proc.poll() is None:
                self.stop()
            else:
                self._collect()
        except DeviceError as err:
            log.warning("%s", err)


class KrcServer:
    """One virtual KRC process that serves demonstrations one after another (``--serve``).

    Starting a process costs about half a second of imports; a simulated study records 60 M1
    demonstrations.  The server is the lab's controller left on between demonstrations: for each
    :meth:`run_demo` the KRL program runs again from ``friOpen`` (a fresh :class:`VirtualKrc`: MON,
    the quality climbing from an empty window, the arm at the demonstration's start) until the
    remote's ``friClose``, over the same packets and handshake as a process of its own.  Requests and
    reports travel as JSON lines over the child's stdin and stdout; closing stdin (or this process
    dying) ends the child.

    Parameters
    ----------
    cycle_ms : float
        FRI cycle, 1--10 ms.
    protocol : path-like, optional
    lockstep : bool
        Run every session on the simulated clock (the default here: the server is for simulated studies).
    fifo : bool
        Run the KRC's loop under ``SCHED_FIFO``.
    max_seconds : float
        Longest session (KRC time).
    exit_if_unanswered_s : float
        A session ends once its remote has been silent this long.
    """

    def __init__(
        self,
        *,
        cycle_ms: float = 1.0,
        protocol: str | Path | None = None,
        lockstep: bool = True,
        fifo: bool = False,
        max_seconds: float = 600.0,
        exit_if_unanswered_s: float = 15.0,
    ) -> None:
        self.cycle_ms = float(cycle_ms)
        self.lockstep = bool(lockstep)
        self.krc_port = free_udp_port()
        self.args = [
            sys.executable,
            "-m",
            "study.sim.krc",
            "--serve",
            "--port",
            "0",
            "--krc-port",
            str(self.krc_port),
            "--cycle-ms",
            repr(self.cycle_ms),
            "--protocol",
            str(protocol or default_protocol_path()),
            "--seconds",
            repr(float(max_seconds)),
            "--exit-if-unanswered-s",
            repr(float(exit_if_unanswered_s)),
        ]
        if lockstep:
            self.args.append("--lockstep")
        if fifo:
            self.args.append("--fifo")
        self.proc: subprocess.Popen | None = None
        self.n_sessions = 0
        self._tmp = tempfile.TemporaryDirectory(prefix="virtual-krc-server-")
        self._stderr_path = Path(self._tmp.name) / "stderr.txt"
        self._stderr: Any = None
        self._buffer = b""

    def start(self) -> KrcServer:
        if self.running:
            return self
        self._stderr = open(self._stderr_path, "w")
        self.proc = subprocess.Popen(self.args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr)
        self._buffer = b""
        log.info(
            "virtual KRC server started (pid %d, cycle %g ms%s)",
            self.proc.pid,
            self.cycle_ms,
            ", lock-step" if self.lockstep else "",
        )
        return self

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def request(
        self,
        remote_port: int,
        traits: ParticipantTraits,
        *,
        seed: int,
        repetition: int = 1,
        contour_fraction: float = 1.0,
    ) -> None:
        """Start the next KRL session, sending to ``127.0.0.1:remote_port`` (open the remote first)."""
        if not self.running:
            raise DeviceError(f"the virtual KRC server is not running{self._exit_note()}; start() it first")
        assert self.proc is not None and self.proc.stdin is not None
        line = {
            "port": int(remote_port),
            "seed": int(seed),
            "repetition": int(repetition),
            "contour_fraction": float(contour_fraction),
            "speed_factor": traits.speed_factor,
            "precision_factor": traits.precision_factor,
            "tremor_factor": traits.tremor_factor,
        }
        try:
            self.proc.stdin.write((json.dumps(line) + "\n").encode("utf-8"))
            self.proc.stdin.flush()
        except OSError as exc:
            raise DeviceError(f"cannot reach the virtual KRC server ({exc}){self._exit_note()}") from None

    def wait_report(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """The report of the session started by the last :meth:`request` (DeviceError if none comes)."""
        import select
        import time

        assert self.proc is not None and self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceError(f"the virtual KRC server sent no report within {timeout_s:g} s{self._exit_note()}")
            r, _, _ = select.select([fd], [], [], left)
            if r:
                chunk = os.read(fd, 65536)
                if not chunk:
                    raise DeviceError(f"the virtual KRC server ended without a report{self._exit_note()}")
                self._buffer += chunk
        line, self._buffer = self._buffer.split(b"\n", 1)
        report = json.loads(line)
        if "error" in report:
            raise DeviceError(str(report["error"]))
        self.n_sessions += 1
        return report

    def _exit_note(self) -> str:
        if self.proc is None or self.proc.poll() is None:
            return ""
        err = self._stderr_path.read_text() if self._stderr_path.exists() else ""
        return f" (it exited with code {self.proc.returncode}: {err.strip()[-300:]})"

    def stop(self, timeout_s: float = 5.0, *, terminate: bool = False) -> None:
        """Close its stdin (it ends after the running session), terminate it if it does not (safe twice).

        ``terminate`` ends a running session at once (SIGTERM; the session's report is discarded).
        """
        if self.proc is None:
            return
        if self.proc.stdin is not None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
        if terminate and self.proc.poll() is None:
            _terminate(self.proc, timeout_s)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _terminate(self.proc, timeout_s)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None
        log.info("virtual KRC server stopped after %d sessions", self.n_sessions)
        self.proc = None

    def __enter__(self) -> KrcServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def simulated_robot_demo(
    out: str | Path,
    traits: ParticipantTraits,
    *,
    seed: int,
    repetition: int = 1,
    cycle_ms: float = 2.0,
    contour_fraction: float = 1.0,
    protocol: str | Path | None = None,
    modality: str = "M1",
    max_seconds: float = 120.0,
    extra_meta: dict[str, Any] | None = None,
    fifo: bool = True,
    lockstep: bool = False,
    server: KrcServer | None = None,
    stop_event: threading.Event | None = None,
) -> tuple[Any, dict[str, Any]]:
    """Record one M1 demonstration of a simulated participant over real FRI on loopback.

    Starts a virtual KRC process on a free port with the participant's scripted hand (or asks
    ``server`` for the next KRL session), records with
    :func:`study.recording.robot.record_robot_demo` in gravity compensation until the
    participant finishes, closes FRI and stops the process.  In real time this takes about the
    length of the demonstration; in lock-step it takes as long as the two loops need.

    Parameters
    ----------
    out : path-like
        The ``demo-<k>.tsv`` to write.
    traits : ParticipantTraits
    seed : int
        Seed of this demonstration's motion.
    repetition : int
    cycle_ms : float
        FRI cycle; 2 ms records a 25 s demo in 25 s with a 12 500-row file, 1 ms doubles the rows.
        With ``server`` the server's cycle is used.
    contour_fraction : float
        Trace only the leading fraction of the contour (short runs).
    fifo : bool
        Run both FRI loops under ``SCHED_FIFO`` where the OS allows it (a warning is logged where it
        does not).  Without it a loaded machine stalls the loops for several ms now and then, the
        KRC's quality drops below OK and the demo ends early, flagged ``device degraded``.
    lockstep : bool
        Run the KRC on its simulated clock (:class:`~study.sim.krc.krc.KrcConfig`): the same packets and
        handshake, each cycle as soon as the last one was answered, so a demo records faster than real
        time and the recording's ``t_s`` (the KRC's time stamps) is still the demonstration's time.
    server : KrcServer, optional
        A running server to take the KRL session from (no process start per demonstration).
    stop_event : threading.Event, optional
        Set it to stop the recording early (the operator's stop): the recording ends cleanly and FRI
        is closed as usual.

    Returns
    -------
    summary : RobotDemoSummary
    krc_report : dict
        The virtual KRC's report (statistics, transitions, counters).
    """
    from study.devices.fri.remote import FriRemote
    from study.recording import Clock, Scheduling
    from study.recording.robot import record_robot_demo

    simulated_clock = server.lockstep if server is not None else lockstep
    meta = {"participant_seed": seed, "repetition": repetition}
    meta.update(extra_meta or {})

    def record(remote: FriRemote) -> Any:
        return record_robot_demo(
            out,
            seconds=max_seconds,
            protocol=protocol,
            modality=modality,
            until_finished=True,
            close_krc=True,
            synthetic=True,
            remote=remote,
            extra_meta=meta,
            stop_event=stop_event,
            scheduling=Scheduling.FIFO if fifo else Scheduling.NORMAL,
            # the wall-clock pipeline also against the lock-step KRC: its capture thread answers every cycle
            # while the stage thread writes, so an answer never waits for the disk (a flush, the periodic fsync)
            clock=Clock.WALL,
            connect_timeout_s=60.0,  # the KRC process may still be importing on a busy machine
            # on the simulated clock the KRC's next measurement comes once it has computed it: a busy machine
            # may stall it, which must not end the recording (the lock-step KRC waits as long for an answer)
            packet_timeout_s=LOCKSTEP_STALL_S if simulated_clock else 0.5,
        )

    with FriRemote(0) as remote:
        if server is not None:
            server.start()
            server.request(remote.port, traits, seed=seed, repetition=repetition, contour_fraction=contour_fraction)
            try:
                summary = record(remote)
            except BaseException:
                server.stop(terminate=True)  # end the session now; the next demonstration starts a new server
                raise
            return summary, server.wait_report(20.0)  # the session ended with friClose
        with KrcProcess(
            remote.port,
            cycle_ms=cycle_ms,
            traits=traits,
            seed=seed,
            repetition=repetition,
            contour_fraction=contour_fraction,
            max_seconds=max_seconds,
            protocol=protocol,
            fifo=fifo,
            lockstep=lockstep,
        ) as krc:
            summary = record(remote)
            report = krc.wait(5.0)
    return summary, report
