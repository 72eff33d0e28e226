"""Polaris capture on loopback: frames lost and frame-to-disk latency at 60 Hz, with other work running.

Target (issue 6): zero frames lost at 60 Hz over 10 minutes from the CAPI simulator to disk on
loopback while the console's other work runs; frame-to-disk latency p99 reported.

Set-up: the CAPI simulator process (a Polaris Vega, 60 Hz, TCP, participant tracing the contour);
the real client (scikit-surgerynditracker) under :class:`~study.devices.polaris.PolarisTracker`,
recorded by :func:`~study.devices.tracker_recorder.record_tracker_demo` into a demo TSV.  In the same
process a "console" thread loads the interpreter the way the operator console and the live AR loop
do: per 60 Hz tick, numpy work (a 7-joint Jacobian pseudo-inverse, 200x200 products) and pure-Python
work (JSON encoding of a status message), holding the GIL about half of the time.

* frames lost: device frame numbers missing between the first and the last row (the simulator's
  frame counter runs on its own clock, so any frame the host did not poll in time is lost);
* frame-to-disk latency: from the moment the simulated camera measured the frame (its frame number
  on the simulator's clock, shared with this process through ``CLOCK_MONOTONIC``) to the row being
  written and flushed;
* reception-to-disk latency: from the reply's arrival on the host to the flushed row.

Peer: the client as its documentation uses it, ``NDITracker.get_frame()`` in a loop with a
``time.sleep`` of half a frame period and a ``csv`` writer flushed per row, under the same load.

Run: ``python benchmarks/bench_tracker.py`` (10 min, the issue's target; the peer 2 min) or
``main(quick=True)`` (20 s each).
"""

from __future__ import annotations

import csv
import json
import logging
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from study.devices.polaris import PolarisConfig, PolarisTracker
from study.devices.tracker_recorder import record_tracker_demo
from study.protocol import load_protocol
from study.sim.capi import ScenarioConfig, start_simulator

RATE_HZ = 60.0


class _ConsoleLoad:
    """A thread that keeps the interpreter busy like the console and the AR loop (about 50 % GIL)."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="console-load", daemon=True)
        self.ticks = 0

    def _run(self) -> None:
        rng = np.random.default_rng(0)
        a = rng.normal(size=(200, 200))
        period = 1.0 / 60.0
        while not self._stop.is_set():
            t0 = time.perf_counter()
            J = rng.normal(size=(3, 7))
            np.linalg.pinv(J)
            _ = a @ a
            msg = {"frame": self.ticks, "q": rng.normal(size=7).tolist(), "feasible": True, "err": float(rng.random())}
            busy_until = t0 + period * 0.5
            while time.perf_counter() < busy_until:  # pure-Python work holds the GIL
                json.dumps(msg)
            self.ticks += 1
            time.sleep(max(0.0, period - (time.perf_counter() - t0)))

    def __enter__(self) -> _ConsoleLoad:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


class _NoLoad:
    ticks = 0

    def __enter__(self) -> _NoLoad:
        return self

    def __exit__(self, *exc: object) -> None:
        pass


def _ours(seconds: float, folder: Path, *, load: bool = True) -> dict[str, float]:
    protocol = load_protocol()
    roms = (protocol.tracker.probe_rom, protocol.tracker.reference_rom)
    with start_simulator(ScenarioConfig(model="vega", rate_hz=RATE_HZ), port=0) as sim:
        tracker = PolarisTracker(PolarisConfig(kind="vega", rom_files=roms, port=sim.port, rate_hz=RATE_HZ))
        with _ConsoleLoad() if load else _NoLoad() as worker:
            summary = record_tracker_demo(tracker, folder / f"demo-ours-{load}.tsv", seconds=seconds)
        frames = summary.frame_numbers
        measured = np.array([sim.frame_time_s(int(k)) for k in frames])
    expected = int(frames[-1] - frames[0] + 1)
    to_disk = (summary.written_s - measured) * 1e3
    p50, p99 = summary.latency_percentiles_ms()
    return {
        "rows": summary.n_rows,
        "expected": expected,
        "lost": expected - summary.n_rows,
        "disk_p50": float(np.percentile(to_disk, 50)),
        "disk_p99": float(np.percentile(to_disk, 99)),
        "disk_max": float(np.max(to_disk)),
        "recv_p50": p50,
        "recv_p99": p99,
        "load_ticks": worker.ticks,
    }


def _peer(seconds: float, folder: Path) -> dict[str, float]:
    from sksurgerynditracker.nditracker import NDITracker

    protocol = load_protocol()
    roms = [str(protocol.tracker.probe_rom), str(protocol.tracker.reference_rom)]
    with start_simulator(ScenarioConfig(model="vega", rate_hz=RATE_HZ), port=0) as sim:
        import contextlib
        import io

        devnull = os.open(os.devnull, os.O_WRONLY)
        saved = os.dup(1)
        os.dup2(devnull, 1)  # the client's ping prints to stdout
        try:
            tracker = NDITracker({"tracker type": "vega", "ip address": "127.0.0.1", "port": sim.port,
                                  "romfiles": roms, "use quaternions": True})
        finally:
            os.dup2(saved, 1)
            os.close(saved)
            os.close(devnull)
        tracker.start_tracking()
        seen: list[int] = []
        written: list[float] = []
        with contextlib.redirect_stdout(io.StringIO()), open(folder / "demo-peer.tsv", "w", newline="") as f, _ConsoleLoad():
            w = csv.writer(f, delimiter="\t")
            t_end = time.monotonic() + seconds
            last = None
            while time.monotonic() < t_end:
                _, _, frames, tracking, quality = tracker.get_frame()
                k = int(frames[0])
                if k != last:
                    last = k
                    w.writerow([k, *np.asarray(tracking[0]).reshape(-1).tolist(), quality[0]])
                    f.flush()
                    seen.append(k)
                    written.append(time.monotonic())
                time.sleep(0.5 / RATE_HZ)
        tracker.close()
        measured = np.array([sim.frame_time_s(k) for k in seen])
    expected = seen[-1] - seen[0] + 1
    to_disk = (np.asarray(written) - measured) * 1e3
    return {
        "rows": len(seen),
        "expected": expected,
        "lost": expected - len(seen),
        "disk_p50": float(np.percentile(to_disk, 50)),
        "disk_p99": float(np.percentile(to_disk, 99)),
        "disk_max": float(np.max(to_disk)),
        "recv_p50": float("nan"),
        "recv_p99": float("nan"),
        "load_ticks": float("nan"),
    }


def main(quick: bool = False) -> None:
    seconds = 20.0 if quick else 600.0
    peer_seconds = 20.0 if quick else 120.0
    logging.getLogger("study.devices.polaris").setLevel(logging.ERROR)  # one warning per gap otherwise
    with tempfile.TemporaryDirectory() as tmp:
        ours = _ours(seconds, Path(tmp))
        quiet = _ours(peer_seconds, Path(tmp), load=False)
        peer = _peer(peer_seconds, Path(tmp))
    print(f"Polaris capture at {RATE_HZ:g} Hz on loopback, console load running (quick={quick})")
    header = f"{'recorder':<46} {'s':>5} {'rows':>6} {'lost':>5} {'disk p50':>9} {'disk p99':>9} {'disk max':>9} {'recv p99':>9}"
    print(header)
    print("-" * len(header))
    for name, s, r in (("study PolarisTracker + record_tracker_demo", seconds, ours),
                       ("  the same without the console load", peer_seconds, quiet),
                       ("peer: NDITracker.get_frame loop + csv", peer_seconds, peer)):
        print(f"{name:<46} {s:>5.0f} {r['rows']:>6d} {r['lost']:>5d} {r['disk_p50']:>8.2f}m {r['disk_p99']:>8.2f}m "
              f"{r['disk_max']:>8.2f}m {r['recv_p99']:>8.2f}m")
    print("disk = camera measurement -> row flushed (ms); recv = reply received -> row flushed (ms)")
    verdict = "met" if ours["lost"] == 0 else "NOT met"
    print(f"target: zero frames lost over {seconds:.0f} s -> {verdict} ({ours['lost']} lost of {ours['expected']})")
    load1, _, _ = os.getloadavg()
    print(f"machine load average during the run: {load1:.1f} on {os.cpu_count()} CPUs (other processes compete for the cores)")


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
