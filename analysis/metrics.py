"""Performance metrics of demonstrations and reproductions (paper Sec. III-B3, eqs. (16)-(17)).

Pure numpy/scipy, no I/O; e_rcm is :func:`study.robot.rcm.rcm_distance`.  Positions in millimetres,
times in seconds.

Invalid samples
---------------
A sample is invalid when the tracker lost the tool (occlusion, out of volume): its ``valid`` flag
is 0 or its position is NaN (``docs/data-format.md``).  Such samples are never interpolated and a
gap is never bridged.  The rules:

* **T_tot** is the time the demonstration took, ``t_last - t_first`` over every sample with a finite
  time stamp, valid or not: the clock keeps running while the markers are hidden, and a modality
  with occlusions (M2, optical tracking) must not look faster for them;
* **L_tra** (eq. (16)) counts a segment ``X_{t-1} -> X_t`` only when **both** of its samples are
  valid, so a gap adds no length;
* **T_valid** sums the durations of the same valid segments (the time the tool was seen);
* ``V_avg = L_tra / T_tot`` (the paper's average velocity) and ``V_valid = L_tra / T_valid`` (the
  speed while the tool was seen);
* **L_tra_filtered** (:func:`filtered_length`) measures each run of consecutive valid samples on
  its own, after resampling and a low-pass filter, and sums the runs' lengths;
* nothing is hidden: :func:`demo_metrics` returns the fraction of invalid samples, the number of
  gaps and the time they span (``gap_s = T_tot - T_valid``), and the report lists them per
  demonstration.

Without invalid samples ``T_valid == T_tot`` and ``V_valid == V_avg``.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.signal import butter, sosfilt, sosfilt_zi

from study.robot.rcm import rcm_distance

try:  # the kernel of sosfilt, a private module of scipy: see _sosfilt_rows
    _sosfilt: Any = importlib.import_module("scipy.signal._sosfilt")._sosfilt
except (ImportError, AttributeError):  # pragma: no cover - depends on the scipy release
    _sosfilt = None

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "DemoMetrics",
    "ErrorSummary",
    "FILTER_CUTOFF_HZ",
    "FILTER_ORDER",
    "FILTER_RATE_HZ",
    "SharedRunMetrics",
    "average_velocity",
    "demo_metrics",
    "error_summary",
    "filtered_length",
    "held_time",
    "hold_intervals",
    "rate_noise_table",
    "rcm_error",
    "sample_durations",
    "shared_run_metrics",
    "total_time",
    "tracking_error",
    "trajectory_length",
    "valid_segments",
    "valid_time",
    "via_point_windows",
]


def _points(points_mm: np.ndarray, name: str = "points_mm") -> np.ndarray:
    p = np.asarray(points_mm, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected an array of shape (n, 3) in mm, got shape {p.shape}")
    return p


def _times(t_s: np.ndarray, n: int | None = None) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"t_s: expected an array of shape (n,) in s, got shape {t.shape}")
    if n is not None and len(t) != n:
        raise ValueError(f"t_s has {len(t)} samples but points_mm has {n}; they must match row for row")
    finite = t[np.isfinite(t)]
    if np.any(np.diff(finite) < 0):
        i = int(np.argmax(np.diff(finite) < 0))
        raise ValueError(
            f"t_s must not decrease (sample {i + 1}: {finite[i]} s then {finite[i + 1]} s); sort the samples by time"
        )
    return t


def _valid_mask(n: int, valid: np.ndarray | None, *arrays: np.ndarray) -> np.ndarray:
    ok = np.ones(n, dtype=bool)
    if valid is not None:
        v = np.asarray(valid)
        if v.shape != (n,):
            raise ValueError(f"valid: expected a mask of shape ({n},), got shape {v.shape}")
        ok &= v.astype(bool)
    for a in arrays:
        ok &= np.all(np.isfinite(a.reshape(n, -1)), axis=1)
    return ok


def valid_segments(n: int, valid: np.ndarray | None = None, *arrays: np.ndarray) -> np.ndarray:
    """Which of the ``n - 1`` segments between consecutive samples count (both ends valid).

    Parameters
    ----------
    n : int
        Number of samples.
    valid : array-like of bool, shape (n,), optional
        The ``valid`` flags; samples whose arrays hold NaN are invalid as well.
    *arrays : ndarray, first dimension n
        Arrays whose non-finite rows make a sample invalid (positions, times).

    Returns
    -------
    ndarray of bool, shape (max(n - 1, 0),)
    """
    ok = _valid_mask(n, valid, *arrays)
    both: np.ndarray = ok[1:] & ok[:-1]
    return both


def trajectory_length(points_mm: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Trajectory length L_tra = sum_t ||X_t - X_{t-1}||, eq. (16).

    Parameters
    ----------
    points_mm : array-like, shape (n, 3)
        Tool-tip positions in mm (NaN rows are invalid samples).
    valid : array-like of bool, shape (n,), optional
        Validity flags; a segment counts only if both of its samples are valid (see module notes).

    Returns
    -------
    float
        Length in mm.

    Raises
    ------
    ValueError
        If the shape is wrong or fewer than two samples are valid.
    """
    p = _points(points_mm)
    ok = _valid_mask(len(p), valid, p)
    _need_two_valid("trajectory_length", ok)
    return _segments_length(p, ok[1:] & ok[:-1])


def _need_two_valid(who: str, ok: np.ndarray) -> None:
    if ok.sum() < 2:
        raise ValueError(f"{who}: needs at least 2 valid samples, got {int(ok.sum())} of {len(ok)}")


def _segments_length(p: np.ndarray, seg_ok: np.ndarray) -> float:
    """Eq. (16) over the segments ``seg_ok`` selects."""
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return float(np.sum(d[seg_ok]))


def total_time(t_s: np.ndarray) -> float:
    """Time cost T_tot of a demonstration: ``t_last - t_first`` (s), Sec. III-B3.

    Every sample with a finite time stamp counts, valid or not: the clock keeps running while the
    tracker cannot see the tool, so an occlusion is part of the time the demonstration took.

    Parameters
    ----------
    t_s : array-like, shape (n,)
        Sample times in s, non-decreasing (NaN stamps are ignored).

    Returns
    -------
    float
        Duration in s.

    Raises
    ------
    ValueError
        If the times decrease or fewer than two are finite.
    """
    return _span(_times(t_s))


def _span(t: np.ndarray) -> float:
    finite = t[np.isfinite(t)]
    if len(finite) < 2:
        raise ValueError(f"total_time: needs at least 2 finite time stamps, got {len(finite)} of {len(t)}")
    return float(finite[-1] - finite[0])


def valid_time(t_s: np.ndarray, valid: np.ndarray | None = None, points_mm: np.ndarray | None = None) -> float:
    """Time T_valid during which the tool was seen (s): the summed durations of the valid segments.

    A segment counts when both of its samples are valid, the rule of :func:`trajectory_length`, so
    ``trajectory_length / valid_time`` is the speed while the tool was seen.

    Parameters
    ----------
    t_s : array-like, shape (n,)
        Sample times in s, non-decreasing.
    valid : array-like of bool, shape (n,), optional
    points_mm : array-like, shape (n, 3), optional
        If given, samples with NaN positions are invalid too.

    Returns
    -------
    float
        ``t[-1] - t[0]`` when every sample is valid; otherwise less, by the time spanned by the gaps
        and the segments that touch them.

    Raises
    ------
    ValueError
        If the times decrease, the shapes disagree, or fewer than two samples are valid.
    """
    t = _times(t_s)
    arrays = [t]
    if points_mm is not None:
        arrays.append(_points(points_mm))
        _times(t, len(arrays[1]))  # the row counts must match
    ok = _valid_mask(len(t), valid, *arrays)
    _need_two_valid("valid_time", ok)
    return float(np.sum(np.diff(t)[ok[1:] & ok[:-1]]))


def average_velocity(points_mm: np.ndarray, t_s: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Average velocity V_avg = L_tra / T_tot (mm/s), Sec. III-B3.

    Parameters
    ----------
    points_mm : array-like, shape (n, 3)
    t_s : array-like, shape (n,)
    valid : array-like of bool, shape (n,), optional

    Raises
    ------
    ValueError
        If T_tot is zero (all samples at one instant) or fewer than two samples are valid.
    """
    p = _points(points_mm)
    t = _times(t_s, len(p))
    length = trajectory_length(p, _valid_mask(len(p), valid, t))
    duration = total_time(t)
    if duration <= 0:
        raise ValueError("average_velocity: T_tot is 0 s (every sample has the same time stamp)")
    return length / duration


#: Common rate (Hz) every run of valid samples is resampled to before filtering: above the rate of
#: every tracker of the study (Vicra 20 Hz, headset 60 Hz), so those are interpolated and never
#: decimated, and 40 times the cut-off, so the digital filter behaves like its analogue prototype.
#: The 1 kHz FRI stream is decimated, which folds only its micrometre encoder noise.
FILTER_RATE_HZ = 100.0
#: Cut-off (Hz) of each pass of the low-pass filter.  Run forwards and backwards the response is
#: ``1 / (1 + (f / fc)**4)``: -3 dB at 0.802 fc = 2.0 Hz (Winter's correction factor for a
#: dual-pass filter), the upper edge of the motion of interest (hand tracing with deviations and
#: corrections below about 2 Hz); -40 dB at 8 Hz, the lower edge of physiological tremor (8-12 Hz);
#: below the Nyquist frequency of the slowest device (Vicra 20 Hz -> 10 Hz).  Fixed, not chosen per
#: recording: ``docs/analysis.md`` says why Winter's residual analysis does not pick it here.
FILTER_CUTOFF_HZ = 2.5
#: Order of the Butterworth filter of one pass; run forwards and backwards (zero phase) it is the
#: "fourth-order zero-lag Butterworth" of biomechanics (D. A. Winter, *Biomechanics and Motor
#: Control of Human Movement*, 4th ed., Wiley 2009, ch. 3).
FILTER_ORDER = 2


def _valid_runs(ok: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` index ranges of the runs of consecutive True in ``ok``."""
    edges = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    return [(int(a), int(b)) for a, b in zip(starts, stops)]


def _piece_length(t: np.ndarray, p: np.ndarray, rate_hz: float, cutoff_hz: float, order: int) -> float:
    """Filtered length of one run of valid samples (see :func:`filtered_length`)."""
    if len(p) < 2:
        return 0.0
    span = float(t[-1] - t[0])
    if span * cutoff_hz < 1.0:
        # shorter than one period of the cut-off: no low-pass can tell motion from noise inside it;
        # the motion is taken as straight (least-squares line in time) and its chord is the length
        tc = t - t.mean()
        denom = float(np.sum(tc**2))
        if denom == 0.0:
            return 0.0
        slope = (tc @ (p - p.mean(axis=0))) / denom
        return float(np.linalg.norm(slope) * span)
    n = int(round(span * rate_hz)) + 1
    grid = np.linspace(t[0], t[-1], n)
    q = np.stack([np.interp(grid, t, p[:, k]) for k in range(3)])
    # odd padding (point reflection about the end sample, sosfiltfilt's default) continues the
    # position and velocity across the ends, so the filter sees no artificial stop; one cut-off
    # period of padding lets the start-up transient decay outside the data
    pad = min(n - 1, int(np.ceil(rate_hz / cutoff_hz)))
    q = _filtfilt_odd(*_lowpass(order, cutoff_hz, (n - 1) / span), q, pad)
    return float(np.sum(np.linalg.norm(np.diff(q.T, axis=0), axis=1)))


@lru_cache(maxsize=4096)
def _lowpass(order: int, cutoff_hz: float, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """The Butterworth low-pass of :func:`_piece_length` at ``fs`` and its steady-state ``zi``.

    Cached: designing the filter costs more than filtering a short piece, and the pieces of one
    device's recordings share a handful of rates.  The arrays are shared, never written to.
    """
    sos = butter(order, cutoff_hz, btype="low", fs=fs, output="sos")
    return sos, sosfilt_zi(sos)


def _filtfilt_odd(sos: np.ndarray, zi: np.ndarray, x: np.ndarray, pad: int) -> np.ndarray:
    """``sosfiltfilt(sos, x, axis=-1, padtype="odd", padlen=pad)`` with the filter's ``zi`` given.

    The same steps as scipy's (odd extension, a forward pass started in the steady state of the
    first sample, a backward pass started in that of the last), so the result is the same to the
    bit; only designing ``zi`` anew on every call is left out.
    """
    if pad > 0:
        left = 2 * x[:, :1] - x[:, pad:0:-1]
        right = 2 * x[:, -1:] - x[:, -2 : -(pad + 2) : -1]
        x = np.concatenate((left, x, right), axis=1)
    y = _sosfilt_rows(sos, zi, np.array(x, dtype=float, order="C"))
    y = _sosfilt_rows(sos, zi, y[:, ::-1].copy())[:, ::-1]
    return y[:, pad:-pad] if pad > 0 else y


def _sosfilt_rows(sos: np.ndarray, zi: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``sosfilt(sos, x, axis=-1, zi=zi * x[:, :1])[0]`` computed in place in ``x`` (C-ordered float rows).

    scipy's compiled kernel, called as ``sosfilt`` calls it once its arguments are checked and laid
    out: that checking and copying cost three times the filtering of a short run, and every demo
    has a few runs of three coordinates; the arguments here are already in the kernel's layout.
    """
    state = np.ascontiguousarray(zi[None, :, :] * x[:, :1, None])  # (rows, sections, 2)
    if _sosfilt is None:  # a scipy without the private kernel: the public call, the same result
        x[:] = sosfilt(sos, x, axis=-1, zi=state.transpose(1, 0, 2))[0]
        return x
    _sosfilt(sos, x, state)
    return x


def filtered_length(
    t_s: np.ndarray,
    points_mm: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    rate_hz: float = FILTER_RATE_HZ,
    cutoff_hz: float = FILTER_CUTOFF_HZ,
    order: int = FILTER_ORDER,
) -> float:
    """Trajectory length of the low-passed motion (mm): L_tra that does not grow with rate and noise.

    Eq. (16) on raw samples adds every sample's noise and tremor to the length, more at a higher
    rate.  Here the recording is cut at every invalid sample into runs of consecutive valid samples
    (a gap is never bridged); each run is resampled to ``rate_hz`` (linear interpolation in time,
    the grid spanning the run's first to last time stamp), low-pass filtered with a Butterworth of
    ``order`` run forwards and backwards (``scipy.signal.sosfiltfilt``, zero phase, odd padding of
    one cut-off period), and measured with eq. (16); the runs' lengths are summed.

    Short runs are handled explicitly: a run of one sample has length 0; a run shorter than one
    period of the cut-off (``1 / cutoff_hz`` s, 0.4 s by default) is taken as straight, and its
    length is the chord of a least-squares line through its samples in time (for two samples, the
    distance between them).

    Parameters
    ----------
    t_s : array-like, shape (n,)
        Sample times in s, non-decreasing.
    points_mm : array-like, shape (n, 3)
        Tool-tip positions in mm (NaN rows are invalid samples).
    valid : array-like of bool, shape (n,), optional
        Validity flags (samples with a NaN time or position are invalid too).
    rate_hz : float
        Common rate of the resampled runs, :data:`FILTER_RATE_HZ` by default.
    cutoff_hz : float
        Cut-off of the low-pass filter, :data:`FILTER_CUTOFF_HZ`; below ``rate_hz / 2``.
    order : int
        Butterworth order of one pass, :data:`FILTER_ORDER`.

    Returns
    -------
    float
        Length in mm.

    Raises
    ------
    ValueError
        If the shapes are wrong, the times decrease, fewer than two samples are valid, or the
        filter parameters are out of range.
    """
    p = _points(points_mm)
    t = _times(t_s, len(p))
    if not (np.isfinite(rate_hz) and np.isfinite(cutoff_hz) and 0 < cutoff_hz < rate_hz / 2):
        raise ValueError(
            f"filtered_length: needs 0 < cutoff_hz < rate_hz / 2, got cutoff_hz={cutoff_hz!r}, rate_hz={rate_hz!r}"
        )
    if int(order) != order or order < 1:
        raise ValueError(f"filtered_length: order must be a positive integer, got {order!r}")
    ok = _valid_mask(len(p), valid, p, t)
    _need_two_valid("filtered_length", ok)
    return _runs_length(t, p, ok, rate_hz, cutoff_hz, int(order))


def _runs_length(t: np.ndarray, p: np.ndarray, ok: np.ndarray, rate_hz: float, cutoff_hz: float, order: int) -> float:
    """The sum of :func:`_piece_length` over the runs of valid samples ``ok`` marks."""
    return float(sum(_piece_length(t[a:b], p[a:b], rate_hz, cutoff_hz, order) for a, b in _valid_runs(ok)))


def tracking_error(desired_mm: np.ndarray, actual_mm: np.ndarray) -> np.ndarray:
    """Trajectory tracking error e_tra = ||X_d - X_r||, eq. (17) left.

    Parameters
    ----------
    desired_mm : array-like, shape (n, 3)
        Desired tool-tip positions X_d (mm).
    actual_mm : array-like, shape (n, 3)
        Executed tool-tip positions X_r (mm).

    Returns
    -------
    ndarray, shape (n,)
        Errors in mm.
    """
    d = _points(desired_mm, "desired_mm")
    a = _points(actual_mm, "actual_mm")
    if d.shape != a.shape:
        raise ValueError(f"desired_mm {d.shape} and actual_mm {a.shape} must have the same shape")
    e: np.ndarray = np.linalg.norm(d - a, axis=1)
    return e


def rcm_error(rcm_mm: np.ndarray, tip_mm: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """RCM constraint error e_rcm = ||u1 x u2|| / ||u2||, eq. (17) right.

    The distance of the RCM point from the line of the tool shaft: ``u1`` is the vector from the RCM
    point P_rcm to the tool tip X_r, ``u2`` the direction of the tool shaft.

    Parameters
    ----------
    rcm_mm : array-like, shape (3,)
        P_rcm in mm.
    tip_mm : array-like, shape (n, 3)
        Tool-tip positions X_r in mm.
    axis : array-like, shape (n, 3) or (3,)
        Shaft directions (any non-zero length; the sign does not matter).

    Returns
    -------
    ndarray, shape (n,)
        Distances in mm (NaN where a row has NaN).

    Notes
    -----
    Checks the shapes for the analysis and evaluates :func:`study.robot.rcm.rcm_distance`, the
    one implementation of eq. (17).
    """
    rcm = np.asarray(rcm_mm, dtype=float)
    if rcm.shape != (3,):
        raise ValueError(f"rcm_mm: expected shape (3,) in mm, got shape {rcm.shape}")
    tip = _points(tip_mm, "tip_mm")
    u2 = np.broadcast_to(np.asarray(axis, dtype=float), tip.shape) if np.ndim(axis) == 1 else _points(axis, "axis")
    if u2.shape != tip.shape:
        raise ValueError(f"axis {u2.shape} must have the shape of tip_mm {tip.shape} (or be one (3,) vector)")
    norm = np.linalg.norm(u2, axis=1)
    if np.any(norm[np.isfinite(norm)] < 1e-12):
        i = int(np.argmax(norm < 1e-12))
        raise ValueError(f"axis: row {i} is a zero vector; the shaft direction must be non-zero")
    out = np.full(len(tip), np.nan)
    rows = np.isfinite(norm)  # rcm_distance rejects a non-finite axis; such rows stay NaN here
    if rows.any():
        out[rows] = rcm_distance(rcm, tip[rows], u2[rows])
    return out


@dataclass(frozen=True)
class DemoMetrics:
    """The demonstration metrics of one recording (Sec. III-B3), with the rules of this module.

    Attributes
    ----------
    L_tra_mm : float
        Eq. (16) on the recorded samples, valid segments only.
    L_tra_filtered_mm : float
        :func:`filtered_length`: the length of the low-passed motion, independent of rate and noise.
    T_tot_s : float
        ``t_last - t_first``, the time the demonstration took, occlusions included.
    T_valid_s : float
        The summed durations of the valid segments (the time the tool was seen).
    V_avg_mm_s : float
        ``L_tra / T_tot``, the paper's average velocity.
    V_valid_mm_s : float
        ``L_tra / T_valid``, the speed while the tool was seen.
    n_samples, n_invalid : int
    invalid_fraction : float
        ``n_invalid / n_samples``.
    n_gaps : int
        Runs of consecutive invalid samples between valid ones (leading/trailing runs included).
    gap_s : float
        ``T_tot - T_valid``: time inside a gap or on a segment that touches one.
    """

    L_tra_mm: float
    L_tra_filtered_mm: float
    T_tot_s: float
    T_valid_s: float
    V_avg_mm_s: float
    V_valid_mm_s: float
    n_samples: int
    n_invalid: int
    invalid_fraction: float
    n_gaps: int
    gap_s: float


def demo_metrics(t_s: np.ndarray, points_mm: np.ndarray, valid: np.ndarray | None = None) -> DemoMetrics:
    """All demonstration metrics of one recording.

    Parameters
    ----------
    t_s : array-like, shape (n,)
    points_mm : array-like, shape (n, 3)
    valid : array-like of bool, shape (n,), optional

    Raises
    ------
    ValueError
        Fewer than two valid samples, no two consecutive valid samples (no segment to measure),
        zero duration, a length or duration that is not finite (overflow from an absurd
        coordinate), or malformed arrays.
    """
    p = _points(points_mm)
    t = _times(t_s, len(p))
    # the arrays are checked once here; the steps below are those of trajectory_length, total_time,
    # valid_time and filtered_length on them, with the same messages
    ok = _valid_mask(len(p), valid, p, t)
    _need_two_valid("trajectory_length", ok)
    seg_ok = ok[1:] & ok[:-1]
    length = _segments_length(p, seg_ok)
    if not seg_ok.any():
        raise ValueError(f"no two consecutive valid samples ({int(ok.sum())} valid of {len(p)}): no segment to measure")
    duration = _span(t)
    dt = np.diff(t)
    seen = float(np.sum(dt[seg_ok]))
    if not (np.isfinite(length) and np.isfinite(duration)):
        raise ValueError(
            f"L_tra = {length!r} mm, T_tot = {duration!r} s: not finite (a coordinate or time stamp out of range)"
        )
    if duration <= 0 or seen <= 0:
        raise ValueError("T_tot is 0 s (every valid sample has the same time stamp)")
    filtered = _runs_length(t, p, ok, FILTER_RATE_HZ, FILTER_CUTOFF_HZ, FILTER_ORDER)
    gap_s = float(np.nansum(dt[~seg_ok])) if len(dt) else 0.0
    bad = ~ok
    n_gaps = int(np.sum(bad[1:] & ~bad[:-1]) + (1 if len(bad) and bad[0] else 0))
    n_invalid = int(bad.sum())
    return DemoMetrics(
        L_tra_mm=length,
        L_tra_filtered_mm=filtered,
        T_tot_s=duration,
        T_valid_s=seen,
        V_avg_mm_s=length / duration,
        V_valid_mm_s=length / seen,
        n_samples=len(p),
        n_invalid=n_invalid,
        invalid_fraction=n_invalid / len(p),
        n_gaps=n_gaps,
        gap_s=gap_s,
    )


#: The motion of :func:`rate_noise_table`: a helix of radius 20 mm and 2 mm pitch per radian traced
#: at 10 mm/s (the participant model's M2 speed, 10.5 mm/s) for 12 s, its radius swinging by
#: 0.5 mm at 1 Hz (a deviation inside the motion of interest), plus tremor of 0.1 mm RMS (3D) in
#: 8-12 Hz (the participant model's probe tremor, 0.1-0.2 mm).
TABLE_SPEED_MM_S = 10.0
TABLE_DURATION_S = 12.0
TABLE_TREMOR_RMS_MM = 0.1


def _table_motion(t: np.ndarray) -> np.ndarray:
    radius, pitch = 20.0, 2.0
    w = TABLE_SPEED_MM_S / np.hypot(radius, pitch)  # rad/s along the helix
    r = radius + 0.5 * np.sin(2.0 * np.pi * 1.0 * t)
    return np.column_stack([r * np.cos(w * t), r * np.sin(w * t), pitch * w * t])


def _table_tremor(t: np.ndarray, rng: np.random.Generator, n_lines: int = 16) -> np.ndarray:
    """Tremor as a sum of sinusoids in 8-12 Hz with random phases: a continuous-time signal, so every
    rate samples the same motion."""
    f = rng.uniform(8.0, 12.0, size=(n_lines, 3))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=(n_lines, 3))
    amp = TABLE_TREMOR_RMS_MM / np.sqrt(3.0) * np.sqrt(2.0 / n_lines)  # per-axis rms = total / sqrt(3)
    out: np.ndarray = amp * np.sin(2.0 * np.pi * f[None] * t[:, None, None] + phase[None]).sum(axis=1)
    return out


def rate_noise_table(
    rates_hz: tuple[float, ...] = (20.0, 60.0, 200.0),
    noise_mm: tuple[float, ...] = (0.0, 0.1, 0.25),
    *,
    seed: int = 0,
) -> pd.DataFrame:
    """L_tra (eq. (16)) and :func:`filtered_length` of one hand motion sampled at several rates and noises.

    The motion (module constants ``TABLE_*``): a helix traced at 10 mm/s for 12 s with a 1 Hz
    deviation, plus 8-12 Hz tremor; each device samples it at ``rate_hz`` from t = 0 and adds white
    noise of ``noise_mm`` (sd per axis).  The true length is that of the motion without tremor,
    sampled at 10 kHz over the same time span as the device's samples.  The tremor and the noise
    are drawn from ``numpy.random.default_rng(seed)``: the same tremor for every cell.

    Parameters
    ----------
    rates_hz : tuple of float
        Sampling rates of the simulated devices.
    noise_mm : tuple of float
        White-noise sd per axis (mm).
    seed : int

    Returns
    -------
    pandas.DataFrame
        One row per (rate, noise): ``rate_hz, noise_mm, L_tra_raw_pct, L_tra_filtered_pct``, each
        length as % of the true length (100 = exact).
    """
    import pandas as pd

    rows = []
    for i, rate in enumerate(rates_hz):
        t = np.arange(int(np.floor(TABLE_DURATION_S * rate)) + 1) / rate
        dense = np.linspace(t[0], t[-1], int(10_000 * (t[-1] - t[0])) + 1)
        true = float(np.sum(np.linalg.norm(np.diff(_table_motion(dense), axis=0), axis=1)))
        motion = _table_motion(t) + _table_tremor(t, np.random.default_rng([seed, 0]))
        for k, sd in enumerate(noise_mm):
            noise = np.random.default_rng([seed, 1, i, k]).normal(0.0, 1.0, size=motion.shape)
            p = motion + sd * noise
            rows.append(
                (float(rate), float(sd), 100.0 * trajectory_length(p) / true, 100.0 * filtered_length(t, p) / true)
            )
    return pd.DataFrame(rows, columns=["rate_hz", "noise_mm", "L_tra_raw_pct", "L_tra_filtered_pct"])


@dataclass(frozen=True)
class ErrorSummary:
    """Maximum, mean and root-mean-square of an error signal (mm), over its finite samples."""

    max_mm: float
    mean_mm: float
    rms_mm: float
    n: int


def error_summary(errors_mm: np.ndarray) -> ErrorSummary:
    """Max, mean and RMS of an error series such as e_tra or e_rcm, shape (n,), NaN ignored."""
    e = np.asarray(errors_mm, dtype=float).ravel()
    e = e[np.isfinite(e)]
    if e.size == 0:
        raise ValueError("error_summary: no finite error values")
    return ErrorSummary(
        max_mm=float(e.max()), mean_mm=float(e.mean()), rms_mm=float(np.sqrt(np.mean(e**2))), n=int(e.size)
    )


# --- shared control (an adapted run: the operator moved the learned trajectory during reproduction) ---

#: "Inside the learned 2-sigma tube": the Mahalanobis distance of the tip from N(learned mean, learned
#: covariance) at the phase is at most this (docs/analysis.md)
TUBE_MAHALANOBIS = 2.0


def sample_durations(t_s: np.ndarray) -> np.ndarray:
    """The time each sample stands for (s), shape (n,): half the interval to each neighbour.

    The midpoint rule: sample i covers ``(t[i+1] - t[i-1]) / 2``, the first and last half an
    interval; the durations add up to ``t[-1] - t[0]``.  A "fraction of time" is the sum of the
    durations of the samples in question over the sum of all, so that an uneven sampling (a row
    dropped, a decimated file) weighs time, not rows.

    Raises
    ------
    ValueError
        If the times are not finite or decrease.
    """
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"t_s: expected an array of shape (n,) in s, got shape {t.shape}")
    if not np.isfinite(t).all():
        raise ValueError("t_s: every time stamp must be finite")
    _times(t)
    if len(t) < 2:
        return np.zeros(len(t))
    dt = np.diff(t)
    w = np.zeros(len(t))
    w[:-1] += dt / 2
    w[1:] += dt / 2
    return w


def via_point_windows(
    t_s: np.ndarray,
    phase_s: np.ndarray,
    via_t_s: np.ndarray,
    added_at_s: np.ndarray,
    undone_at_s: np.ndarray,
    correlation_time_s: float,
) -> np.ndarray:
    """Which samples lie in the window of an accepted via-point (where the operator said something).

    Sample i is in the window of via-point j when its phase is within ``correlation_time_s`` of the
    via-point's phase (the adaptation changes the trajectory only there, docs/shared-control.md)
    and its run time is after the via-point was added and before it was undone.

    Parameters
    ----------
    t_s, phase_s : array-like, shape (n,)
        Run time and phase of each sample (s).
    via_t_s, added_at_s : array-like, shape (k,)
        Phase of each accepted via-point on the learned time axis, and the run time it was added (s).
    undone_at_s : array-like, shape (k,)
        The run time it was undone, NaN if it never was (s).
    correlation_time_s : float
        Support radius of the adaptation's temporal correlation (s), > 0.

    Returns
    -------
    ndarray of bool, shape (n,)
    """
    t = np.asarray(t_s, dtype=float)
    ph = np.asarray(phase_s, dtype=float)
    if t.shape != ph.shape or t.ndim != 1:
        raise ValueError(f"t_s {t.shape} and phase_s {ph.shape} must both have shape (n,)")
    vt, added, undone = (np.asarray(a, dtype=float).ravel() for a in (via_t_s, added_at_s, undone_at_s))
    if not len(vt) == len(added) == len(undone):
        raise ValueError(
            f"via_t_s, added_at_s and undone_at_s must have one value per via-point, got {len(vt)}, {len(added)}, "
            f"{len(undone)}"
        )
    if not (math.isfinite(correlation_time_s) and correlation_time_s > 0):
        raise ValueError(f"correlation_time_s must be a positive number of seconds, got {correlation_time_s!r}")
    inside = np.zeros(len(t), dtype=bool)
    for v, a, u in zip(vt, added, undone):
        active = (t >= a) & (np.isnan(u) | (t < u))
        inside |= active & (np.abs(ph - v) <= correlation_time_s)
    return inside


def hold_intervals(actions: Sequence[tuple[float, str]], t_end_s: float) -> list[tuple[float, float]]:
    """The spans of run time the operator held the robot: each ``hold`` to the next ``resume``.

    Parameters
    ----------
    actions : sequence of (at_s, action)
        In the order they were made; ``action`` is ``"hold"`` or ``"resume"``.  A hold while held
        or a resume while running changes nothing.
    t_end_s : float
        The end of the run (s): a hold never resumed lasts until then.

    Returns
    -------
    list of (start_s, end_s)
    """
    spans: list[tuple[float, float]] = []
    start: float | None = None
    for at_s, action in actions:
        if action not in ("hold", "resume"):
            raise ValueError(f"hold_intervals: action {action!r}, expected 'hold' or 'resume'")
        if action == "hold" and start is None:
            start = float(at_s)
        elif action == "resume" and start is not None:
            spans.append((start, float(at_s)))
            start = None
    if start is not None:
        spans.append((start, max(start, float(t_end_s))))
    return spans


def held_time(spans: Sequence[tuple[float, float]], t_start_s: float, t_end_s: float) -> float:
    """Total time of ``spans`` (s) within the run's ``[t_start_s, t_end_s]``."""
    total = 0.0
    for a, b in spans:
        lo, hi = max(a, t_start_s), min(b, t_end_s)
        total += max(0.0, hi - lo)
    return total


@dataclass(frozen=True)
class SharedRunMetrics:
    """What one adapted (shared-control) run did (docs/analysis.md, "Shared control").

    Attributes
    ----------
    deviation_max_mm, deviation_rms_mm : float
        Max and RMS of ``|tip - learned mean at the phase|`` (mm): how far the operator's
        adaptations (and the tracking error) took the tool from what was learned.
    tube_fraction : float
        Fraction of the run's time with the tip inside the learned 2-sigma tube
        (``learned_mahalanobis <= 2``), in [0, 1].
    tube_fraction_outside : float
        The same over the time outside every via-point's window (where the operator said nothing);
        NaN when there is no such time.
    time_outside_s : float
        The time outside every via-point's window (s).
    e_tra, e_rcm : ErrorSummary
        e_tra to the adapted desired trajectory and e_rcm (eq. (17)); e_rcm None when the run has none.
    held_s : float
        Time the operator held the robot (s).
    duration_s : float
    n_samples : int
        Samples used (tip, learned mean and Mahalanobis distance finite).
    """

    deviation_max_mm: float
    deviation_rms_mm: float
    tube_fraction: float
    tube_fraction_outside: float
    time_outside_s: float
    e_tra: ErrorSummary
    e_rcm: ErrorSummary | None
    held_s: float
    duration_s: float
    n_samples: int


def shared_run_metrics(
    t_s: np.ndarray,
    tip_mm: np.ndarray,
    learned_mm: np.ndarray,
    learned_mahalanobis: np.ndarray,
    e_tra_mm: np.ndarray,
    e_rcm_mm: np.ndarray | None,
    in_window: np.ndarray,
    held_s: float = 0.0,
) -> SharedRunMetrics:
    """The metrics of one adapted run from its samples.

    Parameters
    ----------
    t_s : array-like, shape (n,)
        Run time (s), finite and non-decreasing.
    tip_mm, learned_mm : array-like, shape (n, 3)
        Executed tip and the learned GMR mean at each sample's phase (mm).
    learned_mahalanobis : array-like, shape (n,)
        Mahalanobis distance of the tip from the learned distribution at the phase.
    e_tra_mm : array-like, shape (n,)
        e_tra to the adapted desired trajectory (eq. (17), mm).
    e_rcm_mm : array-like, shape (n,), or None
    in_window : array-like of bool, shape (n,)
        :func:`via_point_windows`.
    held_s : float
        :func:`held_time`.

    Raises
    ------
    ValueError
        Shapes disagree, or no sample has a finite tip, learned mean and Mahalanobis distance.
    """
    t = np.asarray(t_s, dtype=float)
    tip = _points(tip_mm, "tip_mm")
    learned = _points(learned_mm, "learned_mm")
    mahal = np.asarray(learned_mahalanobis, dtype=float)
    window = np.asarray(in_window, dtype=bool)
    for name, a in (("tip_mm", tip), ("learned_mm", learned), ("learned_mahalanobis", mahal), ("in_window", window)):
        if len(a) != len(t):
            raise ValueError(f"{name} has {len(a)} samples but t_s has {len(t)}; they must match row for row")
    w = sample_durations(t)
    ok = np.all(np.isfinite(tip), axis=1) & np.all(np.isfinite(learned), axis=1) & np.isfinite(mahal)
    if not ok.any():
        raise ValueError("shared_run_metrics: no sample with a finite tip, learned mean and learned_mahalanobis")
    dev = np.linalg.norm(tip[ok] - learned[ok], axis=1)
    inside = ok & (mahal <= TUBE_MAHALANOBIS)

    def fraction(mask: np.ndarray) -> float:
        total = float(w[mask & ok].sum())
        if total <= 0.0:
            return math.nan if not (mask & ok).any() else float((inside & mask).sum() / (mask & ok).sum())
        return float(w[inside & mask].sum() / total)

    outside = ~window
    return SharedRunMetrics(
        deviation_max_mm=float(dev.max()),
        deviation_rms_mm=float(np.sqrt(np.mean(dev**2))),
        tube_fraction=fraction(np.ones(len(t), dtype=bool)),
        tube_fraction_outside=fraction(outside),
        time_outside_s=float(w[outside].sum()),
        e_tra=error_summary(e_tra_mm),
        e_rcm=error_summary(e_rcm_mm) if e_rcm_mm is not None else None,
        held_s=float(held_s),
        duration_s=float(t[-1] - t[0]) if len(t) > 1 else 0.0,
        n_samples=int(ok.sum()),
    )
