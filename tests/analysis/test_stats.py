"""Statistics against scipy and statsmodels directly, on fixed data with ties and zero differences."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.stats as sps
from hypothesis import given, settings
from hypothesis import strategies as st
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.power import TTestPower

from analysis.stats import (
    bootstrap_ci_rank_biserial_paired,
    bootstrap_ci_rank_biserial_unpaired,
    holm,
    mixed_model,
    p_value_floor,
    power_analysis,
    rank_biserial_paired,
    rank_biserial_unpaired,
    rank_sum,
    signed_rank,
    signed_rank_power,
    signed_rank_pvalues,
    signed_rank_sample_size,
    significance_stars,
)

# TLX-like totals of 10 participants, with ties inside and across groups (steps of 5 / 3 decimals)
M1 = np.array([35.0, 30.0, 30.0, 40.0, 25.0, 35.0, 30.0, 45.0, 35.0, 28.333])
M2 = np.array([30.0, 30.0, 25.0, 30.0, 25.0, 20.0, 35.0, 30.0, 25.0, 28.333])  # three zero differences


def test_rank_sum_p_equals_scipy_mannwhitneyu_with_ties():
    res = rank_sum(M1, M2)
    ref = sps.mannwhitneyu(M1, M2, alternative="two-sided", method="auto")
    assert res.p_value == ref.pvalue
    assert res.statistic == ref.statistic
    assert res.n == 20
    assert "tied" in res.note


def test_rank_sum_small_samples_without_ties_use_the_exact_distribution():
    x = np.array([1.1, 2.3, 3.7, 4.2])
    y = np.array([5.0, 6.1, 7.2, 0.5, 8.8])
    assert rank_sum(x, y).p_value == sps.mannwhitneyu(x, y, alternative="two-sided", method="auto").pvalue


def test_signed_rank_p_equals_scipy_wilcoxon_default_with_ties_and_zeros():
    res = signed_rank(M1, M2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = sps.wilcoxon(M1, M2)
    assert res.p_value == ref.pvalue
    assert res.statistic == ref.statistic
    assert res.n == 10
    assert "3 zero differences dropped" in res.note


def test_rank_biserial_unpaired_equals_probability_of_superiority_by_brute_force():
    # P(X > Y) - P(X < Y) over all pairs, ties count as neither
    gt = sum(a > b for a in M1 for b in M2)
    lt = sum(a < b for a in M1 for b in M2)
    assert rank_biserial_unpaired(M1, M2) == pytest.approx((gt - lt) / (len(M1) * len(M2)))
    assert rank_sum(M1, M2).effect_size == pytest.approx((gt - lt) / 100)


def test_rank_biserial_paired_by_hand():
    # d = [3, -1, 0, 2, 2]: zero dropped; |d| = 3, 1, 2, 2 -> ranks 4, 1, 2.5, 2.5
    x = np.array([5.0, 1.0, 4.0, 6.0, 3.0])
    y = np.array([2.0, 2.0, 4.0, 4.0, 1.0])
    w_plus, w_minus = 4 + 2.5 + 2.5, 1.0
    assert rank_biserial_paired(x, y) == pytest.approx((w_plus - w_minus) / (w_plus + w_minus))
    assert math.isnan(rank_biserial_paired(x, x))


def test_bootstrap_cis_are_seeded_and_match_a_loop_reference():
    lo1, hi1 = bootstrap_ci_rank_biserial_paired(M1, M2, n_boot=500, seed=7)
    assert (lo1, hi1) == bootstrap_ci_rank_biserial_paired(M1, M2, n_boot=500, seed=7)
    # independent loop: same resampling indices, effect size per resample with the scalar function
    rng = np.random.default_rng(7)
    idx = rng.integers(0, len(M1), size=(500, len(M1)))
    r = np.array([rank_biserial_paired(M1[i], M2[i]) for i in idx])
    r = r[np.isfinite(r)]
    assert (lo1, hi1) == pytest.approx(tuple(np.quantile(r, [0.025, 0.975])))
    rng = np.random.default_rng(3)
    ix = rng.integers(0, 10, size=(400, 10))
    iy = rng.integers(0, 10, size=(400, 10))
    ru = np.array([rank_biserial_unpaired(M1[a], M2[b]) for a, b in zip(ix, iy)])
    assert bootstrap_ci_rank_biserial_unpaired(M1, M2, n_boot=400, seed=3) == pytest.approx(
        tuple(np.quantile(ru, [0.025, 0.975]))
    )
    res = signed_rank(M1, M2, n_boot=500, seed=7)
    assert res.ci_low <= res.effect_size <= res.ci_high


def test_signed_rank_needs_pairs_and_reports_degenerate_cases():
    with pytest.raises(ValueError, match="paired"):
        signed_rank(M1, M2[:5])
    res = signed_rank(M1, M1)
    assert math.isnan(res.p_value) and "zero" in res.note
    # NaN pairs are dropped before the test (a participant without one modality)
    x = np.append(M1, np.nan)
    y = np.append(M2, 3.0)
    assert signed_rank(x, y).p_value == signed_rank(M1, M2).p_value
    assert math.isnan(rank_sum([], M2).p_value)


def test_holm_equals_statsmodels_and_keeps_nan_out_of_the_family():
    p = np.array([0.01, 0.04, 0.03, 0.5, 0.002, 0.2])
    np.testing.assert_allclose(holm(p), multipletests(p, method="holm")[1])
    p_nan = np.array([0.01, np.nan, 0.03])
    out = holm(p_nan)
    assert math.isnan(out[1])
    np.testing.assert_allclose(out[[0, 2]], multipletests([0.01, 0.03], method="holm")[1])


def test_holm_equals_statsmodels_to_the_bit():
    rng = np.random.default_rng(11)
    families = [np.array([0.3]), np.array([0.02, 0.02, 0.6, 0.02]), np.array([0.4, 0.9, 0.7])]  # ties; capped at 1
    families += [rng.uniform(0, 0.2, size=n) for n in (2, 6, 12, 40)]
    for p in families:
        np.testing.assert_array_equal(holm(p), multipletests(p, method="holm")[1])


def test_unpaired_bootstrap_over_many_blocks_equals_a_loop_reference_exactly():
    # thousands of distinct values: the resamples are counted in several blocks
    rng = np.random.default_rng(4)
    x = rng.lognormal(3.0, 0.2, 1500)
    y = np.round(rng.lognormal(3.1, 0.2, 1400), 2)  # ties within y and with x
    n_boot = 230
    rng = np.random.default_rng(9)
    ix = rng.integers(0, len(x), size=(n_boot, len(x)))
    iy = rng.integers(0, len(y), size=(n_boot, len(y)))
    ru = np.array([rank_biserial_unpaired(x[a], y[b]) for a, b in zip(ix, iy)])
    assert bootstrap_ci_rank_biserial_unpaired(x, y, n_boot=n_boot, seed=9) == tuple(np.quantile(ru, [0.025, 0.975]))


def test_significance_stars():
    assert [significance_stars(p) for p in (0.0005, 0.005, 0.03, 0.2, math.nan)] == ["***", "**", "*", "n.s.", ""]


def test_mixed_model_recovers_seeded_effects():
    rng = np.random.default_rng(42)
    rows = []
    for i in range(12):
        intercept = 100 + rng.normal(0, 8)
        for mod, effect in (("M1", 0.0), ("M2", -20.0)):
            for k in range(1, 7):
                rows.append((f"sub-{i:02d}", mod, k, intercept + effect - 1.5 * k + rng.normal(0, 2)))
    pid, mod, rep, val = zip(*rows)
    res = mixed_model("L_tra_mm", np.array(val), list(mod), np.array(rep), list(pid), reference="M1")
    terms = {t.term: t for t in res.terms}
    assert res.converged and res.n_obs == 144 and res.n_groups == 12
    assert terms["modality[T.M2]"].estimate == pytest.approx(-20.0, abs=1.5)
    assert terms["repetition"].estimate == pytest.approx(-1.5, abs=0.3)
    assert terms["modality[T.M2]"].ci_low < -20.0 < terms["modality[T.M2]"].ci_high
    assert res.group_var == pytest.approx(64, rel=0.8)


def test_mixed_model_fit_equals_statsmodels_own_to_the_bit():
    import pandas as pd
    import statsmodels.formula.api as smf

    from analysis.mixedlm import MixedLM

    rng = np.random.default_rng(7)
    n_groups, per = 40, 6
    df = pd.DataFrame(
        {
            "value": np.repeat(rng.normal(0, 3, n_groups), per) + rng.normal(0, 1, n_groups * per),
            "modality": ["M1", "M2"] * (n_groups * per // 2),
            "repetition": np.tile(np.arange(1.0, per + 1), n_groups),
            "participant": np.repeat([f"sub-{i:02d}" for i in range(n_groups)], per),
        }
    )
    formula = "value ~ C(modality) + repetition"
    ours = MixedLM.from_formula(formula, df, groups=df["participant"]).fit(reml=True)
    ref = smf.mixedlm(formula, df, groups=df["participant"]).fit(reml=True)
    for name in ("params", "bse", "pvalues"):
        np.testing.assert_array_equal(np.asarray(getattr(ours, name)), np.asarray(getattr(ref, name)))
    assert float(ours.cov_re.iloc[0, 0]) == float(ref.cov_re.iloc[0, 0])
    assert ours.scale == ref.scale


def test_mixed_model_failure_is_reported_not_raised():
    # too little data, and a degenerate one (constant values): no exception either way
    small = mixed_model("T_tot_s", np.array([1.0, 2.0]), ["M1", "M2"], np.array([1, 1]), ["sub-01", "sub-01"])
    assert not small.converged and "too little data" in small.note
    n = 24
    const = mixed_model(
        "T_tot_s", np.ones(n), ["M1", "M2"] * 12, np.tile([1, 2, 3], 8), [f"sub-{i % 4}" for i in range(n)]
    )
    assert isinstance(const.note, str)
    if not const.terms:
        assert not const.converged


def test_power_analysis_against_statsmodels_and_a_textbook_value():
    # paired t-test, d_z = 0.5, alpha 0.05 two-sided, power 0.8: 33.4 pairs (Cohen 1988; G*Power: 34)
    assert TTestPower().solve_power(effect_size=0.5, alpha=0.05, power=0.8) == pytest.approx(33.37, abs=0.05)
    rng = np.random.default_rng(0)
    x = rng.normal(10, 2, 15)
    y = x - 1.0 + rng.normal(0, 2, 15)
    d = x - y
    dz = d.mean() / d.std(ddof=1)
    res = power_analysis("tlx_raw", x, y)
    assert res.effect_dz == pytest.approx(dz)
    assert res.power_observed == pytest.approx(TTestPower().power(effect_size=abs(dz), nobs=15, alpha=0.05))
    assert res.n_t_test == pytest.approx(TTestPower().solve_power(effect_size=abs(dz), alpha=0.05, power=0.8))
    # the simulated exact signed-rank plan is near the t-test's divided by the ARE 3/pi (Lehmann 1975)
    assert res.n_signed_rank == pytest.approx(res.n_t_test * math.pi / 3, abs=3)
    huge = power_analysis("V_avg_mm_s", np.arange(10.0) + 100, np.arange(10.0) + 0.01 * np.sin(np.arange(10)))
    assert huge.power_observed == pytest.approx(1.0) and huge.n_t_test == 2.0
    # ... but the exact signed-rank test cannot reach p < 0.05 with fewer than 6 pairs (2/2**5 = 0.0625)
    assert huge.n_signed_rank == 6 and huge.power_signed_rank == 1.0
    assert "3 pairs" in power_analysis("x", [1.0, 2.0], [0.0, 1.0]).note


def test_vectorised_signed_rank_p_values_equal_scipy():
    rng = np.random.default_rng(5)
    for n in (3, 6, 10, 25, 50, 51, 80):
        d = rng.normal(0.4, 1.0, size=(30, n))
        ref = np.array([sps.wilcoxon(row).pvalue for row in d])
        np.testing.assert_allclose(signed_rank_pvalues(d), ref, rtol=1e-10)


def test_signed_rank_power_against_the_exact_null_and_a_hand_computed_floor():
    # under H0 the rejection rate is the exact test's size: the null mass of {p < 0.05}; for 10 pairs
    # P(W <= 8) = 25/1024 on each side (subsets of 1..10 with sum <= 8 counted by hand), size 0.0488
    counts = np.zeros(56)
    counts[0] = 1
    for k in range(1, 11):
        counts[k:] = counts[k:] + counts[:-k].copy()
    assert counts[:9].sum() == 25
    size = 2 * 25 / 1024
    sim = signed_rank_power(0.0, 10, n_sim=20000, seed=3)
    assert sim == pytest.approx(size, abs=4 * math.sqrt(size * (1 - size) / 20000))
    assert signed_rank_power(10.0, 5) == 0.0  # the floor: 2/2**5 = 0.0625 > 0.05 whatever the effect
    assert signed_rank_power(10.0, 6) == 1.0
    assert signed_rank_sample_size(0.0) == math.inf
    n_half = signed_rank_sample_size(0.5)
    assert signed_rank_power(0.5, int(n_half)) >= 0.8 > signed_rank_power(0.5, int(n_half) - 1)


def test_signed_rank_power_equals_scipy_on_direct_normal_draws():
    # the reference: the simulated studies as rng.normal draws them, each tested with scipy's wilcoxon
    for dz, n in ((0.3, 12), (0.3, 60), (1.2, 60), (0.05, 200)):
        d = np.random.default_rng(11).normal(loc=dz, scale=1.0, size=(300, n))
        ref = np.mean([sps.wilcoxon(row).pvalue < 0.05 for row in d])
        assert signed_rank_power(dz, n, n_sim=300, seed=11) == ref
        assert signed_rank_power(dz, n, n_sim=300, seed=11) == ref  # again, from the draws kept


def test_exact_floors_and_complete_separation():
    assert p_value_floor("signed_rank", 10) == pytest.approx(2 / 2**10)  # 0.00195: *** unreachable
    assert p_value_floor("signed_rank", 11) == pytest.approx(2 / 2**11)
    assert p_value_floor("rank_sum", 5, 5) == pytest.approx(2 / math.comb(10, 5))  # scipy exact below 8
    # ten perfectly separated pairs: p is the floor, the effect +1, and no CI but a stated bound
    x = np.arange(10.0) + 10.0 + np.linspace(0, 1, 10)
    y = np.arange(10.0)
    sr = signed_rank(x, y, n_boot=200)
    assert sr.p_value == pytest.approx(sr.p_floor) and sr.effect_size == 1.0 and sr.separation
    assert math.isnan(sr.ci_low) and math.isnan(sr.ci_high)
    assert "complete separation" in sr.note and f"{0.025**0.1:.2f}" in sr.note  # Clopper-Pearson 0.69
    rs = rank_sum(x + 100, y, n_boot=200)
    assert rs.separation and math.isnan(rs.ci_low) and rs.p_value == pytest.approx(rs.p_floor)
    mixed = signed_rank(y + np.array([1, -1] * 5) * 0.5 + 0.2, y, n_boot=200)
    assert not mixed.separation and np.isfinite(mixed.ci_low)
    with pytest.raises(ValueError, match="unknown test"):
        p_value_floor("t_test", 10)


small_ints = st.lists(st.integers(0, 6), min_size=3, max_size=14)  # many ties, like 0-100 TLX steps


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_tests_equal_scipy_on_random_tied_data(data):
    x = np.array(data.draw(small_ints), dtype=float)
    y = np.array(data.draw(st.lists(st.integers(0, 6), min_size=len(x), max_size=len(x))), dtype=float)
    ref_u = sps.mannwhitneyu(x, y, alternative="two-sided", method="auto")
    got = rank_sum(x, y, n_boot=200)
    assert got.p_value == pytest.approx(ref_u.pvalue, rel=1e-12, nan_ok=True)
    d = x - y
    if np.all(d == 0):
        assert math.isnan(signed_rank(x, y).p_value)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref_w = sps.wilcoxon(x, y)
        w_plus = sps.wilcoxon(x, y, alternative="greater").statistic  # W+ (scipy's one-sided statistic)
    got = signed_rank(x, y, n_boot=200)
    assert got.p_value == pytest.approx(ref_w.pvalue, rel=1e-12, nan_ok=True)
    n_nz = int(np.sum(d != 0))
    total = n_nz * (n_nz + 1) / 2
    assert got.effect_size == pytest.approx((2 * w_plus - total) / total)  # (W+ - W-) / (W+ + W-)


def test_power_between_subject_alternative_against_statsmodels():
    from statsmodels.stats.power import TTestIndPower

    x = np.array([32.0, 35.0, 28.0, 40.0, 30.0, 33.0, 36.0, 29.0])
    y = np.array([27.0, 30.0, 26.0, 33.0, 28.0, 25.0, 31.0, 27.0])
    d = (x.mean() - y.mean()) / math.sqrt((x.var(ddof=1) + y.var(ddof=1)) / 2)
    res = power_analysis("tlx_weighted", x, y)
    assert res.effect_d == pytest.approx(d)
    assert res.n_per_group_independent == pytest.approx(
        TTestIndPower().solve_power(effect_size=d, alpha=0.05, power=0.8)
    )
    assert res.n_per_group_independent > res.n_t_test  # the paired design needs fewer people here
