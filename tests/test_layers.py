"""Import layering: each layer imports only from layers below it; Qt only in the console, pybullet
only in the simulation, no sockets or devices in the pure maths."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# rank of each top-level module (lower = more fundamental); a module may import ranks <= its own
RANKS = {
    "study.errors": 0,
    "study.geometry": 0,
    "study.data": 1,
    "study.protocol": 1,
    "study.calibration": 2,
    "study.learning": 2,
    "study.robot": 2,
    "study.questionnaires": 2,
    "analysis": 3,
    "study.devices": 4,
    "study.sim": 4,
    "study.ar": 4,
    "study.session": 5,
    "study.console": 6,
    "study.commands": 6,
    "study.cli": 6,
    "study.__main__": 6,
    "study": 0,  # the package's own __init__ (version string only)
}
QT = {"PySide6", "pyqtgraph", "OpenGL", "shiboken6"}
DEVICE_LIBS = {"socket", "serial", "pyigtl", "pylsl", "sksurgerynditracker", "ndicapi", "pybullet", "socketserver"}


def _layer_of(module: str) -> str | None:
    best = None
    for name in RANKS:
        if module == name or module.startswith(name + "."):
            if best is None or len(name) > len(best):
                best = name
    return best


def _modules():
    for top in ("study", "analysis"):
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            yield ".".join(parts), path


def _imports(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module, node.lineno


MODULES = list(_modules())


@pytest.mark.parametrize(("module", "path"), MODULES, ids=[m for m, _ in MODULES])
def test_module_respects_layers(module, path):
    own = _layer_of(module)
    assert own is not None, f"{module} is not assigned a layer in tests/test_layers.py"
    problems = []
    for imported, line in _imports(path):
        top = imported.split(".")[0]
        if top in QT and own != "study.console":
            problems.append(f"{path.name}:{line} imports {imported}: Qt belongs in study.console only")
        if top == "pybullet" and own != "study.sim":
            problems.append(f"{path.name}:{line} imports pybullet: only study.sim may")
        if top in DEVICE_LIBS and RANKS[own] <= 3:
            problems.append(f"{path.name}:{line} imports {imported}: the pure layers touch no devices or sockets")
        if top in ("study", "analysis"):
            target = _layer_of(imported)
            if target is not None and RANKS[target] > RANKS[own]:
                problems.append(f"{path.name}:{line} imports {imported} (layer {RANKS[target]}) from layer {RANKS[own]}")
    assert not problems, "\n".join(problems)


def test_core_imports_load_neither_qt_nor_pybullet():
    code = (
        "import sys, importlib\n"
        "for m in ['study.geometry','study.protocol','study.data','study.calibration','study.learning',"
        "'study.robot','study.questionnaires','analysis','study.devices','study.session']:\n"
        "    importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('PySide6','pyqtgraph','pybullet'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
