"""The simulated cohort against the paper: does a 10-person simulated study reproduce its effects?

Simulates many 10-participant within-subject studies on a fast path that samples the participant
model the way each device of ``study demo`` does, without the device processes:

* M1 (kinesthetic): :func:`study.sim.participant.demonstrate` (at 100 Hz here, 200 Hz in
  ``study demo``: the one change the fast path makes to the motion), the arm's response
  (:func:`study.sim.participant.arm_response`, the model-path stand-in for the virtual KRC's
  admittance), recorded at 200 Hz (the demo FRI cycle of 5 ms,
  :data:`study.sim.study.DEMO_FRI_CYCLE_MS`) with no added noise (the tip over FRI is the forward
  kinematics of the measured joints);
* M2 (AR-assisted): the same motion model sampled at the tracker's 20 Hz from its start to its end
  (as the CAPI simulator samples it), with the tracker's 0.25 mm 3-D RMS isotropic noise and the
  occlusion mask as invalid samples (:meth:`DemoMotion.occluded_at`);
* the NASA-TLX: :func:`study.sim.tlx_model.answer_tlx` on a real :class:`TlxForm`, scored by its
  own scoring (:func:`study.questionnaires.tlx.score_tlx`);
* per participant the median of the 6 demonstrations per modality (the analysis' unit), the
  metrics of :func:`analysis.metrics.demo_metrics` (``L_tra`` is the filtered length, eq. (16) on
  the raw samples is shown beside it).

Printed: per outcome the paper's value, the simulated mean and sd across participants (averaged
over studies), whether it is within the target, how often the direction agrees with the paper, and
the power (fraction of studies with p < alpha) of the rank-sum test (the paper's) and the
signed-rank test (paired, the primary one) at 0.05 and at the paper's reported threshold; then the
smallest n with >= 80 % signed-rank power, from studies of n people drawn from the pool of
simulated people (each person is simulated independently, so a study of n is n draws).

The fast path: :func:`demonstrate` itself was made about four times faster (its progress is a
cumulative sum until the slow-down into the end dot, and each band filter is designed once; the
samples are the same to the bit), and the tests are run batched over studies
(``scipy.stats.mannwhitneyu`` with ``axis=1``, rows with and without ties apart so that each row
gets the method the analysis would give it; the signed-rank p for n <= 13 by enumerating the 2^n
sign flips, as scipy does, checked against scipy in every run).

Run: ``python benchmarks/run.py cohort`` (200 studies) or ``--quick`` (40 studies).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
import scipy.stats as sps

from analysis.metrics import demo_metrics
from study.protocol import load_protocol
from study.questionnaires.tlx import SUBSCALE_IDS, TlxForm
from study.sim.participant import ParticipantTraits, arm_response, demonstrate
from study.sim.tlx_model import TlxPerson, answer_tlx

M1_RATE_HZ = 200.0  # the demo FRI cycle, 5 ms
#: the fast path's motion rate; ``study demo`` draws the motion at 200 Hz (study.sim.study.MOTION_RATE_HZ):
#: half of it keeps the 8-12 Hz tremor below Nyquist and the benchmark within its time budget
MOTION_RATE_HZ = 100.0
REPETITIONS = 6
N_PARTICIPANTS = 10
SAMPLE_SIZES = (6, 8, 10, 12, 15, 20, 25, 30)


class Outcome(NamedTuple):
    """One compared outcome: its column, the paper's figures and the direction it reports."""

    name: str
    paper: str
    m2_lower: bool | None  # the paper's direction (None: no difference reported)
    paper_alpha: float  # the significance level the paper reports (or 0.05)
    significant: bool  # the paper reports a significant difference
    target: tuple[float, float, float, float, float] | None = None  # m1 mean, m1 sd, m2 mean, m2 sd, tolerance


OUTCOMES = (
    Outcome("L_tra (filtered)", "M2 lower, p < 0.01", True, 0.01, True),
    Outcome("L_tra eq. (16) raw", "(paper: M2 lower)", True, 0.01, True),
    Outcome("T_tot", "M2 lower, p < 0.001", True, 0.001, True),
    Outcome("V_avg", "M2 higher", False, 0.05, False),
    Outcome("TLX weighted", "32.14+-4.39 / 26.98+-4.75, p=0.0231", True, 0.05, True, (32.14, 4.39, 26.98, 4.75, 0.15)),
    Outcome("MD adjusted", "M2 a little higher, n.s.", False, 0.05, False),
    Outcome("PD adjusted", "7.30+-1.53 / 4.37+-1.56, p=0.0021", True, 0.01, True, (7.30, 1.53, 4.37, 1.56, 0.20)),
    Outcome("TD adjusted", "n.s.", None, 0.05, False),
    Outcome("PE adjusted", "n.s.", None, 0.05, False),
    Outcome("EF adjusted", "n.s.", None, 0.05, False),
    Outcome("FR adjusted", "n.s.", None, 0.05, False),
)


def _m2_samples(motion, rng: np.random.Generator, rate_hz: float, noise_rms_mm: float):
    """The tracker's view of a demonstration: 20 Hz, isotropic noise, occluded samples invalid."""
    t = np.arange(0.0, motion.duration_s + 0.5 / rate_hz, 1.0 / rate_hz)
    t = t[t <= motion.duration_s + 1e-9]
    tip, _ = motion.at(t)
    tip = tip + rng.normal(scale=noise_rms_mm / np.sqrt(3.0), size=tip.shape)
    return t, tip, ~motion.occluded_at(t)


def simulate_person(contour: np.ndarray, rcm: np.ndarray, tracker, rng: np.random.Generator) -> np.ndarray:
    """One simulated participant's outcomes, shape (2, len(OUTCOMES)): row 0 M1, row 1 M2."""
    traits = ParticipantTraits.sample(rng)
    person = TlxPerson.sample(rng)
    out = np.empty((2, len(OUTCOMES)))
    for row, name in enumerate(("kinesthetic", "ar_assisted")):
        demos = []
        for rep in range(1, REPETITIONS + 1):
            motion = demonstrate(contour, rcm, traits, name, rng, repetition=rep, rate_hz=MOTION_RATE_HZ)
            if row == 0:
                arm = arm_response(motion)
                t = np.arange(0.0, arm.duration_s, 1.0 / M1_RATE_HZ)
                tip, _ = arm.at(t)
                valid = None
            else:
                t, tip, valid = _m2_samples(motion, rng, tracker.rate_hz, tracker.noise_rms_mm)
            m = demo_metrics(t, tip, valid)
            demos.append((m.L_tra_filtered_mm, m.L_tra_mm, m.T_tot_s, m.V_avg_mm_s))
        form = TlxForm("M1" if row == 0 else "M2", variant="weighted", rng=rng)
        answer_tlx(form, person, name, rng)
        s = form.scores()
        assert s.weighted is not None and s.adjusted is not None
        out[row, :4] = np.median(np.array(demos), axis=0)
        out[row, 4] = s.weighted
        out[row, 5:] = [s.adjusted[i] for i in SUBSCALE_IDS]
    return out


def _has_ties(d: np.ndarray) -> np.ndarray:
    a = np.sort(np.abs(d), axis=1)
    return np.any(a == 0, axis=1) | np.any(np.diff(a, axis=1) == 0, axis=1)


def _signed_rank_exact(d: np.ndarray) -> np.ndarray:
    """Two-sided signed-rank p per row of ``d`` (studies, n <= 13) by enumerating all 2^n sign flips.

    What ``scipy.stats.wilcoxon(x, y)`` computes for n <= 13 (its exact null distribution without
    ties, its exhaustive permutation test with ties or zeros; zeros dropped), batched: scipy's
    permutation test takes about 0.4 s per study.  :func:`main` checks it against scipy on a few rows.
    """
    a = np.abs(d)
    ranks = sps.rankdata(np.where(a == 0, np.nan, a), axis=1, nan_policy="omit")
    ranks = np.nan_to_num(ranks, nan=0.0)  # a zero difference takes part in neither sum
    observed = np.sum(np.where(d > 0, ranks, 0.0), axis=1)
    n = d.shape[1]
    signs = (np.arange(2**n)[:, None] >> np.arange(n)) & 1  # (2^n, n): 1 = positive
    null = signs @ ranks.T  # (2^n, studies): r_plus of every sign flip
    gamma = np.abs(np.finfo(float).eps * observed) * 1e3  # scipy's relative tolerance on ties
    less = np.mean(null <= observed + gamma, axis=0)
    greater = np.mean(null >= observed - gamma, axis=0)
    return np.clip(2.0 * np.minimum(less, greater), 0.0, 1.0)


def _p_values(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rank-sum and signed-rank p-values per row of ``x``, ``y`` (studies, n), as the analysis computes them."""
    p_rs = np.empty(len(x))
    p_sr = np.ones(len(x))
    pooled = np.concatenate([x, y], axis=1)
    s = np.sort(pooled, axis=1)
    ties_rs = np.any(np.diff(s, axis=1) == 0, axis=1)
    d = x - y
    ties_sr = _has_ties(d)
    for group in (ties_rs, ~ties_rs):
        if group.any():
            p_rs[group] = sps.mannwhitneyu(x[group], y[group], alternative="two-sided", axis=1).pvalue
    nonzero = ~np.all(d == 0, axis=1)
    if x.shape[1] <= 13:
        p_sr[nonzero] = _signed_rank_exact(d[nonzero])
        return p_rs, p_sr
    for group in (ties_sr & nonzero, ~ties_sr & nonzero):
        if group.any():
            p_sr[group] = sps.wilcoxon(x[group], y[group], axis=1).pvalue
    return p_rs, p_sr


def _direction(x: np.ndarray, y: np.ndarray, m2_lower: bool | None) -> float:
    """Fraction of studies whose M2 median lies on the paper's side of the M1 median (NaN if none)."""
    if m2_lower is None:
        return float("nan")
    mx, my = np.median(x, axis=1), np.median(y, axis=1)
    return float(np.mean(my < mx if m2_lower else my > mx))


def main(quick: bool = False) -> None:
    start = time.perf_counter()
    n_studies = 40 if quick else 200
    proto = load_protocol()
    contour = proto.contour.sample(600)
    rcm = proto.rcm.point_mm
    rng = np.random.default_rng(20240518)
    people = np.array([simulate_person(contour, rcm, proto.tracker, rng) for _ in range(n_studies * N_PARTICIPANTS)])
    sim_s = time.perf_counter() - start
    studies = people.reshape(n_studies, N_PARTICIPANTS, 2, len(OUTCOMES))
    # the batched signed-rank p against scipy's own, on studies with ties (PD) and without (T_tot)
    for k in (2, 6):
        x, y = studies[:3, :, 0, k], studies[:3, :, 1, k]
        ours = _p_values(x, y)[1]
        theirs = [sps.wilcoxon(a, b).pvalue for a, b in zip(x, y)]
        if not np.allclose(ours, theirs, rtol=1e-9, atol=1e-12):
            raise AssertionError(f"batched signed-rank p {ours} differs from scipy's {theirs}")

    print(
        f"Simulated cohort: {n_studies} studies of {N_PARTICIPANTS} participants x {REPETITIONS} demonstrations per "
        "modality (per-participant medians); mean and sd across participants, averaged over studies"
    )
    header = (
        f"{'outcome':<19} {'paper (M1 / M2)':<37} {'sim M1 mean+-sd':>16} {'sim M2 mean+-sd':>16} "
        f"{'target':>6} {'dir %':>5} {'RS .05':>6} {'SR .05':>6} {'alpha':>6} {'RS a':>5} {'SR a':>5} {'rho':>5}"
    )
    print(header)
    print("-" * len(header))
    for k, o in enumerate(OUTCOMES):
        x, y = studies[:, :, 0, k], studies[:, :, 1, k]
        m1, s1 = x.mean(), x.std(axis=1, ddof=1).mean()
        m2, s2 = y.mean(), y.std(axis=1, ddof=1).mean()
        p_rs, p_sr = _p_values(x, y)
        direction = _direction(x, y, o.m2_lower)
        if o.target is not None:
            t1, ts1, t2, ts2, tol = o.target
            ok = all(abs(v / t - 1.0) <= tol for v, t in ((m1, t1), (s1, ts1), (m2, t2), (s2, ts2)))
        elif o.significant or (o.m2_lower is not None and o.name.startswith("V_avg")):
            ok = direction >= 0.9  # a clear difference: the paper's direction in (nearly) every study
        elif o.m2_lower is not None:  # "a little", n.s.: more often the paper's way, rarely significant
            ok = direction > 0.5 and np.mean(p_rs < 0.05) < 0.5
        else:  # "similar": no paper-significant difference, so power should stay low
            ok = np.mean(p_rs < 0.05) < 0.5
        rho = np.corrcoef(x.ravel(), y.ravel())[0, 1]
        print(
            f"{o.name:<19} {o.paper:<37} {m1:9.2f}+-{s1:5.2f} {m2:9.2f}+-{s2:5.2f} {'yes' if ok else 'no':>6} "
            f"{'' if np.isnan(direction) else f'{100 * direction:5.0f}':>5} {np.mean(p_rs < 0.05):6.2f} "
            f"{np.mean(p_sr < 0.05):6.2f} {o.paper_alpha:6.3f} {np.mean(p_rs < o.paper_alpha):5.2f} "
            f"{np.mean(p_sr < o.paper_alpha):5.2f} {rho:5.2f}"
        )
    print(
        f"(RS: Wilcoxon rank-sum, SR: signed-rank, power = fraction of studies with p < alpha; 'alpha' is the "
        f"threshold the paper reports.  The exact two-sided signed-rank p cannot go below 2 / 2^n = "
        f"{2 / 2**N_PARTICIPANTS:.5f} at n = {N_PARTICIPANTS}, so p < 0.001 is out of its reach; rho: correlation "
        "of a person's M1 and M2 values across all simulated people)"
    )

    # smallest n with >= 80 % signed-rank power: studies of n people drawn from the simulated pool
    pool = people
    n_draws = 200 if not quick else 100
    draw_rng = np.random.default_rng(7)
    print(f"\nSmallest n with >= 80 % signed-rank power at alpha 0.05 ({n_draws} studies of n drawn from the pool)")
    print(f"{'outcome':<19} " + " ".join(f"{n:>5}" for n in SAMPLE_SIZES) + f" {'n80':>5}")
    for k, o in enumerate(OUTCOMES):
        powers = []
        for n in SAMPLE_SIZES:
            idx = np.array([draw_rng.choice(len(pool), size=n, replace=False) for _ in range(n_draws)])
            _, p_sr = _p_values(pool[idx, 0, k], pool[idx, 1, k])
            powers.append(float(np.mean(p_sr < 0.05)))
        n80 = next((str(n) for n, p in zip(SAMPLE_SIZES, powers) if p >= 0.8), f">{SAMPLE_SIZES[-1]}")
        print(f"{o.name:<19} " + " ".join(f"{p:5.2f}" for p in powers) + f" {n80:>5}")
    print(
        f"\nmachine time: {time.perf_counter() - start:.1f} s ({sim_s:.1f} s simulating "
        f"{len(people)} people, {len(people) * 2 * REPETITIONS} demonstrations)"
    )


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    main(quick=parser.parse_args().quick)
