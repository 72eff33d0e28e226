"""``python -m study.sim.krc``: run the virtual KRC as its own process (see ``docs/fri.md``)."""

from __future__ import annotations

import argparse
import logging
import sys

from study.errors import StudyError
from study.sim.krc.options import add_krc_arguments, run_from_args, serve_demos


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m study.sim.krc", description="Virtual KUKA KRC speaking FRI 1.x over UDP (loopback)."
    )
    add_krc_arguments(parser)
    parser.add_argument(
        "--serve",
        action="store_true",
        help="run one KRL session per JSON request line on stdin (a report line each on stdout) until stdin closes",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=(logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)],
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        if args.serve:
            serve_demos(args, sys.stdin, sys.stdout)
            return 0
        run_from_args(args)
    except (StudyError, ValueError, OSError) as exc:
        logging.getLogger("study.sim.krc").error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
