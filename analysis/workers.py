"""The report's worker processes: independent pieces of ``study report`` on the machine's other cores.

:class:`Workers` owns a small process pool for one report; :meth:`Workers.submit` hands it a pure
function (one figure drawn and saved) and returns a :class:`Job` whose :meth:`Job.result` is the
function's value, or its exception; :meth:`Workers.submit_short` does the same for a job that may
be over before a worker has started (a mixed-model fit, the power table), which then runs here.  With one worker
(one usable core, or ``jobs=1``) there is no pool: each job runs here when it is submitted, in the
order the report always took.  Either way the results are the same: every job is a function of its
arguments alone, run by the same code with the same libraries (and the same BLAS threads).

The pool starts its processes through a fork server (spawn where there is none), never by forking
this process: the report is also built in the operator console, a process with threads that a
plain fork would copy half-way.  The fork server imports the report's heavy modules once, while
this process reads the data, and each worker is a fork of it.  As with any such pool, each worker
imports the program's main script again (as ``__mp_main__``): a script that builds a report at its
top level, without ``if __name__ == "__main__":``, would build it again in every worker, so for
such a script there is no pool (:func:`main_runs_again`).
"""

from __future__ import annotations

import importlib
import logging
import logging.handlers
import multiprocessing
import os
import re
import sys
import threading
from collections.abc import Callable
from concurrent.futures import BrokenExecutor, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, Generic, TypeVar

__all__ = ["MAX_WORKERS", "Job", "Workers", "default_workers", "main_runs_again"]

log = logging.getLogger(__name__)

T = TypeVar("T")

#: The most workers a report uses: its longest jobs are the four mixed-model fits, one per core at
#: most; more processes would only start and wait.
MAX_WORKERS = 4

#: Imported by the fork server before it forks the workers (and by each spawned worker on start):
#: what the fits and figures need, so that no job pays for an import.
PRELOAD = (
    "analysis.figures",
    "analysis.results",
    "analysis.mixedlm",
    "patsy",
    "matplotlib.figure",
    "matplotlib.backends.backend_agg",
    "mpl_toolkits.mplot3d",
)


def default_workers() -> int:
    """Processes for a report by default: one per usable core, at most :data:`MAX_WORKERS`."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, MAX_WORKERS))


_MAIN_GUARD = re.compile(r"""^if\s+__name__\s*==\s*["']__main__["']\s*:""", re.MULTILINE)


def main_runs_again() -> bool:
    """Whether a worker would run this program's top-level code again: a main script without
    ``if __name__ == "__main__":`` (``python -m package`` and interactive sessions are not re-run)."""
    main = sys.modules.get("__main__")
    name = getattr(getattr(main, "__spec__", None), "name", None)
    path = getattr(main, "__file__", None)
    if path is None or (name is not None and name.endswith(".__main__")):
        return False
    try:
        return not _MAIN_GUARD.search(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError):  # cannot tell: no pool
        return True


def _context() -> Any:
    """The fork server with :data:`PRELOAD` where the platform has one, else spawn (never plain fork)."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(PRELOAD))
        return ctx
    return multiprocessing.get_context("spawn")


def _log_here(queue: Any, level: int) -> None:
    """A worker's set-up: its log records at ``level`` and above go to ``queue``, to this process."""
    root = logging.getLogger()
    root.handlers[:] = [logging.handlers.QueueHandler(queue)]
    root.setLevel(level)


class _Relay(logging.Handler):
    """Hands a worker's log record to this process's logger of the same name, as if logged here."""

    def handle(self, record: logging.LogRecord) -> bool:
        logger = logging.getLogger(record.name)
        if logger.isEnabledFor(record.levelno):
            logger.handle(record)
        return True


def _ready() -> None:
    """A worker's first job: the imports of :data:`PRELOAD` (already done in a fork of the server)."""
    for name in PRELOAD:
        importlib.import_module(name)


class Job(Generic[T]):
    """One submitted function call: running in a worker, or already done here."""

    def __init__(self, future: Future[T], fn: Callable[..., T], args: tuple[Any, ...]):
        self._future = future
        self._call = (fn, args)

    def result(self) -> T:
        """The function's value (waiting for it); raises what the function raised.

        A worker that died (killed, out of memory) costs time, never the report: the call is then
        made here.
        """
        try:
            return self._future.result()
        except BrokenExecutor as exc:
            fn, args = self._call
            log.warning("a report worker stopped (%s); running %s here instead", exc, fn.__name__)
            return fn(*args)

    def abandon(self) -> None:
        """Cancel the call if it has not started, else wait for it to end; its result is dropped."""
        if not self._future.cancel():
            wait([self._future])


def _done_here(fn: Callable[..., T], args: tuple[Any, ...]) -> Future[T]:
    done: Future[T] = Future()
    try:
        done.set_result(fn(*args))
    except Exception as exc:  # kept for Job.result, as a worker's exception would be
        done.set_exception(exc)
    return done


class Workers:
    """The worker processes of one report (a context manager: leaving it stops them).

    Parameters
    ----------
    n : int, optional
        Worker processes (default :func:`default_workers`); 1: none, every job runs here (also
        when :func:`main_runs_again`).  More start at once, in the background, so that their
        start overlaps this process's work.
    """

    def __init__(self, n: int | None = None) -> None:
        wanted = default_workers() if n is None else n
        self.n = wanted if wanted > 1 and not main_runs_again() else 1
        self._pool: ProcessPoolExecutor | None = None
        self._ready = threading.Event()
        if self.n > 1:
            ctx = _context()
            # the workers' log records (a file a figure cannot read) reach this process's handlers
            log_queue = ctx.Queue()
            self._relay = logging.handlers.QueueListener(log_queue, _Relay())
            self._relay.start()
            level = logging.getLogger().getEffectiveLevel()
            self._pool = ProcessPoolExecutor(self.n, mp_context=ctx, initializer=_log_here, initargs=(log_queue, level))
            # from a thread: the first start waits for the fork server's imports, this process need not
            self._starting = threading.Thread(target=self._start, name="report-workers-start", daemon=True)
            self._starting.start()

    def _start(self) -> None:
        for _ in range(self.n):  # each submit to a pool without an idle worker starts one
            self.submit(_ready)._future.add_done_callback(lambda _: self._ready.set())

    def submit(self, fn: Callable[..., T], *args: Any) -> Job[T]:
        """Run ``fn(*args)`` in a worker (``fn`` and its arguments are pickled), or here without one."""
        if self._pool is not None:
            try:
                return Job(self._pool.submit(fn, *args), fn, args)
            except BrokenExecutor as exc:  # a worker died before: this job, as the rest, runs here
                log.warning("a report worker stopped (%s); running %s here instead", exc, fn.__name__)
        return Job(_done_here(fn, args), fn, args)

    def submit_short(self, fn: Callable[..., T], *args: Any) -> Job[T]:
        """:meth:`submit` once a worker has started; until then run ``fn(*args)`` here, now.

        For a job that may take less time than a worker takes to start (a fit of a small study).
        """
        if self._ready.is_set():
            return self.submit(fn, *args)
        return Job(_done_here(fn, args), fn, args)

    def close(self) -> None:
        """Cancel the jobs not started, wait for the running ones, stop the workers (again: nothing)."""
        if self._pool is not None:
            self._starting.join()
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            self._relay.stop()

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
