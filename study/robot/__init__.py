"""The robot layer: LWR 4+ model, RCM geometry and solver, reproduction controller (metres, radians).

Pure numpy; the only I/O is the reproduction run files (:mod:`study.robot.runfile`).
"""

from study.robot.control import ControllerSettings, ReproductionRun, StepResult, control_step, damped_pinv, reproduce
from study.robot.errors import ReproductionError
from study.robot.kinematics import LWR4, ChainState, chain_state
from study.robot.rcm import RcmIkResult, RcmStatus, insertion_depth, rcm_distance, reach_shell_m, solve_rcm_ik
from study.robot.runfile import RUN_COLUMNS, SHARED_COLUMNS, read_run, run_path, write_run
from study.robot.shared import (
    OperatorEvent,
    SharedControl,
    SharedRun,
    SharedStep,
    ViaPointRecord,
    learned_mahalanobis,
    reproduce_shared,
)

__all__ = [
    "LWR4",
    "ChainState",
    "ControllerSettings",
    "ReproductionError",
    "ReproductionRun",
    "OperatorEvent",
    "SharedControl",
    "SharedRun",
    "SharedStep",
    "StepResult",
    "ViaPointRecord",
    "learned_mahalanobis",
    "reproduce_shared",
    "SHARED_COLUMNS",
    "control_step",
    "damped_pinv",
    "read_run",
    "reproduce",
    "run_path",
    "write_run",
    "RcmIkResult",
    "RcmStatus",
    "RUN_COLUMNS",
    "chain_state",
    "insertion_depth",
    "rcm_distance",
    "reach_shell_m",
    "solve_rcm_ik",
]
