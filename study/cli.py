"""The ``study`` command: thin argument parsing over the layers below.

Each topic's sub-commands live in ``study/commands/<topic>.py`` with a ``register(sub, groups)``
function; ``groups`` holds the shared command groups (``sim``, ``record``) that several topics add to.
Errors the platform raises on purpose (:class:`~study.errors.StudyError`) are printed as one clear
message with exit code 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from study import __version__
from study.errors import StudyError

# One module per topic; each registers its own sub-commands.
COMMAND_MODULES = (
    "study.commands.protocol",
    "study.commands.demo",
    "study.commands.calibrate",
    "study.commands.tracker",
    "study.commands.robot",
    "study.commands.reproduce",
    "study.commands.learn",
    "study.commands.ar",
    "study.commands.session",
    "study.commands.report",
    "study.commands.console",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="study",
        description="Run and analyse AR-assisted robot learning-from-demonstration studies (simulated rig by default).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sim = sub.add_parser("sim", help="start a device simulator (tracker over CAPI, robot over FRI)")
    record = sub.add_parser("record", help="record a demonstration from a device to the data layout")
    groups = {
        "sim": sim.add_subparsers(dest="sim_command", metavar="DEVICE", required=True),
        "record": record.add_subparsers(dest="record_command", metavar="DEVICE", required=True),
    }
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub, groups)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=(logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)],
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except StudyError as exc:
        print(f"study {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"study {args.command}: interrupted", file=sys.stderr)
        return 130
