"""The simulated cohort's defaults reproduce the paper's figures (Fu et al., Sec. IV-A and IV-C).

Population checks on large fixed-seed samples of people (not studies): the TLX answer model's
means and spreads against the paper's, through the real form and scoring; the calibration
procedure's defaults against the paper's pivot and validation errors.  Powers are the benchmark's
job (``benchmarks/bench_cohort.py``), not asserted here.
"""

from __future__ import annotations

import numpy as np
import pytest

from study.protocol import load_protocol
from study.questionnaires.tlx import SUBSCALE_IDS, TlxForm
from study.sim.calibration_procedures import run_simulated_calibration
from study.sim.tlx_model import TlxPerson, answer_tlx

MODALITIES = ("kinesthetic", "ar_assisted")


@pytest.fixture(scope="module")
def tlx_population() -> dict[str, np.ndarray]:
    """600 simulated people, both questionnaires each: columns weighted total, then adjusted MD..FR."""
    rng = np.random.default_rng(2024)
    rows: dict[str, list[list[float]]] = {m: [] for m in MODALITIES}
    for _ in range(600):
        person = TlxPerson.sample(rng)
        for m in MODALITIES:
            form = TlxForm(m, rng=rng)
            answer_tlx(form, person, m, rng)
            s = form.scores()
            assert s.weighted is not None and s.adjusted is not None
            rows[m].append([s.weighted, *(s.adjusted[i] for i in SUBSCALE_IDS)])
    return {m: np.array(v) for m, v in rows.items()}


@pytest.mark.parametrize(
    ("column", "modality", "mean", "sd", "tolerance"),
    [
        (0, "kinesthetic", 32.14, 4.39, 0.15),  # weighted total, M1
        (0, "ar_assisted", 26.98, 4.75, 0.15),  # weighted total, M2
        (2, "kinesthetic", 7.30, 1.53, 0.20),  # physical demand, adjusted (w r / 15), M1
        (2, "ar_assisted", 4.37, 1.56, 0.20),  # physical demand, M2
    ],
)
def test_tlx_population_reproduces_the_papers_mean_and_sd(tlx_population, column, modality, mean, sd, tolerance):
    v = tlx_population[modality][:, column]
    assert v.mean() == pytest.approx(mean, rel=tolerance / 2)  # the mean is pinned tighter than the study's tolerance
    # the paper's sd is of 10 people: the sd within groups of 10, averaged over the 60 groups
    assert v.reshape(60, 10).std(axis=1, ddof=1).mean() == pytest.approx(sd, rel=tolerance)


def test_tlx_subscales_go_the_papers_way(tlx_population):
    m1, m2 = tlx_population["kinesthetic"], tlx_population["ar_assisted"]
    # the six adjusted scores add up to the weighted total (the scoring's identity, here as a check of the columns)
    np.testing.assert_allclose(m1[:, 1:].sum(axis=1), m1[:, 0], atol=1e-9)
    md = 1 + SUBSCALE_IDS.index("MD")
    assert 0.0 < m2[:, md].mean() - m1[:, md].mean() < 1.5  # MD a little higher in M2
    for item in ("TD", "PE", "EF", "FR"):  # similar: well under the physical-demand difference of 2.9
        k = 1 + SUBSCALE_IDS.index(item)
        assert abs(m1[:, k].mean() - m2[:, k].mean()) < 1.5, item


def test_tlx_totals_of_one_person_correlate_as_documented(tlx_population):
    rho = np.corrcoef(tlx_population["kinesthetic"][:, 0], tlx_population["ar_assisted"][:, 0])[0, 1]
    assert 0.75 < rho < 0.95  # docs/cohort.md: about 0.88 (our assumption; the paper does not report it)


def test_default_calibration_gives_the_papers_pivot_and_validation_errors(tmp_path):
    proto = load_protocol()
    pivots, medians = [], []
    for seed in range(3):
        summary = run_simulated_calibration(tmp_path / f"{seed}.json", proto, np.random.default_rng(seed))
        pivots.append(summary["pivot"]["max_mm"])
        medians.append(summary["hand_eye"]["validation"]["median_mm"])
        assert summary["hand_eye"]["accepted"]
    # paper Sec. IV-A: pivot maximum error 0.384 mm; validation median 1.93 +- 0.34 mm at 8 positions
    assert 0.25 < np.mean(pivots) < 0.55
    assert 1.3 < np.mean(medians) < 2.5


def test_a_repeated_simulated_calibration_is_a_new_recording(tmp_path):
    """A rejected calibration is repeated by recording again: new noise, not the same numbers three
    times (which aborted a session whose first validation came out at 2.53 mm against 2.5 mm)."""
    from study.data.layout import Participant
    from study.protocol import load_protocol
    from study.session.providers import CalibrationRequest
    from study.sim.study import SimulatedStudy

    protocol = load_protocol()
    person = Participant("sub-01", 27, "f", "right", True, ("M1", "M2"), synthetic=True)
    request = CalibrationRequest(tmp_path, person, protocol, tmp_path / "calibration.json")

    def median(summary):
        return summary["sections"]["hand_eye"]["validation_median_mm"]

    study = SimulatedStudy(protocol, seed=0)
    first, second = median(study.calibrate(request)), median(study.calibrate(request))
    assert first != second
    assert median(SimulatedStudy(protocol, seed=0).calibrate(request)) == first  # attempt 1 keeps its seed
