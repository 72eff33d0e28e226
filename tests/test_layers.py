"""Import layering as import-linter contracts (pyproject.toml ``[tool.importlinter]``): each layer imports
only from the layers below it, the simulation sits above the runtime, Qt only in the console, pybullet
only in the simulation, no sockets or devices in the pure maths.  The contracts are checked on the tree,
and shown to fail on purpose on a copy with one forbidden edge."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LINT_IMPORTS = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")

pytestmark = pytest.mark.skipif(
    LINT_IMPORTS is None, reason="import-linter is not installed (it is in the 'test' extra)"
)


def _lint(tree: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(tree))  # the copy's packages before the installed ones
    return subprocess.run(
        [LINT_IMPORTS, "--config", str(tree / "pyproject.toml"), "--no-cache"],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _copy_tree(tmp_path: Path) -> Path:
    tree = tmp_path / "tree"
    for package in ("study", "analysis"):
        shutil.copytree(ROOT / package, tree / package, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tree / "pyproject.toml")
    return tree


def test_the_import_contracts_hold():
    out = subprocess.run(
        [LINT_IMPORTS, "--config", str(ROOT / "pyproject.toml"), "--no-cache"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 broken" in out.stdout


@pytest.mark.parametrize(
    ("module", "line", "expected"),
    [
        ("study/ar/stage.py", "from study.sim.rig import SimulatedRig", "study.ar.stage -> study.sim.rig"),
        ("study/session/lab.py", "import study.sim.study", "study.session.lab -> study.sim.study"),
        (
            "study/devices/polaris.py",
            "from study.recording import Pipeline",
            "study.devices.polaris -> study.recording",
        ),
        ("study/robot/kinematics.py", "import PySide6", "study.robot.kinematics -> PySide6"),
        ("study/learning/gmm.py", "import socket", "study.learning.gmm -> socket"),
    ],
)
def test_a_forbidden_edge_breaks_the_contracts(tmp_path, module, line, expected):
    tree = _copy_tree(tmp_path)
    target = tree / module
    target.write_text(target.read_text(encoding="utf-8") + f"\n{line}  # the forbidden edge\n", encoding="utf-8")
    out = _lint(tree)
    assert out.returncode != 0, out.stdout
    assert "BROKEN" in out.stdout and expected in out.stdout, out.stdout


def test_core_imports_load_neither_qt_nor_pybullet():
    code = (
        "import sys, importlib\n"
        "for m in ['study.geometry','study.protocol','study.data','study.calibration','study.learning',"
        "'study.robot','study.questionnaires','analysis','study.devices','study.recording','study.ar','study.session']:\n"
        "    importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('PySide6','pyqtgraph','pybullet'))\n"
        "sim = sorted(m for m in sys.modules if m.startswith('study.sim'))\n"
        "print(','.join(bad + sim))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""  # nor the simulation: the runtime runs without it
