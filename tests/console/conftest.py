"""Console tests run Qt offscreen (set before Qt is imported); the 3D hologram needs OpenGL and is left out.

The screenshot driver and its helpers are test tooling outside the package (``tools/console_screenshots.py``
at the repository root): the root goes on ``sys.path`` so the tests can import ``tools.console_screenshots``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

import pytest  # noqa: E402

from study.protocol import load_protocol  # noqa: E402


@pytest.fixture(scope="session")
def short_protocol():
    """The paper's protocol with 2 repetitions per modality and fewer calibration poses (fast sessions)."""
    from tools.console_screenshots import shortened_protocol

    return shortened_protocol(load_protocol(), 2, calibration_poses=(100, 25, 8))


@pytest.fixture
def console(qtbot, tmp_path, short_protocol):
    """A console window on the simulated rig with fast simulated demos (no live AR loop, no hologram)."""
    from study.console.app import build_console
    from study.console.rig import ConsoleRig

    rig = ConsoleRig(short_protocol, kind="simulated", time_scale=None, live_ar=False, headset_port=0)
    window = build_console(
        tmp_path / "participants", short_protocol, rig=rig, with_hologram=False, full_screen_tlx=False
    )
    qtbot.addWidget(window)
    window.show()
    yield window
    window._close_confirmed = True
    window.close()
    rig.stop()
