"""Runtime of the AR-assisted robot-learning study platform.

Layers, lowest first (a module imports only from layers below it; ``tests/test_layers.py`` enforces it):

* ``study.geometry`` -- rigid transforms in the A2B convention
* ``study.calibration``, ``study.learning``, ``study.robot``, ``study.questionnaires`` -- pure maths
* ``study.data``, ``study.protocol`` -- the versioned data layout and protocol files
* ``study.devices``, ``study.sim``, ``study.ar`` -- sockets, serial ports, simulators, pybullet
* ``study.session`` -- participants, the protocol runner, resume
* ``study.console``, ``study.commands``, ``study.cli`` -- the operator console (Qt) and the command line
"""

__version__ = "0.1.0"
