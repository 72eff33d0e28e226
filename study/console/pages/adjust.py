"""The Adjust mode of the Learning & reproduction page: shared control of a simulated reproduction.

The operator watches the simulated arm follow the learned trajectory (:class:`study.robot.SharedControl`
on the protocol's RCM) in a top (x-y) and a side (x-z) view and adjusts it while it runs: dragging a
handle on the trajectory ahead of the phase and releasing it adds a via-point there, *Hold* ramps the
phase rate to 0, *Resume* back to 1, *Undo* removes the newest accepted via-point.  Every input goes
to the controller (which decides: a refused via-point comes back with its reason) and is logged in
``session.jsonl`` through :meth:`study.session.SessionRunner.log_shared_control` with its run time.
At the end the run is written with :mod:`study.robot.runfile` as ``sub-<id>/<condition>/run-<k>``.

:class:`AdjustRun` is the model (one run: the controller, its samples, the log, the run file); it
uses no Qt (a test drives it without a window).  :class:`AdjustPanel` is its view: it reflects
the controller's state and turns mouse and button input into calls on the model.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

from study.console.bridge import SessionBridge
from study.console.pages._base import CONTOUR_PEN, GMR_PEN, RUN_PEN, plot
from study.data.layout import modality_dir
from study.errors import StudyError
from study.learning import GaussianTrajectory
from study.protocol import Protocol
from study.robot import LWR4, SharedControl, SharedRun, SharedStep, ViaPointRecord
from study.robot.errors import ReproductionError
from study.robot.rcm import rcm_distance
from study.robot.runfile import next_run_number, run_path, write_run
from study.robot.shared import shared_run_from_steps
from study.session.review import LearnedTrajectory, load_learned, tube_outline_xy

__all__ = ["AdjustPanel", "AdjustRun", "AdjustSource", "DEFAULT_CONDITION", "DEFAULT_LEARNED_FROM"]

log = logging.getLogger(__name__)

DEFAULT_CONDITION = "M3"
DEFAULT_LEARNED_FROM = "M2"

ADAPTED_PEN = pg.mkPen((20, 140, 60), width=3)
TUBE_PEN = pg.mkPen((190, 40, 160, 170), width=1)
TUBE_BRUSH = pg.mkBrush(190, 40, 160, 35)
HANDLE_PEN = pg.mkPen((20, 140, 60), width=2)


@dataclass(frozen=True)
class AdjustSource:
    """Where an adjusted run comes from and goes to.

    Attributes
    ----------
    data_root : Path
    participant_id : str
    learned_from : str
        The modality whose ``gmr.tsv`` is adapted (``M2`` by default).
    condition : str
        The condition's folder (``M3`` by default): the run is ``sub-<id>/<condition>/run-<k>``.
    """

    data_root: Path
    participant_id: str
    learned_from: str
    condition: str

    @property
    def gmr_path(self) -> Path:
        return modality_dir(self.data_root, self.participant_id, self.learned_from) / "gmr.tsv"

    @property
    def out_dir(self) -> Path:
        return modality_dir(self.data_root, self.participant_id, self.condition)


def shared_control_defaults(protocol: Protocol) -> tuple[str, str, float]:
    """``(condition id, learned_from, via_point_sd_mm)`` from the protocol's ``[shared_control]``, or the defaults."""
    sc = protocol.shared_control
    if sc is None:
        return DEFAULT_CONDITION, DEFAULT_LEARNED_FROM, 1.0
    return sc.id, sc.learned_from, float(sc.via_point_sd_mm)


class AdjustRun:
    """One shared-control reproduction driven by the operator: the controller, its samples, its log, its file.

    Parameters
    ----------
    control : SharedControl
        The controller, already at the manual insertion.
    learned : LearnedTrajectory
        What ``control`` follows (drawn as the learned mean and tube).
    source : AdjustSource
    sd_mm : float
        The tolerance given to every via-point (the protocol's ``via_point_sd_mm``).
    log_input : callable, optional
        ``log_input(action, **payload)``, e.g. :meth:`study.session.SessionRunner.log_shared_control`;
        None logs nothing (:attr:`logged` is False).
    meta : dict, optional
        Extra sidecar keys of the run file.
    protocol_name : str, optional
        Written in the sidecar (``protocol``).
    """

    def __init__(
        self,
        control: SharedControl,
        learned: LearnedTrajectory,
        source: AdjustSource,
        *,
        sd_mm: float = 1.0,
        log_input: Callable[..., Any] | None = None,
        meta: dict[str, Any] | None = None,
        protocol_name: str | None = None,
    ) -> None:
        self.control = control
        self.learned = learned
        self.source = source
        self.sd_mm = float(sd_mm)
        self._log = log_input
        self.meta = dict(meta or {})
        self.protocol_name = protocol_name
        self.steps: list[SharedStep] = []
        self.stopped_reason: str | None = None
        self.saved: Path | None = None
        #: why the last undo was refused (None if it was not)
        self.undo_refused: str | None = None
        #: the run number this run will be written as (its inputs are logged with it as ``run``)
        self.k = next_run_number(source.out_dir)

    @property
    def logged(self) -> bool:
        """Whether the inputs go to a session log."""
        return self._log is not None

    @property
    def done(self) -> bool:
        """The phase reached the end and the arm settled, or the run was stopped (:attr:`stopped_reason`)."""
        return bool(self.control.done) or self.stopped_reason is not None

    def _record(self, action: str, **payload: Any) -> None:
        if self._log is not None:
            c = self.control
            self._log(action, run=self.k, at_s=float(c.t_s), phase_s=float(c.phase_s), operator="console", **payload)

    # -- the controller ---------------------------------------------------------------------
    def advance(self, n_steps: int) -> int:
        """Run up to ``n_steps`` control periods (fewer when the run ends); returns how many ran."""
        c = self.control
        stop_m = c.settings.stop_rcm_error_m
        ran = 0
        while ran < n_steps and not self.done:
            s = c.step()
            self.steps.append(s)
            ran += 1
            if stop_m is not None:  # the protocol's e_rcm guard, as study.robot.reproduce_shared applies it
                e_m = float(rcm_distance(c.rcm_mm / 1000.0, s.tip_mm / 1000.0, s.axis))
                if e_m > stop_m:
                    self.stopped_reason = (
                        f"e_rcm {e_m * 1e3:.2f} mm exceeded the maximum {stop_m * 1e3:.2f} mm at t = {s.t_s:.3f} s"
                    )
        return ran

    @property
    def tip_mm(self) -> np.ndarray:
        """The executed tip so far, shape (k, 3) mm."""
        if not self.steps:
            return np.empty((0, 3))
        return np.array([s.tip_mm for s in self.steps])

    # -- operator inputs --------------------------------------------------------------------
    def add_via_point(self, t_s: float, point_mm: Any) -> ViaPointRecord:
        """Ask for a via-point at phase ``t_s`` through ``point_mm`` (3,); logged as ``via_point`` or ``refused``."""
        rec = self.control.add_via_point(float(t_s), np.asarray(point_mm, dtype=float), self.sd_mm, source="console")
        self._record("via_point" if rec.accepted else "refused", **_via_point_json(rec))
        return rec

    def hold(self) -> None:
        self.control.hold(source="console")
        self._record("hold", source="console")

    def resume(self) -> None:
        self.control.resume(source="console")
        self._record("resume", source="console")

    def undo(self) -> ViaPointRecord | None:
        """Remove the newest accepted via-point; the record undone, or None (nothing to undo, or the
        controller refused: :attr:`undo_refused` says why, logged as ``undo`` with ``accepted: false``)."""
        c = self.control
        had = any(v.accepted and v.undone_at_s is None for v in c.via_points)
        rec = c.undo(source="console")
        self.undo_refused = None
        if rec is not None:
            self._record("undo", **_via_point_json(rec))
        elif had:
            last = c.events()[-1]
            self.undo_refused = str(last.get("reason") or "the controller refused the undo")
            self._record("undo", seq=last.get("seq"), accepted=False, reason=self.undo_refused, source="console")
        return rec

    # -- the run file -----------------------------------------------------------------------
    #: keep every n-th control sample in the TSV (10: 100 Hz at 1 kHz), as the study's reproductions
    decimate = 10

    def shared_run(self, *, gmr: str | None = None) -> SharedRun:
        """The run so far as a :class:`study.robot.SharedRun` (what :func:`study.robot.reproduce_shared`
        returns for a scripted run), for :func:`study.robot.runfile.write_run`."""
        return shared_run_from_steps(
            self.control,
            self.steps,
            stopped_reason=self.stopped_reason,
            shared_meta={"condition": self.source.condition, "gmr": gmr},
        )

    def save(self) -> Path:
        """Write the run as ``sub-<id>/<condition>/run-<k>.tsv`` (+ sidecar) and log ``run_saved``; returns the path."""
        if self.saved is not None:
            return self.saved
        out = self.source.out_dir
        out.mkdir(parents=True, exist_ok=True)
        if run_path(out, self.k).exists():  # written meanwhile (the runner's shared step): the next free number
            self.k = next_run_number(out)
        path = run_path(out, self.k)
        gmr = self.source.gmr_path.relative_to(self.source.data_root).as_posix()
        meta = {
            "participant_id": self.source.participant_id,
            "modality": self.source.condition,
            "learned_from": self.source.learned_from,
            "source": gmr,
            "target": "simulation",
            "operator": "console",
            "protocol": self.protocol_name,
            **self.meta,
        }
        write_run(self.shared_run(gmr=gmr), path, meta, decimate=self.decimate)
        self.saved = path
        self._record(
            "run_saved",
            path=path.relative_to(self.source.data_root).as_posix(),
            n_accepted=sum(1 for v in self.control.via_points if v.accepted),
            n_refused=sum(1 for v in self.control.via_points if not v.accepted),
        )
        log.info("shared-control run saved: %s", path)
        return path


def _via_point_json(rec: ViaPointRecord) -> dict[str, Any]:
    return rec.to_json()


def _tube_outline(mean: np.ndarray, cov: np.ndarray, axes: tuple[int, int], *, across: bool) -> np.ndarray:
    """Closed outline of the 2-sigma tube in the plane of ``axes``, shape (2m + 1, 2).

    ``across``: mean +- 2 sd across the path in that plane (:func:`study.session.review.tube_outline_xy`,
    the top view).  Otherwise mean +- 2 sd of the second axis (the side view's z: the path folds back
    and forth in x-z, where a normal across it turns erratically).
    """
    a = list(axes)
    if across:
        return tube_outline_xy(mean[:, a], cov[:, a][:, :, a])
    off = 2.0 * np.sqrt(np.maximum(cov[:, a[1], a[1]], 0.0))
    upper = np.column_stack([mean[:, a[0]], mean[:, a[1]] + off])
    lower = np.column_stack([mean[:, a[0]], mean[:, a[1]] - off])
    return np.vstack([upper, lower[::-1], upper[:1]])


class _View:
    """One projection (top: x-y, side: x-z) of the learned mean, its tube, the adapted trajectory,
    the executed tip, the phase marker, the via-points and the draggable handles."""

    def __init__(self, heading: str, axes: tuple[int, int], names: tuple[str, str], *, top: bool) -> None:
        self.axes = axes
        self.is_top = top
        self.widget = plot(heading, f"{names[0]} (mm)", f"{names[1]} (mm)")
        self.widget.setAspectLocked(top)  # the side view magnifies z: its tube is about a millimetre
        self.widget.addLegend(offset=(5, 5))
        self.handles: list[pg.TargetItem] = []

    def xy(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pts = np.atleast_2d(pts)
        return pts[:, self.axes[0]], pts[:, self.axes[1]]

    def draw_learned(self, learned: LearnedTrajectory, contour: np.ndarray | None) -> None:
        """Clear the view and draw the learned mean and its 2-sigma tube; the range is fixed to them (a drag
        or a far via-point does not rescale the view)."""
        w = self.widget
        w.clear()
        self.handles = []
        if contour is not None:
            w.plot(*self.xy(contour), pen=CONTOUR_PEN, name="reference contour")
        tube = _tube_outline(learned.mean_mm, learned.cov_mm2, self.axes, across=self.is_top)
        outline = pg.arrayToQPath(tube[:, 0], tube[:, 1])
        outline.setFillRule(QtCore.Qt.FillRule.WindingFill)  # a folded outline is filled, not holed
        fill = QtWidgets.QGraphicsPathItem(outline)
        fill.setBrush(TUBE_BRUSH)
        fill.setPen(pg.mkPen(None))
        w.addItem(fill)
        w.plot(tube[:, 0], tube[:, 1], pen=TUBE_PEN, name="learned 2-sigma tube")
        w.plot(*self.xy(learned.mean_mm), pen=GMR_PEN, name="learned mean X_d")
        self.adapted = w.plot([], [], pen=ADAPTED_PEN, name="adapted X_d")
        self.tip = w.plot([], [], pen=RUN_PEN, name="executed tip")
        self.vias = w.plot([], [], pen=None, symbol="star", symbolSize=16, symbolBrush=(20, 140, 60), name="via-points")
        self.refused = w.plot(
            [], [], pen=None, symbol="x", symbolSize=14, symbolBrush=(200, 30, 30), name="refused via-points"
        )
        self.marker = w.plot([], [], pen=None, symbol="o", symbolSize=14, symbolBrush=(20, 20, 20), name="phase")
        for item in (self.vias, self.refused, self.marker):
            item.setZValue(50)  # above the handles (a handle under a via-point stays draggable by its rim)
        lo, hi = tube.min(axis=0), tube.max(axis=0)
        pad = np.maximum(0.08 * (hi - lo), 2.0)
        w.disableAutoRange()
        w.setRange(xRange=(lo[0] - pad[0], hi[0] + pad[0]), yRange=(lo[1] - pad[1], hi[1] + pad[1]), padding=0)

    def add_handle(self, pos: tuple[float, float], on_release: Callable[[pg.TargetItem], None]) -> pg.TargetItem:
        h = pg.TargetItem(
            pos=pos, size=9, symbol="o", pen=HANDLE_PEN, brush=pg.mkBrush(255, 255, 255, 160), movable=True
        )
        h.sigPositionChangeFinished.connect(on_release)
        self.widget.addItem(h)
        self.handles.append(h)
        return h


class AdjustPanel(QtWidgets.QWidget):
    """The Adjust mode: start a shared-control reproduction, drag via-points, hold, resume, undo.

    Parameters
    ----------
    bridge : SessionBridge
        The session (its runner logs the inputs and names the participant).
    interval_ms : int
        The QTimer's period.
    steps_per_tick : int, optional
        Control periods per tick (default: real time, ``interval_ms`` / the control period).
    handle_spacing_s : float
        Phase between two draggable handles on the trajectory (s).
    """

    def __init__(
        self,
        bridge: SessionBridge,
        parent: QtWidgets.QWidget | None = None,
        *,
        interval_ms: int = 20,
        steps_per_tick: int | None = None,
        handle_spacing_s: float = 0.5,
    ) -> None:
        super().__init__(parent)
        self.bridge = bridge
        self.condition, default_from, self.sd_mm = shared_control_defaults(bridge.protocol)
        self.handle_spacing_s = float(handle_spacing_s)
        self.run: AdjustRun | None = None
        self._handle_idx: list[int] = []  # the trajectory sample each handle pair stands for
        self.which = QtWidgets.QComboBox()
        self.which.addItems(list(bridge.protocol.modality_ids))
        if default_from in bridge.protocol.modality_ids:
            self.which.setCurrentText(default_from)
        self.start_button = QtWidgets.QPushButton("Start shared control")
        self.start_button.clicked.connect(self.start)
        self.hold_button = QtWidgets.QPushButton("Hold")
        self.hold_button.clicked.connect(self.hold)
        self.resume_button = QtWidgets.QPushButton("Resume")
        self.resume_button.clicked.connect(self.resume)
        self.undo_button = QtWidgets.QPushButton("Undo")
        self.undo_button.clicked.connect(self.undo)
        self.state_label = QtWidgets.QLabel()
        self.message = QtWidgets.QLabel()
        self.message.setWordWrap(True)
        self.top = _View("Top view (x-y): drag a handle ahead of the phase", (0, 1), ("x", "y"), top=True)
        self.side = _View("Side view (x-z, z magnified)", (0, 2), ("x", "z"), top=False)
        self.timer = QtCore.QTimer(self)
        self.timer.setInterval(int(interval_ms))
        self.timer.timeout.connect(self.tick)
        period_s = self._settings().period_s
        self.steps_per_tick = int(steps_per_tick or max(1, round(interval_ms / 1000.0 / period_s)))

        layout = QtWidgets.QVBoxLayout(self)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(QtWidgets.QLabel("adapt the trajectory learned from:"))
        row.addWidget(self.which)
        row.addWidget(self.start_button)
        row.addWidget(self.hold_button)
        row.addWidget(self.resume_button)
        row.addWidget(self.undo_button)
        row.addWidget(self.state_label, 1)
        layout.addLayout(row)
        layout.addWidget(self.message)
        views = QtWidgets.QHBoxLayout()
        views.addWidget(self.top.widget, 1)
        views.addWidget(self.side.widget, 1)
        layout.addLayout(views, 1)
        self._update_buttons()

    # -- setup ------------------------------------------------------------------------------
    def _settings(self) -> Any:
        from study.sim.scene_reproduce import settings_from_protocol

        return settings_from_protocol(self.bridge.protocol)

    def _say(self, text: str, *, error: bool = False) -> None:
        self.message.setText(f"<font color='#b00'>{text}</font>" if error else text)

    def start(self) -> AdjustRun | None:
        """Start a shared-control reproduction of the chosen modality's learned trajectory (None if it cannot)."""
        self.timer.stop()
        runner = self.bridge.runner
        if runner is None:
            self._say(
                "No session: open a participant's session (Start page) to adjust its learned trajectory.", error=True
            )
            return None
        modality = self.which.currentText()
        root, pid = self.bridge.data_root, runner.participant_id
        learned = load_learned(root, pid, modality)
        if learned is None:
            self._say(f"{pid} has no learned trajectory for {modality} yet (run its learning step first).", error=True)
            return None
        proto = self.bridge.protocol
        source = AdjustSource(root, pid, modality, self.condition)
        try:
            control = SharedControl(
                GaussianTrajectory.from_tsv(source.gmr_path),  # the same file; caches what the adaptation needs
                proto.rcm.point_mm,
                np.radians(proto.robot.home_deg),
                robot=LWR4(proto.tool.shaft_length_mm / 1000.0),
                settings=self._settings(),
                sd_mm=self.sd_mm,
            )
        except (ReproductionError, StudyError, ValueError) as exc:
            self._say(f"Cannot start shared control on {modality}: {exc}", error=True)
            return None
        log_input = runner.log_shared_control
        self.run = AdjustRun(control, learned, source, sd_mm=self.sd_mm, log_input=log_input, protocol_name=proto.name)
        contour = proto.contour.sample(300)
        for view in (self.top, self.side):
            view.draw_learned(learned, contour)
        self._make_handles()
        self._say(
            f"Shared control on the trajectory learned from {modality}: drag a handle ahead of the phase to add a "
            f"via-point; every input is logged in {pid}'s session.jsonl."
        )
        self.redraw()
        self.timer.start()
        return self.run

    def _make_handles(self) -> None:
        run = self.run
        assert run is not None
        t = run.learned.t_s
        marks = np.arange(t[0] + self.handle_spacing_s, t[-1], self.handle_spacing_s)
        self._handle_idx = sorted({int(np.argmin(np.abs(t - m))) for m in marks})
        adapted = run.control.adapted_mm
        for view in (self.top, self.side):
            on_release = functools.partial(self._released, view)
            for i in self._handle_idx:
                x, y = view.xy(adapted[i])
                view.add_handle((float(x[0]), float(y[0])), on_release)

    # -- the run ----------------------------------------------------------------------------
    def tick(self) -> None:
        """Advance the run by :attr:`steps_per_tick` control periods and redraw; saves the run when it ends."""
        run = self.run
        if run is None or run.saved is not None:
            self.timer.stop()
            return
        run.advance(self.steps_per_tick)
        if run.done:
            self.timer.stop()
            try:
                path = run.save()
            except StudyError as exc:
                self._say(f"The run could not be saved: {exc}", error=True)
            else:
                self._say(f"Run finished and saved: {path.relative_to(self.bridge.data_root).as_posix()}")
        self.redraw()

    def redraw(self) -> None:
        """Reflect the controller: adapted trajectory, executed tip, phase marker, via-points, handles."""
        run = self.run
        self._update_buttons()
        if run is None:
            return
        c = run.control
        adapted = np.asarray(c.adapted_mm)
        tip = run.tip_mm
        here = np.asarray(c.desired_mm())
        accepted = np.array([v.point_mm for v in c.via_points if v.accepted and v.undone_at_s is None]).reshape(-1, 3)
        refused = np.array([v.point_mm for v in c.via_points if not v.accepted]).reshape(-1, 3)
        ahead = c.phase_s + c.min_lead_s
        for view in (self.top, self.side):
            view.adapted.setData(*view.xy(adapted))
            view.tip.setData(*view.xy(tip)) if len(tip) else view.tip.setData([], [])
            view.marker.setData(*view.xy(here))
            view.vias.setData(*view.xy(accepted)) if len(accepted) else view.vias.setData([], [])
            view.refused.setData(*view.xy(refused)) if len(refused) else view.refused.setData([], [])
            for i, h in zip(self._handle_idx, view.handles):
                live = bool(run.saved is None and run.learned.t_s[i] >= ahead)
                h.setVisible(live)
                if not h.moving:
                    x, y = view.xy(adapted[i])
                    h.setPos(float(x[0]), float(y[0]))
        n_acc = sum(1 for v in c.via_points if v.accepted and v.undone_at_s is None)
        n_ref = sum(1 for v in c.via_points if not v.accepted)
        self.state_label.setText(
            f"phase {c.phase_s:.2f} / {run.learned.t_s[-1]:.2f} s, rate {c.rate:.2f}, run time {c.t_s:.2f} s, "
            f"{n_acc} via-point(s), {n_ref} refused{' | HELD' if c.held else ''}"
        )

    def _update_buttons(self) -> None:
        run = self.run if self.run is not None and self.run.saved is None else None
        live = run is not None
        held = run is not None and bool(run.control.held)
        self.start_button.setEnabled(not live)
        self.hold_button.setEnabled(live and not held)
        self.resume_button.setEnabled(live and held)
        self.undo_button.setEnabled(
            run is not None and any(v.accepted and v.undone_at_s is None for v in run.control.via_points)
        )
        self.which.setEnabled(not live)

    # -- operator inputs --------------------------------------------------------------------
    def _released(self, view: _View, handle: pg.TargetItem) -> None:
        """A handle was dropped: a via-point at its sample's phase through the dropped position."""
        run = self.run
        if run is None or handle not in view.handles:
            return
        i = self._handle_idx[view.handles.index(handle)]
        self.drop_via_point(view, i, (handle.pos().x(), handle.pos().y()))

    def drop_via_point(self, view: _View, index: int, pos: tuple[float, float]) -> ViaPointRecord | None:
        """Add the via-point a drop asks for: sample ``index`` of the trajectory moved to ``pos`` in ``view``.

        The coordinate the view does not show comes from the current adapted trajectory at that sample.
        """
        run = self.run
        if run is None or run.saved is not None:
            return None
        point = np.array(run.control.adapted_mm[index], dtype=float)
        point[view.axes[0]], point[view.axes[1]] = pos
        rec = run.add_via_point(float(run.learned.t_s[index]), point)
        if rec.accepted:
            self._say(
                f"Via-point {rec.seq} at phase {rec.t_s:.2f} s accepted: {np.round(rec.point_mm, 1).tolist()} mm."
            )
        else:
            self._say(f"Via-point at phase {rec.t_s:.2f} s refused: {rec.reason}", error=True)
        self.redraw()
        return rec

    def hold(self) -> None:
        if self.run is not None and self.run.saved is None:
            self.run.hold()
            self._say("Held: the phase rate ramps to 0.")
            self.redraw()

    def resume(self) -> None:
        if self.run is not None and self.run.saved is None:
            self.run.resume()
            self._say("Resumed: the phase rate ramps back to 1.")
            self.redraw()

    def undo(self) -> None:
        if self.run is None or self.run.saved is not None:
            return
        rec = self.run.undo()
        if rec is not None:
            self._say(f"Via-point {rec.seq} undone.")
        elif self.run.undo_refused:
            self._say(f"Undo refused: {self.run.undo_refused}", error=True)
        else:
            self._say("Nothing to undo.")
        self.redraw()

    def stop(self) -> None:
        """Stop the timer (the page is left or closed); the run stays where it is."""
        self.timer.stop()
