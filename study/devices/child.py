"""Run a device recording in a process of its own, so that nothing the console does can delay it.

A tracker that keeps only its newest frame and a KRC that expects an answer within its FRI cycle both
need a host that is scheduled on time.  In the operator console's process a recording thread competes
for the interpreter lock with Qt painting, the plots and the session runner, and a busy moment there is
a lost frame or a late answer.  :func:`run_in_child` runs ``target(spec, link)`` in a child started with
the ``spawn`` method (a fork of a process running Qt threads is not safe) and waits for it, relaying the
operator's stop and whatever the child sends back.  The recording (the file) is the child's; the
parent gets the target's return value, or how the child ended.

The child watches its parent: if the console dies (its process id changes to the reaper's), the
child's ``link.parent_gone`` is set, ``link.stop`` is set so the recording ends, and the target should
mark what it wrote as cut (:func:`mark_cut`), so that ``study resume`` records the repetition again
rather than counting a demonstration nobody saw end.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["ChildEnd", "ChildLink", "mark_cut", "run_in_child"]

log = logging.getLogger(__name__)

_CONTEXT = mp.get_context("spawn")


@dataclass
class ChildEnd:
    """How a child ended.

    Attributes
    ----------
    result : object
        What the target returned (None if it raised or the child died).
    error : str or None
        ``"TypeName: message"`` if the target raised, or why the child ended without an answer
        (killed, crashed, did not start in time); None after a normal return.
    exit_code : int or None
        0 after a normal end; negative: killed by that signal.
    pid : int or None
    """

    result: Any
    error: str | None
    exit_code: int | None
    pid: int | None


class ChildLink:
    """The child's side: the operator's stop, messages to the parent, and whether the parent is still there."""

    def __init__(self, conn: Any, stop: Any) -> None:
        self.stop = stop
        self.parent_gone = False
        self.on_parent_gone: Callable[[], None] | None = None  # called once, in the watchdog thread
        self._conn = conn
        self._lock = threading.Lock()
        self._parent = os.getppid()
        threading.Thread(target=self._watch_parent, name="parent-watch", daemon=True).start()

    def send(self, message: tuple[Any, ...]) -> bool:
        """Send a message to the parent; False if it is gone."""
        with self._lock:
            try:
                self._conn.send(message)
                return True
            except (OSError, ValueError):
                self._parent_is_gone()
                return False

    def started(self) -> None:
        """Tell the parent that the device is connected (ends its start time-out)."""
        self.send(("started",))

    def _watch_parent(self) -> None:
        while not self.parent_gone:
            if os.getppid() != self._parent:
                self._parent_is_gone()
                return
            time.sleep(0.2)

    def _parent_is_gone(self) -> None:
        if self.parent_gone:
            return
        self.parent_gone = True
        log.warning("the console process is gone; ending the recording")
        if self.on_parent_gone is not None:
            self.on_parent_gone()
        self.stop.set()


def mark_cut(path: str | Path, reason: str = "interrupted: the console process is gone") -> None:
    """Mark a recording's sidecar as cut (``clean_stop: false``), keeping its rows."""
    from study.data import read_json, sidecar_path, write_json_atomic

    side = sidecar_path(path)
    try:
        meta = dict(read_json(side))
    except Exception as exc:  # nothing to mark
        log.warning("cannot mark %s as cut: %s", side, exc)
        return
    meta.update(clean_stop=False, stop_reason=reason)
    write_json_atomic(side, meta)


def run_in_child(
    target: Callable[[dict[str, Any], ChildLink], Any],
    spec: dict[str, Any],
    *,
    stop_event: threading.Event | None = None,
    on_message: Callable[[tuple[Any, ...]], None] | None = None,
    started: threading.Event | None = None,
    start_timeout_s: float | None = None,
    name: str = "recorder",  # for messages and the process title: "the <name> process ..."
    on_pid: Callable[[int], None] | None = None,
) -> ChildEnd:
    """Run ``target(spec, link)`` in a spawned child and wait for it to end.

    Parameters
    ----------
    target : callable
        A module-level function (it is imported by name in the child); ``spec`` must pickle.  Its
        return value must pickle too.
    stop_event : threading.Event, optional
        The operator's stop, relayed to ``link.stop`` in the child.
    on_message : callable, optional
        Called in this thread with every message the child sends with ``link.send`` (except
        ``("started",)``).
    started : threading.Event, optional
        Set when the child calls ``link.started()``.
    start_timeout_s : float, optional
        Terminate a child that has not called ``link.started()`` within this time.
    on_pid : callable, optional
        Called with the child's process id once it runs.

    Returns
    -------
    ChildEnd
        Never raises for the child's sake: a target that raised, a child that was killed or timed
        out are all reported in it.
    """
    receive, send = _CONTEXT.Pipe(duplex=False)
    stop = _CONTEXT.Event()
    level = logging.getLogger("study").getEffectiveLevel()
    proc = _CONTEXT.Process(target=_entry, args=(target, spec, send, stop, level), name=name, daemon=True)
    proc.start()
    send.close()  # the child holds the only sending end: EOF on receive = the child is gone
    if on_pid is not None:
        on_pid(proc.pid)
    is_started = False
    done: tuple[Any, str | None] | None = None
    failure = f"the {name} process ended without reporting"
    t0 = time.monotonic()
    try:
        while True:
            if stop_event is not None and stop_event.is_set():
                stop.set()
            if start_timeout_s is not None and not is_started and time.monotonic() - t0 > start_timeout_s:
                stop.set()
                proc.terminate()
                failure = f"the {name} process did not connect its device within {start_timeout_s:.0f} s (terminated)"
                break
            try:
                if not receive.poll(0.05):
                    continue
                message = receive.recv()
            except (EOFError, OSError):
                break
            if message[0] == "done":
                done = (message[1], message[2])
                break
            if message[0] == "started":
                is_started = True
                if started is not None:
                    started.set()
            elif on_message is not None:
                on_message(message)
    finally:
        receive.close()
        proc.join(10.0)
        if proc.is_alive():
            log.error("the %s process did not end after its recording; terminating it", name)
            proc.terminate()
            proc.join(5.0)
    if done is not None:
        return ChildEnd(done[0], done[1], proc.exitcode, proc.pid)
    return ChildEnd(None, f"{failure} (exit code {proc.exitcode})", proc.exitcode, proc.pid)


def _entry(
    target: Callable[[dict[str, Any], ChildLink], Any], spec: dict[str, Any], conn: Any, stop: Any, level: int
) -> None:
    logging.basicConfig(level=level, format="child %(levelname)s %(name)s: %(message)s")
    link = ChildLink(conn, stop)
    try:
        result, error = target(spec, link), None
    except BaseException as exc:  # noqa: BLE001 - every end is reported to the parent
        result, error = None, f"{type(exc).__name__}: {exc}"
    link.send(("done", result, error))
    conn.close()
