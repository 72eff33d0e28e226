"""The desktop hologram: an OpenIGTLink receiver drawing what the headset shows, in a 3D view.

:class:`HologramWidget` is a view over :class:`study.ar.receiver.HologramScene` (the model): a
:class:`~study.ar.receiver.HologramClient` polled by a timer fills the scene, and the widget redraws
the robot's links, the instrument, the probe and its tip, the RCM port and, once a model is learned,
the GMR mean with its +-2 sigma tube, coloured by the stream's verdict (green feasible, red
infeasible, grey no probe).  Everything is drawn in the headset frame {H} in millimetres; the base
plane of the robot is drawn as a grid.  The console embeds the widget as a panel; ``study hologram``
opens it in its own window (:func:`main`).

pyqtgraph's ``GLViewWidget`` needs OpenGL (and the PyOpenGL package): on a headless machine run it
under Xvfb.  Under Qt's ``offscreen`` platform the widget still builds and updates, but draws nothing.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

try:
    import pyqtgraph.opengl as gl
except ImportError as exc:  # pyqtgraph's 3D items need PyOpenGL
    raise ImportError(
        f"the desktop hologram needs pyqtgraph's OpenGL view, which needs the PyOpenGL package ({exc}); "
        "install it with `pip install PyOpenGL`"
    ) from exc

from study.ar.receiver import HologramClient, HologramScene, gmr_tube_mesh
from study.geometry import transform_points

__all__ = ["HologramWidget", "HologramWindow", "main"]

log = logging.getLogger(__name__)

COLOURS = {
    "feasible": (0.20, 0.85, 0.30, 1.0),
    "infeasible": (0.95, 0.20, 0.15, 1.0),
    "missing": (0.60, 0.60, 0.60, 1.0),
}
INSTRUMENT_COLOUR = (0.85, 0.85, 0.95, 1.0)
PROBE_COLOUR = (0.30, 0.60, 1.00, 1.0)
RCM_COLOUR = (1.00, 0.85, 0.10, 1.0)
GMR_COLOUR = (0.95, 0.45, 0.95, 1.0)
TUBE_COLOUR = (0.95, 0.45, 0.95, 0.35)


def _verdict_colour(status: str) -> tuple[float, float, float, float]:
    if status == "feasible":
        return COLOURS["feasible"]
    if status in ("probe_missing", "no_stream"):
        return COLOURS["missing"]
    return COLOURS["infeasible"]


class HologramWidget(QtWidgets.QWidget):
    """3D view of the headset stream.

    Parameters
    ----------
    scene : HologramScene, optional
        The model; a new one if omitted.
    poll_hz : float
        How often the client is polled and the view redrawn.
    upright : bool
        Turn the view so that the robot base's z axis is up on screen (the scene is still the one
        received in {H}, only the camera is turned); False shows {H}'s own axes.
    """

    def __init__(
        self,
        scene: HologramScene | None = None,
        parent: QtWidgets.QWidget | None = None,
        *,
        poll_hz: float = 30.0,
        upright: bool = True,
    ) -> None:
        super().__init__(parent)
        self.scene = scene if scene is not None else HologramScene()
        self.upright = upright
        self.client: HologramClient | None = None
        self._gmr_base_mm: tuple[np.ndarray, np.ndarray | None] | None = None
        self._gmr_drawn_for: np.ndarray | None = None
        self._camera_set = False

        self.view = gl.GLViewWidget()
        self.view.setBackgroundColor((18, 20, 26))
        self.view.opts["distance"] = 1600.0
        self.status_label = QtWidgets.QLabel("no stream")
        self.status_label.setAlignment(QtCore.Qt.AlignmentFlag.AlignLeft | QtCore.Qt.AlignmentFlag.AlignVCenter)
        self.status_label.setWordWrap(True)  # the whole ArState line (status, frame, residuals) on a narrow panel
        self.status_label.setStyleSheet("QLabel { padding: 4px; font-weight: bold; }")
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addWidget(self.view, 1)
        layout.addWidget(self.status_label)

        self.grid = gl.GLGridItem()
        self.grid.setSize(1200, 1200)
        self.grid.setSpacing(100, 100)
        self.grid.setColor((90, 90, 100, 120))
        self.view.addItem(self.grid)
        self.links = gl.GLLinePlotItem(
            pos=np.zeros((2, 3)), width=9.0, color=COLOURS["missing"], antialias=True, mode="line_strip"
        )
        self.joints = gl.GLScatterPlotItem(pos=np.zeros((1, 3)), size=22.0, color=(0.9, 0.9, 0.9, 1.0), pxMode=True)
        self.instrument = gl.GLLinePlotItem(pos=np.zeros((2, 3)), width=4.0, color=INSTRUMENT_COLOUR, antialias=True)
        self.probe = gl.GLLinePlotItem(pos=np.zeros((2, 3)), width=4.0, color=PROBE_COLOUR, antialias=True)
        self.probe_tip = gl.GLScatterPlotItem(pos=np.zeros((1, 3)), size=14.0, color=PROBE_COLOUR, pxMode=True)
        self.rcm = gl.GLScatterPlotItem(pos=np.zeros((1, 3)), size=20.0, color=RCM_COLOUR, pxMode=True)
        self.gmr_mean = gl.GLLinePlotItem(pos=np.zeros((2, 3)), width=3.0, color=GMR_COLOUR, antialias=True)
        self.gmr_tube = gl.GLMeshItem(
            smooth=False, color=TUBE_COLOUR, shader=None, glOptions="translucent", drawEdges=False
        )
        for item in (
            self.links,
            self.joints,
            self.instrument,
            self.probe,
            self.probe_tip,
            self.rcm,
            self.gmr_mean,
            self.gmr_tube,
        ):
            item.setVisible(False)
            self.view.addItem(item)

        self._timer = QtCore.QTimer(self)
        self._timer.setInterval(max(1, int(1000.0 / poll_hz)))
        self._timer.timeout.connect(self._poll)

    # -- stream ----------------------------------------------------------------------------------
    def connect_to(self, host: str, port: int) -> None:
        """Start receiving from ``host:port`` (an ``ar-stream`` server)."""
        self.disconnect_stream()
        self.client = HologramClient(host, port, self.scene).start()
        self._timer.start()

    def disconnect_stream(self) -> None:
        self._timer.stop()
        if self.client is not None:
            self.client.stop()
            self.client = None

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:  # noqa: N802 (Qt's name)
        self.disconnect_stream()
        super().closeEvent(event)

    def _poll(self) -> None:
        if self.client is not None and self.client.poll():
            self.refresh()

    # -- model -> view ---------------------------------------------------------------------------
    def set_gmr(self, mean_mm: np.ndarray, cov_mm2: np.ndarray | None = None) -> None:
        """Show a learned trajectory: mean (n, 3) and conditional covariances (n, 3, 3) in {B}, mm."""
        mean = np.asarray(mean_mm, dtype=float)
        if mean.ndim != 2 or mean.shape[1] != 3 or len(mean) < 2:
            raise ValueError(f"GMR mean: expected shape (n, 3) in mm with n >= 2, got {mean.shape}")
        cov = None if cov_mm2 is None else np.asarray(cov_mm2, dtype=float)
        self._gmr_base_mm = (mean, cov)
        self._gmr_drawn_for = None
        self.refresh()

    def load_gmr(self, path: str | Path) -> None:
        """Read ``gmr.tsv`` (``docs/data-format.md``, :func:`study.learning.store.read_trajectory_tsv`) and show it."""
        from study.learning.store import read_trajectory_tsv

        _, mean, cov = read_trajectory_tsv(path)
        self.set_gmr(mean, cov)

    def _display(self) -> np.ndarray:
        """{H} -> display: a rotation that puts the robot base upright (identity if not ``upright``)."""
        base = self.scene.base2headset_mm()
        D = np.eye(4)
        if self.upright and base is not None:
            D[:3, :3] = base[:3, :3].T
        return D

    def refresh(self) -> None:
        """Redraw from the scene."""
        s = self.scene
        D = self._display()

        def shown(points: np.ndarray) -> np.ndarray:
            return transform_points(D, points)

        colour = _verdict_colour(s.status)
        poly = s.robot_polyline_mm()
        if poly is not None:
            self.links.setData(pos=shown(poly), color=colour)
            self.joints.setData(pos=shown(poly[1:-1]))
            self.instrument.setData(pos=shown(s.instrument_mm()))
            base = D @ s.base2headset_mm()
            tr = QtGui.QMatrix4x4(*base.astype(np.float32).ravel().tolist())
            self.grid.setTransform(tr)
            for item in (self.links, self.joints, self.instrument, self.grid):
                item.setVisible(True)
        probe = s.probe_mm()
        self.probe.setVisible(probe is not None)
        self.probe_tip.setVisible(probe is not None)
        if probe is not None:
            self.probe.setData(pos=shown(probe))
            self.probe_tip.setData(pos=shown(probe[:1]), color=colour)
        rcm = s.rcm_mm()
        if rcm is not None:
            self.rcm.setData(pos=shown(rcm[None, :]))
            self.rcm.setVisible(True)
            if not self._camera_set and poly is not None:  # look at the middle of robot and port
                c = 0.5 * (shown(rcm) + shown(poly[0]))
                self.view.opts["center"] = QtGui.QVector3D(float(c[0]), float(c[1]), float(c[2]))
                self._camera_set = True
        self._draw_gmr(D)
        text = s.state_text or s.status
        self.status_label.setText(text)
        r, g, b, _ = colour
        self.status_label.setStyleSheet(
            f"QLabel {{ padding: 4px; font-weight: bold; color: black; "
            f"background: rgb({int(r * 255)}, {int(g * 255)}, {int(b * 255)}); }}"
        )
        self.view.update()

    def _draw_gmr(self, D: np.ndarray) -> None:
        base = self.scene.base2headset_mm()
        if self._gmr_base_mm is None or base is None:
            return
        base2display = D @ base
        if self._gmr_drawn_for is not None and np.allclose(self._gmr_drawn_for, base2display):
            return
        mean, cov = self._gmr_base_mm
        mean_d = transform_points(base2display, mean)
        self.gmr_mean.setData(pos=mean_d)
        self.gmr_mean.setVisible(True)
        if cov is not None:
            R = base2display[:3, :3]
            verts, faces = gmr_tube_mesh(mean_d, R @ cov @ R.T, k_sigma=2.0)
            self.gmr_tube.setMeshData(vertexes=verts, faces=faces, color=TUBE_COLOUR)
            self.gmr_tube.setVisible(True)
        self._gmr_drawn_for = base2display.copy()

    def set_camera(
        self, *, distance_mm: float | None = None, elevation_deg: float | None = None, azimuth_deg: float | None = None
    ) -> None:
        self.view.setCameraPosition(distance=distance_mm, elevation=elevation_deg, azimuth=azimuth_deg)

    def save_screenshot(self, path: str | Path) -> Path:
        """Render the view (the OpenGL framebuffer plus the status line) to a PNG."""
        path = Path(path)
        self.refresh()
        QtWidgets.QApplication.processEvents()
        image = self.grab().toImage()
        if not image.save(str(path)):
            raise OSError(f"{path}: could not write the screenshot")
        return path


class HologramWindow(QtWidgets.QMainWindow):
    """A stand-alone window around :class:`HologramWidget`."""

    def __init__(self, host: str, port: int, *, probe_length_mm: float = 150.0) -> None:
        super().__init__()
        self.setWindowTitle(f"Hologram - OpenIGTLink {host}:{port}")
        self.widget = HologramWidget(HologramScene(probe_length_mm))
        self.setCentralWidget(self.widget)
        self.resize(960, 720)
        self.widget.connect_to(host, port)


def main(
    host: str, port: int, *, gmr: str | Path | None = None, screenshot: str | Path | None = None, after_s: float = 3.0
) -> int:
    """Run the stand-alone hologram (``study hologram``).

    With ``screenshot``, save a PNG after ``after_s`` seconds and quit (checks without a person).
    """
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    win = HologramWindow(host, port)
    if gmr is not None:
        win.widget.load_gmr(gmr)
    win.show()
    if screenshot is not None:

        def shoot() -> None:
            win.widget.save_screenshot(screenshot)
            win.close()
            app.quit()

        QtCore.QTimer.singleShot(int(after_s * 1000), shoot)
    return int(app.exec())
