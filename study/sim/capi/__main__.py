"""``python -m study.sim.capi``: the simulator process that :func:`study.sim.capi.start_simulator` starts.

Prints one JSON line on stdout once it listens (``transport``, ``host``, ``port`` or ``pty``,
``epoch_s``, ``pid``), then serves until SIGTERM/SIGINT.  People use ``study sim tracker``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys

from study.sim.capi.scenario import ScenarioConfig, TrackerScenario
from study.sim.capi.server import CapiServer


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m study.sim.capi", description=__doc__)
    parser.add_argument("--scenario-json", default=None, help="the ScenarioConfig as JSON")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--pty", action="store_true", help="serve on a pseudo-terminal instead of TCP")
    parser.add_argument("--log-level", default="WARNING")
    parser.add_argument(
        "--watch-stdin", action="store_true", help="exit when stdin closes (the parent process is gone)"
    )
    parser.add_argument(
        "--fifo",
        action="store_true",
        help="serve under SCHED_FIFO (a real tracker has a processor of its own; needs CAP_SYS_NICE)",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if args.fifo:
        from study.devices.scheduling import fifo_scheduling

        fifo_scheduling(True)
    config = ScenarioConfig.from_json(args.scenario_json) if args.scenario_json else ScenarioConfig()
    scenario = TrackerScenario(config)
    if config.demo_mode == "per_tstart":
        for demo in config.queued_demos():
            scenario.demo_track(demo)  # build the demonstrations given up front before announcing readiness
    else:
        _ = scenario.cycle_frames  # build the scripted motion before announcing readiness
    server = CapiServer(scenario, transport="pty" if args.pty else "tcp", host=args.host, port=args.port)
    server.open()
    if args.watch_stdin:
        server.watch_parent(sys.stdin.fileno(), reply_fd=sys.stdout.fileno())

    def stop(signum: int, frame: object) -> None:
        server.shutdown()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    info = {
        "transport": server.transport,
        "host": server.host,
        "port": server.port if server.transport == "tcp" else None,
        "pty": server.pty_name,
        "epoch_s": server.epoch_s,
        "pid": os.getpid(),
        "rate_hz": scenario.rate_hz,
    }
    sys.stdout.write(json.dumps(info) + "\n")
    sys.stdout.flush()
    try:
        server.serve_forever()
    finally:
        server.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
