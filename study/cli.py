"""The ``study`` command: thin argument parsing over the layers below.

Each topic's sub-commands live in ``study/commands/<topic>.py`` with a ``register(sub, groups)``
function; ``groups`` holds the shared command groups (``sim``, ``record``) that several topics add to.
A bad command line (an unknown option, a value out of its range: the types in
``study/commands/args.py``) is a usage error: one line ``study <command>: error: ...`` and exit code 2.
Errors the platform raises on purpose (:class:`~study.errors.StudyError`) and files that cannot be
read or written (``OSError``) are domain errors: one line and exit code 3.  Never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import NoReturn

from study import __version__
from study.errors import EXIT_DOMAIN, EXIT_INTERRUPTED, EXIT_NOT_ACCEPTED, EXIT_OK, EXIT_USAGE, StudyError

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
    "study.commands.export",
    "study.commands.console",
)


EPILOG = f"""exit codes:
  {EXIT_OK}    done
  {EXIT_NOT_ACCEPTED}    ran to the end, but the result is not acceptable (a calibration over its threshold,
       a reproduction that failed its replay check, a recording that was cut)
  {EXIT_USAGE}    usage error: the command line is wrong (unknown option, a value out of range); nothing was done
  {EXIT_DOMAIN}    domain error: the input or the situation is wrong (a malformed or missing file, a device
       that does not answer, an output that cannot be written); the message says what and what to do
  {EXIT_INTERRUPTED}  interrupted (Ctrl-C)
"""


class StudyArgumentParser(argparse.ArgumentParser):
    """A usage error is one line (what was wrong, where to look) and exit code 2, never the usage block."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _leaf_parsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    out = [parser]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for p in dict.fromkeys(action.choices.values()):  # aliases map to the same parser
                out.extend(_leaf_parsers(p))
    return out


def build_parser(modules: tuple[str, ...] = COMMAND_MODULES) -> argparse.ArgumentParser:
    """The ``study`` parser with the sub-commands of ``modules`` (by default every topic's)."""
    parser = StudyArgumentParser(
        prog="study",
        description="Run and analyse AR-assisted robot learning-from-demonstration studies (simulated rig by default).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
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
    for name in modules:
        importlib.import_module(name).register(sub, groups)
    for p in _leaf_parsers(parser):
        p.set_defaults(_prog=p.prog)  # the deepest sub-command's name wins: "study sim tracker"
    return parser


def _commands(parser: argparse.ArgumentParser) -> set[str]:
    """The top-level command names of ``parser``."""
    return {name for a in parser._actions if isinstance(a, argparse._SubParsersAction) for name in a.choices}


def parser_for(argv: list[str]) -> argparse.ArgumentParser:
    """The parser ``argv`` needs: only the module named after its command if that module registers it.

    A topic module imports what its commands run (``study demo`` the simulator, ``study ar`` the
    AR stream); ``study report`` need not pay for them all.  Anything else (no command, an option
    first, a command another module registers) gets the whole parser, so help and errors are the same.
    """
    name = f"study.commands.{argv[0]}" if argv else ""
    if name in COMMAND_MODULES:
        parser = build_parser((name,))
        if argv[0] in _commands(parser):
            return parser
    return build_parser()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = parser_for(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=(logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)],
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    prog = getattr(args, "_prog", "study")
    try:
        return int(args.func(args) or 0)
    except StudyError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_DOMAIN
    except OSError as exc:  # a file or folder that cannot be read or written, a port in use
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"{prog}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_DOMAIN
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
