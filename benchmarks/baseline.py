"""The baseline commit's source, for benchmarks that race today's code against it in the same run.

Issue #21 measures its targets as ratios against the commit it was filed at (:data:`BASELINE_REV`).
:func:`baseline_tree` extracts that commit (``git archive``) of the repository the benchmarks live in
into a temporary folder (removed when the process exits), or takes a folder that already holds it;
:func:`run_in` runs a command with that folder first on ``PYTHONPATH`` so that its ``study`` and
``analysis`` packages are the ones imported.  Both sides run with this interpreter and its
third-party packages: the comparison is of our code alone, which is what a scratch venv of the
baseline would measure, without its install time.

Flags for the benchmarks that use it: ``--baseline REV`` and ``--baseline-path DIR``.
"""

from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: the commit issue #21 was filed at ("today's commit")
BASELINE_REV = "f7d7e0d"
REPO = Path(__file__).resolve().parent.parent

_trees: dict[str, Path] = {}


def baseline_tree(rev: str = BASELINE_REV, path: str | Path | None = None) -> Path:
    """A folder holding the source of ``rev`` (extracted once per process), or ``path`` if given.

    Raises
    ------
    RuntimeError
        If this is not a git checkout (pass ``--baseline-path`` then) or ``rev`` is unknown.
    """
    if path is not None:
        tree = Path(path).resolve()
        if not (tree / "study" / "__init__.py").is_file():
            raise RuntimeError(f"--baseline-path {tree}: no study/ package there")
        return tree
    if rev not in _trees:
        tmp = Path(tempfile.mkdtemp(prefix=f"baseline-{rev}-"))
        atexit.register(shutil.rmtree, tmp, ignore_errors=True)
        archive = subprocess.run(
            ["git", "-C", str(REPO), "archive", "--format=tar", rev], capture_output=True, check=False
        )
        if archive.returncode != 0:
            raise RuntimeError(
                f"git archive {rev} failed ({archive.stderr.decode(errors='replace').strip()}); "
                "run from a git checkout or pass --baseline-path DIR"
            )
        subprocess.run(["tar", "-x", "-C", str(tmp)], input=archive.stdout, check=True)
        _trees[rev] = tmp
    return _trees[rev]


def env_for(tree: Path, extra: dict[str, str] | None = None) -> dict[str, str]:
    """This process's environment with ``tree`` first on ``PYTHONPATH``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tree), *filter(None, [env.get("PYTHONPATH")])])
    env.update(extra or {})
    return env


def imported_from(tree: Path, package: str = "study") -> Path:
    """Where ``package`` is imported from with ``tree`` first on the path (to check the set-up)."""
    out = subprocess.run(
        [sys.executable, "-c", f"import {package}; print({package}.__file__)"],
        env=env_for(tree),
        cwd=tempfile.gettempdir(),
        capture_output=True,
        text=True,
        check=True,
    )
    return Path(out.stdout.strip()).resolve().parent


def run_in(tree: Path, argv: list[str], cwd: Path, env_extra: dict[str, str] | None = None) -> float:
    """Run ``python <argv>`` with ``tree``'s packages; returns its wall time in seconds.

    Raises
    ------
    RuntimeError
        If the command fails (with the tail of its output).
    """
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, *argv], env=env_for(tree, env_extra), cwd=cwd, capture_output=True, text=True, check=False
    )
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
        raise RuntimeError(f"{' '.join(argv)} in {tree} exited {proc.returncode}:\n{tail}")
    return wall
