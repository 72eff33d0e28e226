"""The one recording pipeline: pose source -> per-frame stage -> crash-safe writer (``docs/recording.md``).

:class:`Pipeline` records from any :class:`~study.devices.base.PoseSource` through a :class:`Stage`
(:class:`PoseRows` for a tracked probe, :class:`~study.ar.stage.ArStage` for M2 with the RCM solve
and the headset stream) into ``demo-<k>.tsv``, on the device's wall clock or a simulator's lock-step
clock (:class:`Clock`); :func:`record` decides whether it runs in this process or in a process of its
own (:class:`Placement`).
"""

from study.recording.pipeline import (
    MAX_CONSECUTIVE_BAD_REPLIES,
    CaptureStats,
    Clock,
    Pipeline,
    Recording,
    RecordingResult,
    Row,
    Stage,
)
from study.recording.placement import PipelineSpec, Placement, Scheduling, record
from study.recording.rows import TRACKER_COLUMNS, PoseRows, PoseRowsSpec, TipRows, resolve_calibration

__all__ = [
    "MAX_CONSECUTIVE_BAD_REPLIES",
    "TRACKER_COLUMNS",
    "CaptureStats",
    "Clock",
    "Pipeline",
    "PipelineSpec",
    "Placement",
    "PoseRows",
    "PoseRowsSpec",
    "Recording",
    "RecordingResult",
    "Row",
    "Scheduling",
    "Stage",
    "TipRows",
    "record",
    "resolve_calibration",
]
