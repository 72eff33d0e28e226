"""The CAPI simulator of an NDI Polaris (Vicra over serial, Vega over TCP), run as its own process.

:func:`start_simulator` starts ``python -m study.sim.capi`` as a child process (ndicapi, the real
client, never releases the GIL, so the simulator cannot be a thread of the client's interpreter),
waits until it listens and returns a :class:`SimulatorHandle`::

    with start_simulator(ScenarioConfig(model="vega"), port=0) as sim:
        tracker = PolarisTracker(PolarisConfig.vega("127.0.0.1", sim.port, roms...))

The child prints one JSON line on stdout when it is ready (transport, host, port or pty name, its
epoch on the shared monotonic clock) and then only logs to stderr.
"""

from __future__ import annotations

import json
import logging
import os
import selectors
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import IO, Any

from study.errors import DeviceError
from study.sim.capi.scenario import MODELS, DemoTrack, ScenarioConfig, SessionDemo, ToolSample, TrackerScenario

__all__ = [
    "MODELS",
    "DemoTrack",
    "ScenarioConfig",
    "SessionDemo",
    "SimulatorHandle",
    "ToolSample",
    "TrackerScenario",
    "start_simulator",
]

log = logging.getLogger(__name__)


@dataclass(eq=False)
class SimulatorHandle:
    """A running simulator process.

    Attributes
    ----------
    transport : {"tcp", "pty"}
    host : str
    port : int or None
        The TCP port (TCP transport).
    pty_name : str or None
        The serial device the client opens (pty transport), e.g. ``/dev/pts/5``.
    epoch_s : float
        ``time.monotonic()`` (shared across processes on Linux) of frame ``scenario.first_frame``;
        frame k is measured at ``epoch_s + (k - first_frame) / rate_hz``.
    scenario : ScenarioConfig
    process : subprocess.Popen
    """

    transport: str
    host: str
    port: int | None
    pty_name: str | None
    epoch_s: float
    scenario: ScenarioConfig
    process: subprocess.Popen = field(repr=False)

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}" if self.transport == "tcp" else str(self.pty_name)

    def frame_time_s(self, frame_number: int) -> float:
        """Monotonic time at which the simulated camera measured ``frame_number``."""
        return self.epoch_s + (frame_number - self.scenario.first_frame) / self.scenario.frame_rate_hz

    def alive(self) -> bool:
        return self.process.poll() is None

    def queue_demo(self, demo: SessionDemo, timeout_s: float = 10.0) -> int:
        """Queue a ``per_tstart`` demonstration (the next TSTART that finds it begins it); returns its frames.

        Raises
        ------
        DeviceError
            If the simulator does not acknowledge it (it exited, or rejected the request).
        """
        if self.process.stdin is None or not self.alive():
            raise DeviceError(f"the CAPI simulator (pid {self.pid}) is not running; start a new one")
        try:
            self.process.stdin.write((json.dumps({"demo": demo.to_dict()}) + "\n").encode("utf-8"))
            self.process.stdin.flush()
        except OSError as exc:
            raise DeviceError(f"cannot reach the CAPI simulator (pid {self.pid}): {exc}") from None
        assert self.process.stdout is not None
        line = _read_ready_line(self.process.stdout, timeout_s)
        try:
            reply = json.loads(line.decode("utf-8").splitlines()[0])
        except (ValueError, IndexError):
            raise DeviceError(
                f"the CAPI simulator (pid {self.pid}) did not acknowledge the demonstration (said {line[:200]!r})"
            ) from None
        if "error" in reply:
            raise DeviceError(f"the CAPI simulator rejected the demonstration: {reply['error']}")
        return int(reply["n_frames"])

    def kill(self) -> None:
        """SIGKILL the simulator (a device that vanishes, for disconnect tests) and reap it."""
        if self.alive():
            self.process.kill()
        self.process.wait(timeout=5)
        self._close_pipes()

    def stop(self, timeout_s: float = 3.0) -> None:
        """Stop the simulator (SIGTERM, then SIGKILL after ``timeout_s``); safe to call twice."""
        if self.alive():
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5)
        self._close_pipes()

    def _close_pipes(self) -> None:
        for pipe in (self.process.stdout, self.process.stdin):
            if pipe is not None and not pipe.closed:
                pipe.close()

    def __enter__(self) -> SimulatorHandle:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def _read_ready_line(stream: IO[bytes], timeout_s: float) -> bytes:
    sel = selectors.DefaultSelector()
    sel.register(stream, selectors.EVENT_READ)
    buf = b""
    deadline = time.monotonic() + timeout_s
    try:
        while b"\n" not in buf:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not sel.select(remaining):
                break
            chunk = os.read(stream.fileno(), 4096)
            if not chunk:
                break
            buf += chunk
    finally:
        sel.close()
    return buf


def start_simulator(
    scenario: ScenarioConfig | None = None,
    *,
    port: int = 0,
    transport: str = "tcp",
    host: str = "127.0.0.1",
    timeout_s: float = 20.0,
    log_level: str = "WARNING",
    fifo: bool = False,
) -> SimulatorHandle:
    """Start the CAPI simulator in its own process and wait until it listens.

    Parameters
    ----------
    scenario : ScenarioConfig, optional
        Default: a Vicra with a participant tracing the contour.
    port : int
        TCP port; 0 picks a free loopback port (read it from the handle).
    transport : {"tcp", "pty"}
    host : str
        Bind address (loopback unless a lab wants the simulator reachable from another PC).
    timeout_s : float
        How long to wait for the child to report that it is listening.
    fifo : bool
        Serve under ``SCHED_FIFO`` where the OS allows it: a real tracker measures and answers on a
        processor of its own, which a simulator sharing the host's cores does not have (benchmarks
        that measure the host's side).

    Raises
    ------
    DeviceError
        If the child exits or does not report ready in time (its message is included).
    """
    scenario = scenario or ScenarioConfig()
    if transport not in ("tcp", "pty"):
        raise ValueError(f"transport must be 'tcp' or 'pty', got {transport!r}")
    cmd = [
        sys.executable,
        "-m",
        "study.sim.capi",
        "--scenario-json",
        scenario.to_json(),
        "--log-level",
        log_level,
        "--watch-stdin",
    ]
    cmd += ["--pty"] if transport == "pty" else ["--host", host, "--port", str(port)]
    cmd += ["--fifo"] if fifo else []
    # stdin is a pipe the child watches: if this process dies, the simulator exits too
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=subprocess.PIPE)
    assert proc.stdout is not None
    line = _read_ready_line(proc.stdout, timeout_s)
    try:
        info = json.loads(line.decode("utf-8").splitlines()[0])
    except (ValueError, IndexError):
        proc.kill()
        proc.wait(timeout=5)
        proc.stdout.close()
        if proc.stdin is not None:
            proc.stdin.close()
        raise DeviceError(
            f"the CAPI simulator did not start (exit code {proc.returncode}, said {line[:200]!r}); "
            "run `study -v sim tracker` to see its log"
        ) from None
    handle = SimulatorHandle(
        transport=info["transport"],
        host=info.get("host", host),
        port=info.get("port"),
        pty_name=info.get("pty"),
        epoch_s=float(info["epoch_s"]),
        scenario=scenario,
        process=proc,
    )
    log.info("CAPI simulator pid %d ready on %s", proc.pid, handle.address)
    return handle
