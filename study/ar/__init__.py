"""The live M2 stage and the headset stream (paper Sec. II-C, Fig. 1b/6).

Tracker frame -> probe tip in {B} (eq. 1) -> RCM-constrained configuration -> feasibility ->
OpenIGTLink TRANSFORMs in the headset frame {H} (``docs/ar-stream.md``), as the per-frame stage of the
recording pipeline (:mod:`study.recording`); the M2 recording's columns.
"""

from study.ar.feasibility import ArFrame, FeasibilityLimits, RcmEvaluator, probe_shaft_rcm_distance_mm
from study.ar.messages import (
    DEVICE_NAMES,
    HeadsetFrames,
    build_messages,
    pack_messages,
    parse_state,
    scene_transforms_mm,
)
from study.ar.server import HeadsetServer
from study.ar.stage import M2_COLUMNS, ArCalibration, ArStage, ArStageSpec, feasibility_summary
from study.ar.stream import ArStream

__all__ = [
    "DEVICE_NAMES",
    "M2_COLUMNS",
    "ArCalibration",
    "ArFrame",
    "ArStage",
    "ArStageSpec",
    "ArStream",
    "FeasibilityLimits",
    "HeadsetFrames",
    "HeadsetServer",
    "RcmEvaluator",
    "build_messages",
    "feasibility_summary",
    "pack_messages",
    "parse_state",
    "probe_shaft_rcm_distance_mm",
    "scene_transforms_mm",
]
