"""The stage providers: the callables the session runner calls to do each step's work.

The runner knows the protocol's steps and keeps the record; it does not know devices.  Each step's
work is a provider, a plain callable taking one request record:

========================  =====================================  ======================================
provider                  request                                 returns
========================  =====================================  ======================================
``calibrate``             :class:`CalibrationRequest`             summary dict; ``"accepted": False``
                                                                  keeps the step open for a repeat
``record_demo``           :class:`DemoRequest`                    optional dict of notes (logged)
``answer_tlx``            :class:`TlxRequest`                     None (fills ``request.form``)
``learn``                 :class:`LearningRequest`                dict of outputs (logged)
``reproduce``             :class:`ReproductionRequest`            dict of outputs (logged)
========================  =====================================  ======================================

A ``record_demo`` provider records one demonstration to ``request.path`` through
:class:`study.data.DemoWriter`, putting ``request.sidecar`` into the sidecar meta, and returns when
``request.stop_event`` is set (the operator stopped, discarded or aborted) or when the recording ends
by itself (a simulated person reached the end dot), closing the writer cleanly in both cases.  It
runs in a worker thread.  If it raises, the runner flags the demo and lets the operator repeat it.

A provider left as ``None`` means that stage is not available in this setup: calibration, learning
and reproduction are then logged as skipped; a demo or TLX step without one waits for the operator
(the console submits the TLX form itself).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from study.data import Participant
from study.protocol import Modality, Protocol
from study.questionnaires import TlxForm

__all__ = [
    "CalibrationRequest",
    "DemoRequest",
    "LearningRequest",
    "ReproductionRequest",
    "StageProviders",
    "TlxRequest",
]


@dataclass(frozen=True, eq=False)
class CalibrationRequest:
    """Run the calibration checks for one participant and write ``path`` (``calibration.json``)."""

    data_root: Path
    participant: Participant
    protocol: Protocol
    path: Path


@dataclass(frozen=True, eq=False)
class DemoRequest:
    """Record one demonstration.

    Attributes
    ----------
    modality : Modality
    repetition : int
        Which repetition (1..modality.repetitions) this recording would be if accepted.
    demo_number : int
        k of ``demo-<k>.tsv``; never reused, so discarded and cut recordings stay on disk.
    path : Path
        The TSV to create.
    stop_event : threading.Event
        Set when the operator stops, discards or aborts.
    calibration_path : Path
        The participant's ``calibration.json`` (may not exist if calibration was skipped).
    sidecar : dict
        Keys the provider puts into the DemoWriter meta (participant_id, modality, repetition, ...).
    """

    data_root: Path
    participant: Participant
    protocol: Protocol
    modality: Modality
    repetition: int
    demo_number: int
    path: Path
    stop_event: threading.Event
    calibration_path: Path
    sidecar: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class TlxRequest:
    """Fill in ``form`` (a fresh :class:`~study.questionnaires.TlxForm`) after ``modality``."""

    participant: Participant
    protocol: Protocol
    modality: Modality
    form: TlxForm


@dataclass(frozen=True, eq=False)
class LearningRequest:
    """Learn a trajectory from the accepted demos of one modality.

    ``demo_paths`` are the accepted demos (clean stop, not discarded), in recording order; write
    ``gmr.tsv`` and ``gmr-model.json`` into ``out_dir`` (the modality folder).
    """

    data_root: Path
    participant: Participant
    protocol: Protocol
    modality: Modality
    demo_paths: tuple[Path, ...]
    out_dir: Path


@dataclass(frozen=True, eq=False)
class ReproductionRequest:
    """Reproduce the trajectory learned from one modality (``gmr_path``) into ``out_dir``."""

    data_root: Path
    participant: Participant
    protocol: Protocol
    modality: Modality
    gmr_path: Path
    out_dir: Path


@dataclass
class StageProviders:
    """The providers of one setup (simulated rig, lab devices); any may be None (see module doc)."""

    calibrate: Callable[[CalibrationRequest], Mapping[str, Any] | None] | None = None
    record_demo: Callable[[DemoRequest], Mapping[str, Any] | None] | None = None
    answer_tlx: Callable[[TlxRequest], None] | None = None
    learn: Callable[[LearningRequest], Mapping[str, Any] | None] | None = None
    reproduce: Callable[[ReproductionRequest], Mapping[str, Any] | None] | None = None
    #: a name for the log ("simulated", "lab", ...)
    name: str = "custom"
