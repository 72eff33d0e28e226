"""The console's pages: thin views over the session bridge, the rig and the session layer's models.

One module per page (:mod:`~study.console.pages.start`, ``devices``, ``calibration``, ``demo``,
``tlx``, ``learning``, ``log``) over a shared base (:mod:`~study.console.pages._base`).  Each page
reads the runner's state (the bridge's :class:`~study.session.SessionStatus` snapshot) and what the
session layer makes of the files the steps wrote (:mod:`study.session.progress`,
:mod:`study.session.review`, :mod:`study.session.send`), and turns button presses into one bridge
call; none decides anything about the study.
"""

from __future__ import annotations

from study.console.pages.calibration import CalibrationPage
from study.console.pages.demo import DemoPage
from study.console.pages.devices import DevicesPage
from study.console.pages.learning import LearningPage
from study.console.pages.log import LogPage
from study.console.pages.start import StartPage
from study.console.pages.tlx import TlxPage

__all__ = ["CalibrationPage", "DemoPage", "DevicesPage", "LearningPage", "LogPage", "StartPage", "TlxPage"]
