"""``study console``: the operator console (PySide6 + pyqtgraph) over the session runner and the rig."""

from __future__ import annotations

import argparse
from pathlib import Path

from study.protocol import default_protocol_path

DEFAULT_DATA = Path("participants")


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    """Add ``console``."""
    p = sub.add_parser(
        "console",
        help="the operator console: enrol, devices, calibration, demonstrations, NASA-TLX, learning, reproduction",
        description=(
            "Open the operator console. With the simulated rig (the default) the tracker simulator (CAPI over TCP) "
            "and the virtual KRC (FRI over UDP) are started on loopback for you. --screenshot DIR drives one simulated "
            "participant through every page (2 repetitions per modality) and saves a PNG of each, then quits "
            "(needs a display or Xvfb for the 3D hologram; QT_QPA_PLATFORM=offscreen works without it)."
        ),
    )
    p.add_argument("--data", type=Path, default=None, help=f"study folder (data root with participants.tsv; default ./{DEFAULT_DATA}, or DIR/participants with --screenshot)")
    p.add_argument("--protocol", default=str(default_protocol_path()), help="protocol file (default: the paper's study)")
    p.add_argument("--screenshot", type=Path, default=None, metavar="DIR", help="drive a simulated participant and save a PNG of every page into DIR")
    p.add_argument("--rig", choices=("simulated", "real"), default="simulated", help="simulated rig (default) or the lab's devices")
    p.add_argument("--no-hologram", action="store_true", help="leave out the 3D hologram view (no OpenGL available)")
    p.add_argument("--robot-over-fri", action="store_true", help="simulated M1 demos from the virtual KRC over FRI (real time, with joints)")
    p.add_argument("--replay-videos", action="store_true", help="render each reproduction's PyBullet replay (shown on the learning page)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from study.console.app import run_console, run_screenshots

    if args.screenshot is not None:
        shots = run_screenshots(
            args.screenshot, args.protocol, data=args.data, with_hologram=not args.no_hologram,
            robot_over_fri=args.robot_over_fri, replay_videos=args.replay_videos,
        )
        for path in shots:
            print(path)
        print(f"{len(shots)} screenshots written to {args.screenshot}")
        return 0
    return run_console(
        args.data or DEFAULT_DATA, args.protocol, rig_kind=args.rig, with_hologram=not args.no_hologram,
        robot_over_fri=args.robot_over_fri, replay_videos=args.replay_videos,
    )
