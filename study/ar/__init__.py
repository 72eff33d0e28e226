"""The live M2 loop and the headset stream (paper Sec. II-C, Fig. 1b/6).

Tracker frame -> probe tip in {B} (eq. 1) -> RCM-constrained configuration -> feasibility ->
OpenIGTLink TRANSFORMs in the headset frame {H} (``docs/ar-stream.md``), and the M2 recording.
"""

from study.ar.columns import AR_EXTRA_COLUMNS, ArColumns
from study.ar.feasibility import ArFrame, FeasibilityLimits, RcmEvaluator, probe_shaft_rcm_distance_mm
from study.ar.live import (
    ArCalibration,
    ArStream,
    LiveLoop,
    LiveStats,
    ReplaySource,
    SourceExhausted,
    frames_from_motion,
    live_loop_for,
    m2_demo_provider,
    record_stepped,
    replay_demo,
    run_live_demo,
)
from study.ar.messages import DEVICE_NAMES, HeadsetFrames, build_messages, pack_messages, parse_state, scene_transforms_mm
from study.ar.recorder import M2_COLUMNS, M2Recorder
from study.ar.server import HeadsetServer
from study.ar.simulated import simulated_probe_frames

__all__ = [
    "AR_EXTRA_COLUMNS",
    "DEVICE_NAMES",
    "M2_COLUMNS",
    "ArCalibration",
    "ArColumns",
    "ArStream",
    "ArFrame",
    "FeasibilityLimits",
    "HeadsetFrames",
    "HeadsetServer",
    "LiveLoop",
    "LiveStats",
    "M2Recorder",
    "RcmEvaluator",
    "ReplaySource",
    "SourceExhausted",
    "build_messages",
    "frames_from_motion",
    "live_loop_for",
    "m2_demo_provider",
    "pack_messages",
    "parse_state",
    "probe_shaft_rcm_distance_mm",
    "record_stepped",
    "replay_demo",
    "run_live_demo",
    "scene_transforms_mm",
    "simulated_probe_frames",
]
