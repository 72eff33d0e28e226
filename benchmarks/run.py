"""Run every benchmark and print its table: ``python benchmarks/run.py [--quick] [NAME ...]``.

Each ``benchmarks/bench_<name>.py`` exposes ``main(quick: bool = False)`` that prints one table,
comparing against its peer library in the same run.  ``--quick`` shortens the long runs (minutes
instead of tens of minutes) with the same measurements.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs of the same measurements")
    parser.add_argument("names", nargs="*", help="only these benchmarks (e.g. robot learning)")
    args = parser.parse_args(argv)
    paths = sorted(HERE.glob("bench_*.py"))
    if args.names:
        paths = [p for p in paths if p.stem.removeprefix("bench_") in args.names]
        if not paths:
            parser.error(f"no benchmark named {', '.join(args.names)}")
    failed = []
    for path in paths:
        name = path.stem.removeprefix("bench_")
        print(f"\n=== {name} ===", flush=True)
        start = time.perf_counter()
        try:
            _load(path).main(quick=args.quick)
        except Exception as exc:  # one broken benchmark must not hide the others' tables
            failed.append(name)
            print(f"benchmark {name} failed: {type(exc).__name__}: {exc}", flush=True)
        print(f"({name}: {time.perf_counter() - start:.1f} s)", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
