"""Demonstration metrics: raw L_tra (eq. (16)) and the filtered length across sampling rate and noise.

Target (issue 18): one hand motion sampled at 20, 60 and 200 Hz with 0, 0.1 and 0.25 mm (sd per
axis) white noise; the filtered length (:func:`analysis.metrics.filtered_length`) stays within 3 %
of the true length in all nine cells, where eq. (16) on the raw samples moves with rate and noise.

Motions, each row's length as % of the true length of that motion without tremor:

* ``helix``: :func:`analysis.metrics.rate_noise_table`, the analytic curve the report shows (10 mm/s,
  a 1 Hz deviation, 8-12 Hz tremor of 0.1 mm RMS);
* ``contour M2`` and ``contour M1``: :func:`study.sim.participant.demonstrate` on the protocol's
  contour with an average participant (all traits 1.0), simulated at 1 kHz; M2 is the probe's tip,
  M1 the hand's motion through :func:`study.sim.participant.arm_response` (the arm's tip).  The
  reference is the same demonstration with the tremor switched off (same seed: the tremor is drawn
  last, so the rest of the motion is identical), through the same arm response for M1.

Last, Winter's residual analysis (the cut-off where the residual RMS meets the noise line fitted
to its high-frequency tail) run on each contour M2 cell, to show why the cut-off is fixed rather than
chosen per recording.

Run: ``python benchmarks/bench_metrics.py`` (a few seconds; ``quick`` changes nothing).
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pandas as pd
from scipy.signal import butter, sosfiltfilt

from analysis.metrics import FILTER_CUTOFF_HZ, filtered_length, rate_noise_table, trajectory_length
from study.protocol import load_protocol
from study.sim.participant import DemoMotion, ParticipantTraits, arm_response, demonstrate

RATES_HZ = (20.0, 60.0, 200.0)
NOISE_MM = (0.0, 0.1, 0.25)
TARGET_PCT = 3.0
DENSE_HZ = 1000.0
SEED = 0


def _length(p: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def contour_motions(modality: str, seed: int = SEED) -> tuple[DemoMotion, DemoMotion]:
    """One simulated demonstration of the protocol's contour at 1 kHz, with and without tremor."""
    proto = load_protocol()
    contour = proto.contour.sample(600)
    rcm = proto.rcm.point_mm
    traits = ParticipantTraits()
    calm = dataclasses.replace(traits, tremor_factor=0.0)
    motion = demonstrate(contour, rcm, traits, modality, np.random.default_rng(seed), rate_hz=DENSE_HZ)
    truth = demonstrate(contour, rcm, calm, modality, np.random.default_rng(seed), rate_hz=DENSE_HZ)
    if modality == "kinesthetic":
        motion, truth = arm_response(motion), arm_response(truth)
    return motion, truth


def _sampled(motion: DemoMotion, rate_hz: float, sd: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(int(np.floor(motion.duration_s * rate_hz)) + 1) / rate_hz
    tip = motion.at(t)[0]
    return t, tip + sd * rng.normal(size=tip.shape)


def contour_table(modality: str, seed: int = SEED) -> pd.DataFrame:
    """The rate x noise table for one simulated demonstration of the protocol's contour."""
    motion, truth = contour_motions(modality, seed)
    rows = []
    for i, rate in enumerate(RATES_HZ):
        for k, sd in enumerate(NOISE_MM):
            t, p = _sampled(motion, rate, sd, np.random.default_rng([seed, 1, i, k]))
            dense_t = truth.t_s[truth.t_s <= t[-1]]
            true = _length(truth.at(np.append(dense_t, t[-1]))[0])
            rows.append((rate, sd, 100 * trajectory_length(p) / true, 100 * filtered_length(t, p) / true))
    return pd.DataFrame(rows, columns=["rate_hz", "noise_mm", "L_tra_raw_pct", "L_tra_filtered_pct"])


def residual_cutoff(p: np.ndarray, rate_hz: float) -> float:
    """Winter's residual analysis on samples ``p`` (n, 3) at ``rate_hz``: the chosen cut-off (Hz).

    The residual RMS between the data and the data filtered at fc (second-order Butterworth, both
    directions) is computed on a 0.25 Hz grid up to just below Nyquist; a line is fitted to the upper
    40 % of that range (where the residual is noise only) and the cut-off chosen is the lowest fc
    whose residual has fallen to the line's intercept (Winter 2009, ch. 3).
    """
    fcs = np.arange(0.5, rate_hz / 2 - 0.4, 0.25)
    fcs = fcs[fcs < 25.0]
    res = np.array(
        [np.sqrt(np.mean((p - sosfiltfilt(butter(2, fc, fs=rate_hz, output="sos"), p, axis=0)) ** 2)) for fc in fcs]
    )
    tail = fcs >= 0.6 * fcs[-1]
    intercept = np.polyfit(fcs[tail], res[tail], 1)[1]
    below = np.flatnonzero(res <= intercept)
    return float(fcs[below[0]]) if len(below) else float("nan")


def residual_cutoffs(modality: str = "ar_assisted", seed: int = SEED) -> list[tuple[float, float, float]]:
    """Winter's residual cut-off for each (rate, noise) cell of one contour demonstration."""
    motion, _ = contour_motions(modality, seed)
    out = []
    for i, rate in enumerate(RATES_HZ):
        for k, sd in enumerate(NOISE_MM):
            _, p = _sampled(motion, rate, sd, np.random.default_rng([seed, 1, i, k]))
            out.append((rate, sd, residual_cutoff(p, rate)))
    return out


def main(quick: bool = False) -> None:
    tables = {
        "helix": rate_noise_table(RATES_HZ, NOISE_MM, seed=SEED),
        "contour M2": contour_table("ar_assisted"),
        "contour M1": contour_table("kinesthetic"),
    }
    print(f"L_tra as % of the true length (tremor-free motion); filter: {FILTER_CUTOFF_HZ:g} Hz, see docs/analysis.md")
    header = f"{'motion':<12} {'rate Hz':>8} {'noise mm':>9} {'raw L_tra %':>12} {'filtered %':>11}"
    print(header)
    print("-" * len(header))
    for name, df in tables.items():
        for r in df.itertuples():
            print(
                f"{name:<12} {r.rate_hz:>8g} {r.noise_mm:>9.2f} {r.L_tra_raw_pct:>12.1f} {r.L_tra_filtered_pct:>11.2f}"
            )
    print("-" * len(header))
    for name, df in tables.items():
        raw = df["L_tra_raw_pct"]
        filt = df["L_tra_filtered_pct"]
        print(
            f"{name:<12} spread (max - min): raw {raw.max() - raw.min():.1f} %, filtered "
            f"{filt.max() - filt.min():.2f} %; filtered worst |error| {np.max(np.abs(filt - 100)):.2f} %"
        )
    worst = max(float(np.max(np.abs(df["L_tra_filtered_pct"] - 100))) for df in tables.values())
    spread = max(float(np.ptp(df["L_tra_filtered_pct"])) for df in tables.values())
    verdict = "met" if worst < TARGET_PCT and spread < TARGET_PCT else "NOT met"
    print(
        f"target: filtered length within {TARGET_PCT:g} % of the true length and spread < {TARGET_PCT:g} % "
        f"in every cell -> {verdict} (worst {worst:.2f} %, widest spread {spread:.2f} %)"
    )
    cut = residual_cutoffs()
    print(
        "Winter's residual analysis on the contour M2 cells picks "
        + ", ".join(f"{fc:g} Hz ({rate:g} Hz, {sd:g} mm)" for rate, sd, fc in cut)
    )


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
