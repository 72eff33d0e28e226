"""Static checks: mypy passes on the core packages and ruff on the whole tree, with the configuration in
pyproject.toml.

The strictness (untyped defs, unused ignores, ...) and the modules left out (study/data,
study/robot/rcm.py, study/robot/runfile.py) are set in ``[tool.mypy]``; the lint rules and the line
length in ``[tool.ruff]``; these tests only run the tools.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ("study/geometry.py", "study/protocol.py", "study/calibration", "study/learning", "study/robot")
# the folders ruff checks and formats
LINTED = ("study", "analysis", "tests", "tools", "benchmarks")

needs_mypy = pytest.mark.skipif(
    importlib.util.find_spec("mypy") is None,
    reason="mypy is not installed (it is in the 'test' extra: pip install -e '.[test]')",
)
needs_ruff = pytest.mark.skipif(
    importlib.util.find_spec("ruff") is None,
    reason="ruff is not installed (it is in the 'test' extra: pip install -e '.[test]')",
)


def _mypy(request: pytest.FixtureRequest, *args: str) -> subprocess.CompletedProcess[str]:
    # the incremental cache lives under .pytest_cache (ignored by git), not in a .mypy_cache of its own
    pytest_cache = getattr(request.config, "cache", None)  # None with -p no:cacheprovider
    cache = pytest_cache.mkdir("mypy") if pytest_cache is not None else None
    cache_args = ["--cache-dir", str(cache)] if cache is not None else []
    return subprocess.run(
        [sys.executable, "-m", "mypy", "--config-file", str(ROOT / "pyproject.toml"), *cache_args, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )


@needs_mypy
def test_mypy_core_packages_clean(request: pytest.FixtureRequest) -> None:
    for rel in CORE:
        assert (ROOT / rel).exists(), f"{rel} is gone: update CORE here and files in [tool.mypy]"
    proc = _mypy(request, *CORE)
    assert proc.returncode == 0, f"mypy found problems (exit {proc.returncode}):\n{proc.stdout}{proc.stderr}"
    assert "Success" in proc.stdout, proc.stdout + proc.stderr


@needs_mypy
def test_mypy_run_reports_errors(request: pytest.FixtureRequest, tmp_path: Path) -> None:
    """The same invocation does fail on a type error, so a clean run above means something."""
    bad = tmp_path / "bad_module.py"
    bad.write_text("x: int = 'not an int'\n", encoding="utf-8")
    proc = _mypy(request, str(bad))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Incompatible types in assignment" in proc.stdout


def _ruff(*args: str, paths: tuple[str, ...] = LINTED) -> subprocess.CompletedProcess[str]:
    # no cache: ruff would otherwise write a .ruff_cache into the checkout
    return subprocess.run(
        [sys.executable, "-m", "ruff", *args, "--no-cache", *paths],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )


@needs_ruff
def test_ruff_check_clean() -> None:
    proc = _ruff("check")
    assert proc.returncode == 0, f"ruff check found problems (exit {proc.returncode}):\n{proc.stdout}{proc.stderr}"


@needs_ruff
def test_ruff_format_leaves_the_tree_unchanged() -> None:
    proc = _ruff("format", "--check")
    assert proc.returncode == 0, (
        f"ruff format would reformat files (exit {proc.returncode}; run `ruff format {' '.join(LINTED)}`):\n"
        f"{proc.stdout}{proc.stderr}"
    )


@needs_ruff
def test_ruff_check_reports_errors(tmp_path: Path) -> None:
    """The same invocation does fail on an unused import, so a clean run above means something."""
    bad = tmp_path / "bad_module.py"
    bad.write_text("import os\n", encoding="utf-8")
    proc = _ruff("check", paths=(str(bad),))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "F401" in proc.stdout
