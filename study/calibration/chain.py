"""The transform chain of eq. (1): probe tip in the robot base frame.

``tip2base = tracker2base @ stylus2tracker @ tip2stylus`` (the paper's
``^B_P T = ^B_N T * ^N_S T * ^S_P T``), used by the recorder and by the live AR loop alike.
"""

from __future__ import annotations

import numpy as np

from study.geometry import make_transform

__all__ = ["tip2base", "tip_in_base", "tip_transform"]


def tip_transform(tip_in_stylus_mm: np.ndarray) -> np.ndarray:
    """``tip2stylus`` (4, 4): the pivot-calibrated tip offset as a pure translation (eq. 1, ^S_P T)."""
    t = np.asarray(tip_in_stylus_mm, dtype=float)
    if t.shape != (3,):
        raise ValueError(f"tip_in_stylus_mm: expected shape (3,), got shape {t.shape}")
    return make_transform(t=t)


def tip_in_base(tracker2base: np.ndarray, stylus2tracker: np.ndarray, tip_in_stylus_mm: np.ndarray) -> np.ndarray:
    """Probe-tip position(s) in {B}, mm (eq. 1).

    Parameters
    ----------
    tracker2base : ndarray, shape (4, 4)
        ^B_N T from the eye-to-hand calibration (identity to stay in the tracker frame).
    stylus2tracker : ndarray, shape (4, 4) or (n, 4, 4)
        ^N_S T, the probe marker pose(s) the tracker reports.
    tip_in_stylus_mm : ndarray, shape (3,)
        The tip offset from pivot calibration.

    Returns
    -------
    ndarray, shape (3,) or (n, 3)
    """
    stylus2tracker = np.asarray(stylus2tracker, dtype=float)
    tip = np.append(np.asarray(tip_in_stylus_mm, dtype=float), 1.0)
    p_tracker = stylus2tracker @ tip
    return (np.asarray(tracker2base, dtype=float) @ p_tracker[..., :, None])[..., :3, 0]


def tip2base(tracker2base: np.ndarray, stylus2tracker: np.ndarray, tip_in_stylus_mm: np.ndarray) -> np.ndarray:
    """The whole chain of eq. (1) as transforms: ``tracker2base @ stylus2tracker @ tip2stylus``.

    Parameters
    ----------
    tracker2base : ndarray, shape (4, 4)
    stylus2tracker : ndarray, shape (4, 4) or (n, 4, 4)
    tip_in_stylus_mm : ndarray, shape (3,)

    Returns
    -------
    ndarray, shape (4, 4) or (n, 4, 4)
        ^B_P T: the tip frame (marker orientation, tip position) in {B}, mm; its translation equals
        :func:`tip_in_base`.
    """
    B_N = np.asarray(tracker2base, dtype=float)
    N_S = np.asarray(stylus2tracker, dtype=float)
    return B_N @ N_S @ tip_transform(tip_in_stylus_mm)
