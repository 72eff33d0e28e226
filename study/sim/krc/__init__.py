"""The virtual KRC: a KUKA KRC2lr speaking FRI 1.x over UDP on loopback, run as its own process.

``python -m study.sim.krc`` (or ``study sim robot``) starts it; :class:`KrcProcess` starts and stops
it from Python (tests, benchmarks), :class:`KrcServer` keeps one process serving a participant's
demonstrations one KRL session after another (``study demo``).  See ``docs/fri.md``.
"""

from study.sim.krc.arm import AdmittanceParams, SimulatedArm, initial_configuration
from study.sim.krc.faults import FaultConfig, FaultyLink
from study.sim.krc.krc import HandScript, KrcConfig, VirtualKrc
from study.sim.krc.process import KrcProcess, KrcServer, free_udp_port, simulated_robot_demo
from study.sim.krc.stats import CommStats

__all__ = [
    "AdmittanceParams",
    "CommStats",
    "FaultConfig",
    "FaultyLink",
    "HandScript",
    "KrcConfig",
    "KrcProcess",
    "KrcServer",
    "SimulatedArm",
    "VirtualKrc",
    "free_udp_port",
    "initial_configuration",
    "simulated_robot_demo",
]
