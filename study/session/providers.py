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
``shared_control``        :class:`SharedControlRequest`           :class:`SharedRunResult`
========================  =====================================  ======================================

A ``shared_control`` provider runs ONE repetition of the shared-control condition per call (the
runner calls it once per repetition, so that a session killed mid-condition keeps the runs done
and resumes at the next one): it writes ``request.run_path`` (``run-<k>.tsv`` and its
``run-<k>.json`` sidecar, :mod:`study.robot.runfile`) and returns the run's path and the sidecar's
``shared_control`` object, from which the runner logs every operator input.  The sidecar carries
``participant_id``, ``modality`` (the condition id), ``learned_from`` and ``repetition``: on resume
the runner counts a run written before a crash (but not yet logged) only if its sidecar has its
``repetition``.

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
from study.protocol import Modality, Protocol, SharedControlCondition
from study.questionnaires import TlxForm

__all__ = [
    "CalibrationRequest",
    "DemoRequest",
    "LearningRequest",
    "ReproductionRequest",
    "SharedControlRequest",
    "SharedRunResult",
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


@dataclass(frozen=True, eq=False)
class SharedControlRequest:
    """Run one repetition of the shared-control condition.

    Attributes
    ----------
    condition : SharedControlCondition
        The protocol's condition (id, learned_from, via_point_sd_mm, correction_threshold_mm, ...).
    gmr_path : Path
        The learned ``gmr.tsv`` of ``condition.learned_from``, the trajectory to adapt.
    out_dir : Path
        ``sub-<id>/<condition id>/``.
    repetition : int
        Which repetition (1..condition.repetitions) this run is.
    run_number : int
        k of ``run-<k>.tsv``; never reused (a run cut by a crash keeps its number).
    run_path : Path
        ``out_dir / f"run-{run_number}.tsv"``, the run file to write.
    """

    data_root: Path
    participant: Participant
    protocol: Protocol
    condition: SharedControlCondition
    gmr_path: Path
    out_dir: Path
    repetition: int
    run_number: int
    run_path: Path


@dataclass(frozen=True)
class SharedRunResult:
    """What a ``shared_control`` provider returns for one run.

    Attributes
    ----------
    path : Path
        The run file written (``run-<k>.tsv``).
    shared_control : dict
        The sidecar's ``shared_control`` object (via_points, holds, n_accepted, n_refused, ...;
        docs/data-format.md), the operator inputs the runner logs.
    summary : dict
        A few figures of the run for the log (e_tra, e_rcm, ...).
    """

    path: Path
    shared_control: Mapping[str, Any]
    summary: Mapping[str, Any] = field(default_factory=dict)


@dataclass
class StageProviders:
    """The providers of one setup (simulated rig, lab devices); any may be None (see module doc)."""

    calibrate: Callable[[CalibrationRequest], Mapping[str, Any] | None] | None = None
    record_demo: Callable[[DemoRequest], Mapping[str, Any] | None] | None = None
    answer_tlx: Callable[[TlxRequest], None] | None = None
    learn: Callable[[LearningRequest], Mapping[str, Any] | None] | None = None
    reproduce: Callable[[ReproductionRequest], Mapping[str, Any] | None] | None = None
    shared_control: Callable[[SharedControlRequest], SharedRunResult] | None = None
    #: a name for the log ("simulated", "lab", ...)
    name: str = "custom"
