"""A model of a person tracing the reference contour, for the simulated rig.

Each simulated participant has traits drawn once (individual differences); each demonstration then
draws its own motion.  The model has four parts, all documented so that a reviewer can judge what
the synthetic study can and cannot show:

* **progress**: the tip moves along the contour at a speed that varies slowly (+-20 %), with smooth
  starts and stops and occasional pauses (hesitations);
* **path deviation**: a low-pass (below 0.5 Hz) lateral and vertical offset from the contour, larger
  when hand-guiding the robot (M1: its mass and inertia make fine corrections hard) than with the
  light probe (M2);
* **tremor**: physiological tremor, band 8--12 Hz, about 0.1--0.2 mm RMS with the probe; the robot's
  inertia filters most of it in M1;
* **probe orientation** (M2): the probe's shaft points from the tip towards the RCM with a few degrees
  of wobble, like an instrument held through a port;
* **corrective motion** (M1): band-limited 0.5--2 Hz back-and-forth of ``correction_rms_mm``, the
  over- and undershoot of steering a heavy arm with joint friction (stick-slip), which lengthens
  the path without moving its mean;
* **robot inertia** (M1) is *not* in :func:`demonstrate`, whose motion is where the hand wants the
  tip: the virtual KRC's arm model (:mod:`study.sim.krc.arm`) responds to it over FRI, and
  :func:`arm_response` is the same kind of response (a second-order mass-damper, about 2 Hz) for
  recordings made without the KRC;
* **occlusion** (M2): now and then the hand or the shaft hides the probe's markers from the camera
  (Poisson events, ``occlusion_rate_per_s``, each about ``occlusion_s`` long); the motion carries an
  ``occluded`` mask that a tracker simulator or recorder turns into missing frames.

Defaults follow the direction and rough size of the paper's results (M2 faster and shorter, Fig. 9),
not its exact numbers (the paper gives none for the demonstrations); ``docs/cohort.md`` lists every
parameter with its source and quotes ``benchmarks/bench_cohort.py``: over 200 simulated 10-person
studies M2 has the lower filtered L_tra, the lower T_tot and the higher V_avg in every study.
Everything produced from this model is synthetic and is marked so in the data.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import bilinear, butter, lfilter, sosfiltfilt

__all__ = ["DEFAULT_STYLES", "DemoMotion", "ModalityStyle", "ParticipantTraits", "arm_response", "demonstrate"]


@dataclass(frozen=True)
class ModalityStyle:
    """Population means of how people trace the contour in one modality."""

    speed_mm_s: float  # mean tracing speed
    speed_sd_between: float  # between-participant sd, relative
    deviation_rms_mm: float  # low-frequency path deviation
    tremor_rms_mm: float
    pause_rate_per_s: float
    pause_s: float
    orientation_wobble_deg: float
    occlusion_rate_per_s: float = 0.0  # marker occlusions per second of tracing
    occlusion_s: float = 0.0  # mean length of one occlusion
    correction_rms_mm: float = 0.0  # 0.5-2 Hz corrective motion (hand-guiding a heavy arm)


DEFAULT_STYLES: dict[str, ModalityStyle] = {
    # M1: hand-guiding the robot in gravity compensation
    "kinesthetic": ModalityStyle(
        speed_mm_s=6.5,
        speed_sd_between=0.20,
        deviation_rms_mm=1.6,
        tremor_rms_mm=0.03,
        pause_rate_per_s=0.06,
        pause_s=0.8,
        orientation_wobble_deg=0.0,
        correction_rms_mm=0.8,
    ),
    # M2: the light tracked probe with the AR hologram
    "ar_assisted": ModalityStyle(
        speed_mm_s=10.5,
        speed_sd_between=0.20,
        deviation_rms_mm=0.8,
        tremor_rms_mm=0.06,
        pause_rate_per_s=0.04,
        pause_s=0.6,
        orientation_wobble_deg=3.0,
        occlusion_rate_per_s=0.03,
        occlusion_s=0.4,
    ),
}


@dataclass(frozen=True)
class ParticipantTraits:
    """One simulated person: multipliers on the population style (1.0 = average)."""

    speed_factor: float = 1.0
    precision_factor: float = 1.0  # multiplies deviation (higher = less precise)
    tremor_factor: float = 1.0
    learning_rate: float = 0.03  # relative speed gain per repetition (practice effect)
    styles: dict[str, ModalityStyle] = field(default_factory=lambda: dict(DEFAULT_STYLES))

    @classmethod
    def sample(cls, rng: np.random.Generator) -> ParticipantTraits:
        """Draw a person: log-normal individual differences around the population."""
        return cls(
            speed_factor=float(np.exp(rng.normal(0.0, 0.18))),
            precision_factor=float(np.exp(rng.normal(0.0, 0.25))),
            tremor_factor=float(np.exp(rng.normal(0.0, 0.3))),
            learning_rate=float(np.clip(rng.normal(0.03, 0.015), 0.0, 0.08)),
        )


@dataclass(frozen=True, eq=False)
class DemoMotion:
    """A densely sampled demonstration (the person's true motion, before any device measures it).

    Attributes
    ----------
    t_s : ndarray, shape (m,)
    tip_mm : ndarray, shape (m, 3)
        True tool-tip positions in {B}.
    shaft_dir : ndarray, shape (m, 3)
        Unit vectors from the tip along the probe's shaft towards its handle (M2; in M1 the robot's
        tool axis reversed).
    occluded : ndarray of bool, shape (m,), or None
        True where the probe's markers are hidden from the tracker (M2); None if never.
    """

    t_s: np.ndarray
    tip_mm: np.ndarray
    shaft_dir: np.ndarray
    occluded: np.ndarray | None = None

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position and shaft direction at time(s) ``t`` (linear interpolation, clamped)."""
        t = np.asarray(t, dtype=float)
        tip = np.stack([np.interp(t, self.t_s, self.tip_mm[:, k]) for k in range(3)], axis=-1)
        d = np.stack([np.interp(t, self.t_s, self.shaft_dir[:, k]) for k in range(3)], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return tip, d

    def occluded_at(self, t: float | np.ndarray) -> np.ndarray:
        """Whether the markers are hidden at time(s) ``t`` (the nearest motion sample), bool."""
        t = np.asarray(t, dtype=float)
        if self.occluded is None:
            return np.zeros(t.shape, dtype=bool)
        i = np.clip(np.searchsorted(self.t_s, t), 0, len(self.t_s) - 1)
        return self.occluded[i]


def arm_response(motion: DemoMotion, natural_hz: float = 2.0, damping: float = 0.7) -> DemoMotion:
    """The tip of a gravity-compensated arm guided by a hand that follows ``motion`` (M1).

    The arm is a second-order mass-damper between the hand's target and the tip,
    ``x'' = wn^2 (x_hand - x) - 2 zeta wn x'`` with ``wn = 2 pi natural_hz``, starting at rest on
    the first sample: it lags, rounds quick corrections and filters tremor.  The defaults match the
    virtual KRC's admittance (3 kg effective mass, 400 N/m hand stiffness: about 1.8 Hz).

    Parameters
    ----------
    motion : DemoMotion
        The hand's intended tip motion (from :func:`demonstrate`), uniformly sampled.
    natural_hz : float
    damping : float
        Damping ratio.

    Returns
    -------
    DemoMotion
        The same times, the arm's tip; shaft directions and occlusion unchanged.
    """
    if natural_hz <= 0 or damping <= 0:
        raise ValueError(f"arm_response needs natural_hz > 0 and damping > 0, got {natural_hz}, {damping}")
    rate_hz = 1.0 / float(np.median(np.diff(motion.t_s)))
    wn = 2.0 * np.pi * natural_hz
    b, a = bilinear([wn**2], [1.0, 2.0 * damping * wn, wn**2], fs=rate_hz)
    start = motion.tip_mm[0]
    tip = start + lfilter(b, a, motion.tip_mm - start, axis=0)
    return DemoMotion(t_s=motion.t_s, tip_mm=tip, shaft_dir=motion.shaft_dir, occluded=motion.occluded)


@functools.lru_cache(maxsize=64)
def _band_sos(rate_hz: float, low: float | None, high: float) -> np.ndarray:
    """Second-order Butterworth low- or band-pass (SOS) for :func:`_band_noise`, designed once per band."""
    nyq = rate_hz / 2.0
    if low is None:
        sos = butter(2, min(high / nyq, 0.99), btype="low", output="sos")
    else:
        sos = butter(2, [low / nyq, min(high / nyq, 0.99)], btype="band", output="sos")
    return np.asarray(sos)


def _band_noise(
    n: int, rate_hz: float, band: tuple[float | None, float], rms: float, rng: np.random.Generator, dims: int
) -> np.ndarray:
    if rms <= 0 or n < 20:
        return np.zeros((n, dims))
    white = rng.normal(size=(n, dims))
    x = sosfiltfilt(_band_sos(rate_hz, band[0], band[1]).copy(), white, axis=0)
    x -= x.mean(axis=0)
    x *= rms / max(np.sqrt(np.mean(np.sum(x**2, axis=1))), 1e-12)
    return x


def demonstrate(
    contour_mm: np.ndarray,
    rcm_mm: np.ndarray,
    traits: ParticipantTraits,
    modality: str,
    rng: np.random.Generator,
    *,
    repetition: int = 1,
    rate_hz: float = 200.0,
) -> DemoMotion:
    """Simulate one demonstration of tracing ``contour_mm``.

    Parameters
    ----------
    contour_mm : ndarray, shape (n, 3)
        The reference contour, densely sampled in arc length, in {B}.
    rcm_mm : ndarray, shape (3,)
    traits : ParticipantTraits
    modality : str
        The modality *name* of the protocol (``"kinesthetic"`` or ``"ar_assisted"``).
    rng : numpy.random.Generator
    repetition : int
        1-based repetition number (practice makes later repetitions a little faster).
    rate_hz : float
        Sampling rate of the returned motion (devices resample it).
    """
    if modality not in traits.styles:
        raise ValueError(f"no simulated style for modality {modality!r}; known: {', '.join(traits.styles)}")
    style = traits.styles[modality]
    contour_mm = np.asarray(contour_mm, dtype=float)
    seg = np.linalg.norm(np.diff(contour_mm, axis=0), axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    length = s_knots[-1]

    speed = style.speed_mm_s * traits.speed_factor * (1.0 + traits.learning_rate * (repetition - 1))
    speed *= float(np.exp(rng.normal(0.0, 0.06)))  # day-to-day, demo-to-demo variation
    dt = 1.0 / rate_hz
    # progress s(t): slowly varying speed, ramps at start and end, random pauses
    est_n = int((length / speed) * rate_hz * 2.0) + int(5 * rate_hz)
    modulation = 1.0 + _band_noise(est_n, rate_hz, (None, 0.3), 0.2, rng, 1)[:, 0]
    pause_mask = np.zeros(est_n, dtype=bool)
    n_pauses = rng.poisson(style.pause_rate_per_s * length / speed)
    for start in rng.integers(int(rate_hz), max(int(rate_hz) + 1, int(est_n / 2)), size=n_pauses):
        pause_mask[start : start + int(style.pause_s * rate_hz * rng.uniform(0.5, 1.5))] = True
    ramp_s = 0.6
    # Until the tip is within speed * ramp_s of the end, the speed does not depend on the progress:
    # that stretch is a cumulative sum (the same additions in the same order as the loop below,
    # so the same floats); only the slow-down into the end dot is stepped one sample at a time.
    idx = np.arange(est_n - 1)
    v_free = speed * np.maximum(modulation[:-1], 0.2)
    v_free *= np.minimum(1.0, (idx * dt + dt) / ramp_s)
    v_free[pause_mask[:-1]] = 0.0
    s_free = np.cumsum(np.concatenate([[0.0], v_free * dt]))
    # step i uses the progress before it, s_free[i]; it is free while length - s_free[i] >= speed * ramp_s
    tail = np.flatnonzero(length - s_free[:-1] < speed * ramp_s)
    i = int(tail[0]) if len(tail) else est_n - 1
    s = s_free[: i + 1].tolist()
    while s[-1] < length and i < est_n - 1:
        v = speed * max(modulation[i], 0.2)
        t = i * dt
        v *= min(1.0, (t + dt) / ramp_s)  # accelerate from rest
        remaining = length - s[-1]
        v *= min(1.0, max(remaining / (speed * ramp_s), 0.15))  # slow down into the end dot
        if pause_mask[i]:
            v = 0.0
        s.append(min(s[-1] + v * dt, length))
        i += 1
    s = np.array(s)
    m = len(s)
    t_s = np.arange(m) * dt
    path = np.column_stack([np.interp(s, s_knots, contour_mm[:, k]) for k in range(3)])

    # lateral direction in the contour's local plane: tangent x vertical
    tangent = np.gradient(path, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    up = np.array([0.0, 0.0, 1.0])
    lateral = np.cross(up, tangent)
    lateral /= np.maximum(np.linalg.norm(lateral, axis=1, keepdims=True), 1e-12)
    dev = _band_noise(m, rate_hz, (None, 0.5), style.deviation_rms_mm * traits.precision_factor, rng, 2)
    # the deviation fades in and out: people start on the red dot and end on the white one
    envelope = np.clip(np.minimum(t_s, t_s[-1] - t_s) / 1.0, 0.0, 1.0)[:, None]
    dev *= envelope
    tip = path + lateral * dev[:, :1] + up * (0.3 * dev[:, 1:2])
    if style.correction_rms_mm > 0:
        corr = _band_noise(m, rate_hz, (0.5, 2.0), style.correction_rms_mm * traits.precision_factor, rng, 3)
        tip = tip + corr * envelope
    tip += _band_noise(m, rate_hz, (8.0, 12.0), style.tremor_rms_mm * traits.tremor_factor, rng, 3)

    to_rcm = np.asarray(rcm_mm, dtype=float) - tip
    shaft = to_rcm / np.linalg.norm(to_rcm, axis=1, keepdims=True)
    if style.orientation_wobble_deg > 0:
        wobble = _band_noise(m, rate_hz, (None, 1.0), np.radians(style.orientation_wobble_deg), rng, 3)
        shaft = shaft + np.cross(wobble, shaft)
        shaft /= np.linalg.norm(shaft, axis=1, keepdims=True)
    occluded = None
    if style.occlusion_rate_per_s > 0 and style.occlusion_s > 0:
        occluded = np.zeros(m, dtype=bool)
        for _ in range(rng.poisson(style.occlusion_rate_per_s * t_s[-1])):
            start = int(rng.integers(0, m))
            occluded[start : start + max(1, int(style.occlusion_s * rng.uniform(0.5, 1.5) * rate_hz))] = True
    return DemoMotion(t_s=t_s, tip_mm=tip, shaft_dir=shaft, occluded=occluded)
