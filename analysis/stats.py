"""Statistics for the two-modality comparison (paper Sec. III-B3 and IV-B/C).

Pure numpy/scipy/statsmodels, no I/O.  Throughout, ``x`` is the first modality (M1, kinesthetic
teaching: the reference) and ``y`` the second (M2, AR-assisted).

Unit of analysis
----------------
Each participant performs both modalities (within-subject design).  For the demonstration metrics
(L_tra, T_tot, V_avg) the unit is the **participant**: each participant contributes the median of
their demonstrations in each modality.  TLX scores are one value per participant and modality
already.  The mixed model (:func:`mixed_model`) instead uses **every demonstration**, with a random
intercept per participant, so repetition (learning) effects are visible.

Tests
-----
* :func:`rank_sum` -- the paper's test, Wilcoxon rank-sum (Mann-Whitney U, two-sided); its p-value
  is ``scipy.stats.mannwhitneyu(x, y, alternative="two-sided", method="auto")``.  It ignores the
  pairing and is reported for comparison with the paper.
* :func:`signed_rank` -- the primary test for the paired design, Wilcoxon signed-rank on the
  per-participant pairs; its p-value is ``scipy.stats.wilcoxon(x, y)`` with default arguments
  (zero differences dropped, no continuity correction, exact or normal approximation by n).
* Effect sizes: rank-biserial correlations (Kerby 2014), positive when ``x`` (M1) tends to be larger
  than ``y`` (M2), each with a seeded percentile-bootstrap 95 % CI.
* :func:`holm` -- Holm's step-down correction within a family (statsmodels ``multipletests``' values).
* :func:`power_analysis` -- sample size for a follow-up study from the observed effect.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy import stats as sps

__all__ = [
    "MixedModelResult",
    "MixedModelTerm",
    "PowerResult",
    "TestResult",
    "bootstrap_ci_rank_biserial_paired",
    "bootstrap_ci_rank_biserial_unpaired",
    "holm",
    "mixed_model",
    "p_value_floor",
    "power_analysis",
    "separation_note",
    "signed_rank_power",
    "signed_rank_pvalues",
    "signed_rank_sample_size",
    "rank_biserial_paired",
    "rank_biserial_unpaired",
    "rank_sum",
    "signed_rank",
    "significance_stars",
]

log = logging.getLogger(__name__)

DEFAULT_BOOTSTRAP = 2000
DEFAULT_SEED = 0
#: Cells of one block of resample counts in the unpaired bootstrap (about 2 MB of int64).
_BLOCK_CELLS = 2**18


@dataclass(frozen=True)
class TestResult:
    """One test of one metric.

    Attributes
    ----------
    test : str
        ``rank_sum`` or ``signed_rank``.
    n : int
        Observations used: ``len(x) + len(y)`` for the rank-sum test, the number of pairs for the
        signed-rank test (pairs with zero difference included; scipy drops them internally).
    statistic : float
        scipy's statistic: U of ``x`` (rank-sum); min(W+, W-) (signed-rank, two-sided).
    p_value : float
    effect_size : float
        Rank-biserial correlation in [-1, 1]; positive when ``x`` tends to exceed ``y``.
    ci_low, ci_high : float
        Percentile-bootstrap 95 % CI of the effect size (NaN when it cannot be computed).
    note : str
        Why a value is NaN, or other caveats (ties, all differences zero, ...).
    p_floor : float
        The smallest p-value this test can give with these sample sizes (:func:`p_value_floor`):
        ``2 / 2**n`` for the exact signed-rank test with n non-zero pairs, 0.00195 at n = 10.
    separation : bool
        Complete separation: every pair (signed-rank) or every value pair (rank-sum) favours the
        same modality, so the effect size is +-1 and its bootstrap CI degenerates to one point;
        the CI is then NaN and ``note`` says so (:func:`separation_note`).
    """

    test: str
    n: int
    statistic: float
    p_value: float
    effect_size: float
    ci_low: float
    ci_high: float
    note: str = ""
    p_floor: float = math.nan
    separation: bool = False


def _clean(values: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(values, dtype=float).ravel()
    finite: np.ndarray = v[np.isfinite(v)]
    return finite


def rank_biserial_unpaired(x: np.ndarray, y: np.ndarray) -> float:
    """Rank-biserial correlation of two independent samples: ``2 U_x / (n_x n_y) - 1``.

    Equals P(X > Y) - P(X < Y) with ties counted half (midranks), i.e. Cliff's delta.

    Parameters
    ----------
    x : array-like, shape (n_x,)
    y : array-like, shape (n_y,)
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if len(x) == 0 or len(y) == 0:
        raise ValueError("rank_biserial_unpaired: both samples need at least one value")
    ranks = sps.rankdata(np.concatenate([x, y]))
    u_x = ranks[: len(x)].sum() - len(x) * (len(x) + 1) / 2.0
    return float(2.0 * u_x / (len(x) * len(y)) - 1.0)


def rank_biserial_paired(x: np.ndarray, y: np.ndarray) -> float:
    """Matched-pairs rank-biserial correlation ``(W+ - W-) / (W+ + W-)``.

    ``d = x - y``; zero differences are dropped (as ``scipy.stats.wilcoxon``'s default
    ``zero_method="wilcox"``); the absolute differences are ranked with midranks.

    Parameters
    ----------
    x, y : array-like, shape (n,)
        Paired values (row i of both is participant i).

    Returns
    -------
    float
        NaN when every difference is zero.
    """
    d = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
    d = d[d != 0]
    if d.size == 0:
        return math.nan
    r = sps.rankdata(np.abs(d))
    w_plus = r[d > 0].sum()
    w_minus = r[d < 0].sum()
    return float((w_plus - w_minus) / (w_plus + w_minus))


def _counts(index: np.ndarray, n_values: int) -> np.ndarray:
    """Per resample (row of ``index``), how often each of ``n_values`` values was drawn: (B, n_values) integers."""
    n_boot = index.shape[0]
    flat = (index + n_values * np.arange(n_boot)[:, None]).ravel()
    return np.bincount(flat, minlength=n_boot * n_values).reshape(n_boot, n_values)


def bootstrap_ci_rank_biserial_unpaired(
    x: np.ndarray, y: np.ndarray, *, n_boot: int = DEFAULT_BOOTSTRAP, seed: int = DEFAULT_SEED, level: float = 0.95
) -> tuple[float, float]:
    """Percentile-bootstrap CI of :func:`rank_biserial_unpaired`, resampling x and y independently.

    Each resample of y is summarised by how often it drew each distinct value, so the y below each
    drawn x are a cumulative sum over the sorted distinct values: O(n_boot * n) instead of a sort
    per resample.  U is summed in whole numbers (twice U, ties counting one), exact in any order.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    nx, ny = len(x), len(y)
    if nx < 2 or ny < 2:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    idx_x = rng.integers(0, nx, size=(n_boot, nx))
    idx_y = rng.integers(0, ny, size=(n_boot, ny))
    values = np.unique(np.concatenate([x, y]))
    m = len(values)
    code_x = np.searchsorted(values, x)[idx_x]
    code_y = np.searchsorted(values, y)[idx_y]
    twice_u = np.empty(n_boot, dtype=np.int64)
    block = max(1, _BLOCK_CELLS // m)  # resamples at a time: their (block, m) counts stay in cache
    for a in range(0, n_boot, block):
        cy = _counts(code_y[a : a + block], m)
        twice_below = 2 * np.cumsum(cy, axis=1) - cy  # 2 x (drawn y strictly below) + drawn y equal
        twice_u[a : a + block] = np.take_along_axis(twice_below, code_x[a : a + block], axis=1).sum(axis=1)
    r = twice_u / (nx * ny) - 1.0  # 2 U / (nx ny) - 1
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(r, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def bootstrap_ci_rank_biserial_paired(
    x: np.ndarray, y: np.ndarray, *, n_boot: int = DEFAULT_BOOTSTRAP, seed: int = DEFAULT_SEED, level: float = 0.95
) -> tuple[float, float]:
    """Percentile-bootstrap CI of :func:`rank_biserial_paired`, resampling participants (pairs).

    Zero differences are dropped within each resample (as the test does); resamples in which every
    difference is zero have no effect size and are left out.  Midranks come from counts per distinct
    |d| (cumulative sums), O(n_boot * n).
    """
    d = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
    n = len(d)
    if n < 2 or np.all(d == 0):
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(n_boot, n))
    values = np.unique(np.abs(d[d != 0]))
    m = len(values)
    where = np.searchsorted(values, np.abs(d))
    where[d == 0] = m  # zeros go to an extra slot that is ignored
    code_pos = np.where(d > 0, where, m)
    code_neg = np.where(d < 0, where, m)
    pos = _counts(code_pos[idx], m + 1)[:, :m]
    neg = _counts(code_neg[idx], m + 1)[:, :m]
    c = pos + neg
    midrank = np.cumsum(c, axis=1) - c + (c + 1.0) / 2.0
    w_plus = np.sum(pos * midrank, axis=1)
    w_minus = np.sum(neg * midrank, axis=1)
    total = w_plus + w_minus
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (w_plus - w_minus) / total
    r = r[total > 0]
    if r.size == 0:
        return math.nan, math.nan
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(r, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def p_value_floor(test: str, n_x: int, n_y: int | None = None) -> float:
    """The smallest two-sided p-value ``test`` can give for these sample sizes.

    It is the test's p-value at complete separation, computed with the same scipy call and method
    choice as the test itself, so it is exact for whatever scipy does at these sizes: for the
    signed-rank test with ``n_x`` non-zero pairs (exact distribution up to 50 pairs) it is
    ``2 / 2**n_x`` (0.00195 for 10 pairs: a p < 0.001 is unreachable below 11 pairs); for the
    rank-sum test it is ``2 / C(n_x + n_y, n_x)`` where scipy computes it exactly (both samples
    under 8) and the normal approximation's value otherwise.

    Parameters
    ----------
    test : {"signed_rank", "rank_sum"}
    n_x : int
        Pairs (signed-rank, zero differences already dropped) or size of the first sample.
    n_y : int, optional
        Size of the second sample (rank-sum).
    """
    if test == "signed_rank":
        if n_x < 1:
            return math.nan
        return float(sps.wilcoxon(np.arange(1.0, n_x + 1.0)).pvalue)
    if test == "rank_sum":
        if n_x < 1 or not n_y:
            return math.nan
        x = np.arange(float(n_x))
        return float(sps.mannwhitneyu(x, x.max() + 1.0 + np.arange(float(n_y)), alternative="two-sided").pvalue)
    raise ValueError(f"p_value_floor: unknown test {test!r} (signed_rank or rank_sum)")


def separation_note(test: str, n: int) -> str:
    """What a complete separation means for the effect size's interval (one sentence)."""
    who = (
        "every participant's pair"
        if test == "signed_rank"
        else "every value of one modality against every value of the other"
    )
    bound = (
        f"; with {n} of {n} pairs in one direction the share of such people is at least "
        f"{0.025 ** (1.0 / n):.2f} (one-sided 97.5 % Clopper-Pearson bound)"
        if test == "signed_rank" and n > 0
        else ""
    )
    return (
        f"complete separation ({who} favours the same modality): the effect size is at its bound "
        f"and the bootstrap interval degenerates to a point, so no CI is given{bound}"
    )


def rank_sum(x: np.ndarray, y: np.ndarray, *, n_boot: int = DEFAULT_BOOTSTRAP, seed: int = DEFAULT_SEED) -> TestResult:
    """Wilcoxon rank-sum test (two-sided), the paper's test.

    Parameters
    ----------
    x : array-like, shape (n_x,)
        Values of the first modality (M1); NaN values are dropped.
    y : array-like, shape (n_y,)
        Values of the second modality (M2).

    Returns
    -------
    TestResult
        ``p_value`` is ``scipy.stats.mannwhitneyu(x, y, alternative="two-sided", method="auto")``.
    """
    x = _clean(x, "x")
    y = _clean(y, "y")
    n = len(x) + len(y)
    if len(x) < 1 or len(y) < 1:
        return TestResult(
            "rank_sum", n, math.nan, math.nan, math.nan, math.nan, math.nan, "needs at least one value per modality"
        )
    res = sps.mannwhitneyu(x, y, alternative="two-sided", method="auto")
    es = rank_biserial_unpaired(x, y)
    lo, hi = bootstrap_ci_rank_biserial_unpaired(x, y, n_boot=n_boot, seed=seed)
    n_ties = len(np.concatenate([x, y])) - len(np.unique(np.concatenate([x, y])))
    notes = [f"{n_ties} tied values"] if n_ties else []
    separated = abs(es) == 1.0 and min(len(x), len(y)) >= 2
    if separated:
        lo = hi = math.nan
        notes.append(separation_note("rank_sum", n))
    floor = p_value_floor("rank_sum", len(x), len(y))
    return TestResult(
        "rank_sum", n, float(res.statistic), float(res.pvalue), es, lo, hi, "; ".join(notes), floor, separated
    )


def signed_rank(
    x: np.ndarray, y: np.ndarray, *, n_boot: int = DEFAULT_BOOTSTRAP, seed: int = DEFAULT_SEED
) -> TestResult:
    """Wilcoxon signed-rank test on paired values, the primary test of the within-subject design.

    Parameters
    ----------
    x, y : array-like, shape (n,)
        Per-participant values of M1 and M2, row i of both being participant i.  Pairs with a NaN
        on either side are dropped.

    Returns
    -------
    TestResult
        ``p_value`` is ``scipy.stats.wilcoxon(x, y)`` (default arguments).
    """
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.shape != y.shape:
        raise ValueError(f"signed_rank: x and y must be paired (same length), got {len(x)} and {len(y)}")
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    n = len(x)
    d = x - y
    if n < 1:
        return TestResult("signed_rank", n, math.nan, math.nan, math.nan, math.nan, math.nan, "no complete pairs")
    if np.all(d == 0):
        return TestResult(
            "signed_rank", n, math.nan, math.nan, math.nan, math.nan, math.nan, "every paired difference is zero"
        )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = sps.wilcoxon(x, y)
    es = rank_biserial_paired(x, y)
    lo, hi = bootstrap_ci_rank_biserial_paired(x, y, n_boot=n_boot, seed=seed)
    notes = []
    n_zero = int(np.sum(d == 0))
    if n_zero:
        notes.append(f"{n_zero} zero differences dropped")
    absd = np.abs(d[d != 0])
    n_ties = len(absd) - len(np.unique(absd))
    if n_ties:
        notes.append(f"{n_ties} tied |differences|")
    notes.extend(str(w.message) for w in caught)
    separated = abs(es) == 1.0 and len(absd) >= 2
    if separated:
        lo = hi = math.nan
        notes.append(separation_note("signed_rank", len(absd)))
    floor = p_value_floor("signed_rank", len(absd))
    return TestResult(
        "signed_rank", n, float(res.statistic), float(res.pvalue), es, lo, hi, "; ".join(notes), floor, separated
    )


def holm(p_values: list[float] | np.ndarray, alpha: float = 0.05) -> np.ndarray:
    """Holm-corrected p-values of one family, as statsmodels ``multipletests(method="holm")`` gives them.

    NaN entries (tests that could not run) stay NaN and are not counted in the family.  The steps
    are statsmodels' (sort, ``p_(i) * (m - i)``, running maximum, capped at 1), so the values are
    the same to the bit (tested); statsmodels' function also runs a full garbage collection on
    every call, which in a report of many participants cost more than the tests.

    Parameters
    ----------
    p_values : array-like, shape (m,)
    alpha : float
        The family's level; the corrected p-values do not depend on it.

    Returns
    -------
    ndarray, shape (m,)
    """
    p = np.asarray(p_values, dtype=float)
    out = np.full(p.shape, math.nan)
    ok = np.isfinite(p)
    if ok.any():
        family = p[ok]
        order = np.argsort(family)
        corrected = np.maximum.accumulate(family[order] * np.arange(len(family), 0, -1))
        corrected[corrected > 1] = 1
        unsorted = np.empty_like(corrected)
        unsorted[order] = corrected
        out[ok] = unsorted
    return out


def significance_stars(p: float) -> str:
    """The paper's marks: ``*`` p < 0.05, ``**`` p < 0.01, ``***`` p < 0.001, ``n.s.`` otherwise."""
    if not np.isfinite(p):
        return ""
    if p < 0.001:
        return "***"
    if p < 0.01:
        return "**"
    if p < 0.05:
        return "*"
    return "n.s."


@dataclass(frozen=True)
class MixedModelTerm:
    """One fixed effect of the mixed model (units of the metric)."""

    term: str
    estimate: float
    se: float
    ci_low: float
    ci_high: float
    p_value: float


@dataclass(frozen=True)
class MixedModelResult:
    """``metric ~ modality + repetition`` with a random intercept per participant.

    Attributes
    ----------
    metric : str
    n_obs, n_groups : int
    terms : list of MixedModelTerm
        Intercept, the modality contrast (``modality[T.<second>]``: second minus first) and the slope
        per repetition.
    group_var : float
        Variance of the random intercept.
    converged : bool
    note : str
        Warnings raised while fitting, or the error if it failed (then ``terms`` is empty).
    """

    metric: str
    n_obs: int
    n_groups: int
    terms: list[MixedModelTerm] = field(default_factory=list)
    group_var: float = math.nan
    converged: bool = False
    note: str = ""


def mixed_model(
    metric: str,
    values: np.ndarray,
    modality: list[str],
    repetition: np.ndarray,
    participant: list[str],
    reference: str | None = None,
) -> MixedModelResult:
    """Fit a linear mixed model over every demonstration (statsmodels ``mixedlm``, :mod:`analysis.mixedlm`).

    ``value ~ modality + repetition``, random intercept per participant, REML.  Never raises for a
    fit that fails: the failure is returned in ``note`` with ``converged=False``.

    Parameters
    ----------
    metric : str
        Name, for the result.
    values : array-like, shape (n,)
    modality : sequence of str, length n
    repetition : array-like, shape (n,)
        1-based demo number within the participant and modality.
    participant : sequence of str, length n
    reference : str, optional
        The reference modality (default: the first in sorted order).
    """
    import pandas as pd

    from analysis.mixedlm import MixedLM

    df = pd.DataFrame(
        {
            "value": np.asarray(values, dtype=float),
            "modality": list(modality),
            "repetition": np.asarray(repetition, dtype=float),
            "participant": list(participant),
        }
    )
    df = df[np.isfinite(df["value"])]
    n_obs, n_groups = len(df), df["participant"].nunique()
    levels = sorted(df["modality"].unique())
    if reference is not None and reference in levels:
        levels.remove(reference)
        levels.insert(0, reference)
    if len(levels) < 2 or n_groups < 2 or n_obs < 6:
        return MixedModelResult(
            metric,
            n_obs,
            n_groups,
            note=f"too little data to fit (observations {n_obs}, participants {n_groups}, modalities {len(levels)})",
        )
    formula = f"value ~ C(modality, Treatment(reference={levels[0]!r})) + repetition"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            fit = MixedLM.from_formula(formula, df, groups=df["participant"]).fit(reml=True)
        except Exception as exc:  # singular design, failed optimisation: report, do not crash
            log.warning("mixed model for %s failed: %s", metric, exc)
            return MixedModelResult(metric, n_obs, n_groups, note=f"fit failed: {type(exc).__name__}: {exc}")
    notes = sorted({str(w.message).splitlines()[0] for w in caught})
    ci = fit.conf_int()
    terms = []
    for name in fit.fe_params.index:
        label = name
        if name.startswith("C(modality"):
            label = "modality[T." + name.split("[T.")[-1].rstrip("]") + "]"
        terms.append(
            MixedModelTerm(
                term=label,
                estimate=float(fit.fe_params[name]),
                se=float(fit.bse_fe[name]),
                ci_low=float(ci.loc[name, 0]),
                ci_high=float(ci.loc[name, 1]),
                p_value=float(fit.pvalues[name]),
            )
        )
    group_var = float(np.asarray(fit.cov_re)[0, 0]) if np.size(fit.cov_re) else math.nan
    converged = bool(getattr(fit, "converged", True))
    return MixedModelResult(metric, n_obs, n_groups, terms, group_var, converged, "; ".join(notes))


def _signed_rank_null_cdf(n: int) -> np.ndarray:
    """P(W+ <= w) for w = 0..n(n+1)/2 under H0, no ties (counts of subsets of {1..n} by sum)."""
    counts = np.zeros(n * (n + 1) // 2 + 1)
    counts[0] = 1.0
    for k in range(1, n + 1):
        counts[k:] = counts[k:] + counts[:-k].copy()
    cdf: np.ndarray = np.cumsum(counts) / 2.0**n
    return cdf


def signed_rank_pvalues(d: np.ndarray) -> np.ndarray:
    """Two-sided Wilcoxon signed-rank p-values of many samples at once, one per row of ``d``.

    ``d`` (m, n) holds paired differences without zeros or ties (continuous data).  For n <= 50 the
    exact null distribution is used, as ``scipy.stats.wilcoxon`` does by default; above, the normal
    approximation without continuity correction (scipy's default there).  Equal to scipy's p-value
    row by row (tested), and vectorised so a power simulation takes milliseconds.
    """
    d = np.atleast_2d(np.asarray(d, dtype=float))
    m, n = d.shape
    # W+ sums the ranks of the positive differences: rank j + 1 for the j-th smallest |d|.  The
    # bits of a float >= 0 order as its value, so one sort of |d|'s bits shifted up by one, with the
    # sign in the freed lowest bit, gives each |d| its rank with its sign beside it (one pass, not
    # an argsort and a gather); the ranks are integers, summed exactly in any order.
    key = (np.abs(d).view(np.uint64) << np.uint64(1)) | (d > 0)
    key.sort(axis=1)
    w_plus = (key & np.uint64(1)).astype(float) @ np.arange(1.0, n + 1.0)
    total = n * (n + 1) / 2.0
    w = np.minimum(w_plus, total - w_plus)
    if n <= 50:
        cdf = _signed_rank_null_cdf(n)
        p = 2.0 * cdf[w.astype(int)]
    else:
        sd = math.sqrt(n * (n + 1) * (2 * n + 1) / 24.0)
        p = 2.0 * sps.norm.cdf((w - total / 2.0) / sd)
    out: np.ndarray = np.minimum(p, 1.0)
    return out


def signed_rank_power(dz: float, n: int, *, alpha: float = 0.05, n_sim: int = 4000, seed: int = DEFAULT_SEED) -> float:
    """Power of the two-sided Wilcoxon signed-rank test for ``n`` pairs, by simulation.

    The model: paired differences normal with standardised mean ``dz`` (Cohen's d_z), ``n_sim``
    simulated studies (seeded), each tested with :func:`signed_rank_pvalues` -- the same exact
    test the report's primary analysis uses, so its floor (no p below ``2 / 2**n``) is included:
    below 6 pairs the power at alpha 0.05 is 0.
    """
    if n < 1:
        return 0.0
    d = dz + _standard_normals(n_sim, n, seed)
    return float(np.mean(signed_rank_pvalues(d) < alpha))


@lru_cache(maxsize=16)
def _standard_normals(n_sim: int, n: int, seed: int) -> np.ndarray:
    """``default_rng(seed).standard_normal((n_sim, n))``, read-only and kept for the next metric.

    ``rng.normal(loc, 1.0, size)`` draws ``loc + 1.0 * z`` from the same stream, so ``dz + z`` is
    the same array to the bit; the power analysis asks for the same (n_sim, n, seed) for every
    metric (and its sample-size bisection visits the same n again and again).
    """
    z = np.random.default_rng(seed).standard_normal((n_sim, n))
    z.flags.writeable = False
    return z


def signed_rank_sample_size(
    dz: float, *, alpha: float = 0.05, power: float = 0.8, n_max: int = 200, n_sim: int = 4000, seed: int = DEFAULT_SEED
) -> float:
    """Smallest number of pairs whose simulated signed-rank power reaches ``power`` (:func:`signed_rank_power`).

    Bisection over n in [1, ``n_max``] with common random numbers (the same seed at every n);
    ``inf`` when even ``n_max`` pairs fall short (a vanishing effect).
    """
    if not np.isfinite(dz) or signed_rank_power(dz, n_max, alpha=alpha, n_sim=n_sim, seed=seed) < power:
        return math.inf
    lo, hi = 1, n_max  # power(lo) < target <= power(hi)
    if signed_rank_power(dz, lo, alpha=alpha, n_sim=n_sim, seed=seed) >= power:
        return float(lo)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if signed_rank_power(dz, mid, alpha=alpha, n_sim=n_sim, seed=seed) >= power:
            hi = mid
        else:
            lo = mid
    return float(hi)


@dataclass(frozen=True)
class PowerResult:
    """Planning a follow-up study from an observed paired effect.

    The model behind every figure: the paired differences ``d = x - y`` are normal with the
    observed mean and sd (effect d_z = mean / sd), two-sided tests at ``alpha``, participants
    independent.  The primary figure is for the primary test (the exact signed-rank test); the
    paired t-test and the between-subject t-test are there for comparison.

    Attributes
    ----------
    metric : str
    n_pairs : int
        Pairs observed.
    effect_dz : float
        Cohen's d_z = mean(d) / sd(d) of the paired differences ``d = x - y``.
    power_signed_rank : float
        Simulated power of the exact signed-rank test with ``n_pairs`` (:func:`signed_rank_power`).
    n_signed_rank : float
        Pairs for ``target_power`` with the signed-rank test (:func:`signed_rank_sample_size`;
        ``inf`` above 200 pairs).
    power_observed : float
        Power of a two-sided paired t-test with ``n_pairs`` at ``alpha`` for ``effect_dz``.
    n_t_test : float
        Pairs for ``target_power`` with the paired t-test (statsmodels ``TTestPower``).
    effect_d : float
        Cohen's d between the modalities (pooled sd), for a between-subject follow-up.
    n_per_group_independent : float
        Participants per group for ``target_power`` with an independent-samples t-test
        (statsmodels ``TTestIndPower``): what dropping the within-subject design would cost.
    note : str
    """

    metric: str
    n_pairs: int
    effect_dz: float
    power_observed: float
    n_t_test: float
    n_signed_rank: float
    effect_d: float = math.nan
    n_per_group_independent: float = math.nan
    note: str = ""
    power_signed_rank: float = math.nan


def power_analysis(
    metric: str, x: np.ndarray, y: np.ndarray, *, alpha: float = 0.05, target_power: float = 0.8
) -> PowerResult:
    """Power and follow-up sample size from per-participant pairs (model: :class:`PowerResult`).

    Parameters
    ----------
    metric : str
    x, y : array-like, shape (n,)
        Paired per-participant values (M1, M2).
    """
    from statsmodels.stats.power import TTestPower

    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    ok = np.isfinite(x) & np.isfinite(y)
    d = x[ok] - y[ok]
    n = len(d)
    if n < 3:
        return PowerResult(metric, n, math.nan, math.nan, math.nan, math.nan, note="needs at least 3 pairs")
    sd = float(np.std(d, ddof=1))
    if sd == 0:
        return PowerResult(
            metric, n, math.nan, math.nan, math.nan, math.nan, note="paired differences have zero spread"
        )
    dz = float(np.mean(d) / sd)
    analysis = TTestPower()
    notes: list[str] = []

    def power_at(nobs: float) -> float:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pw = float(analysis.power(effect_size=abs(dz), nobs=nobs, alpha=alpha, alternative="two-sided"))
        if not np.isfinite(pw):  # the noncentral t fails for very large effects: normal approximation
            pw = float(sps.norm.sf(sps.norm.isf(alpha / 2.0) - abs(dz) * math.sqrt(nobs)))
            if "normal approximation" not in " ".join(notes):
                notes.append("t-test power from the normal approximation (noncentral t overflowed)")
        return pw

    power = power_at(n)
    if power_at(2) >= target_power:
        n_t = 2.0
        notes.append(f"2 pairs already reach t-test power {target_power}")
    else:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                n_t = float(
                    analysis.solve_power(effect_size=abs(dz), alpha=alpha, power=target_power, alternative="two-sided")
                )
            if not np.isfinite(n_t):
                raise ValueError("no finite solution")
        except Exception as exc:  # vanishing effects have no finite solution
            n_t = math.nan
            notes.append(f"no t-test sample size found for power {target_power} ({exc})")
    power_sr = signed_rank_power(abs(dz), n, alpha=alpha)
    n_sr = signed_rank_sample_size(abs(dz), alpha=alpha, power=target_power)
    if not np.isfinite(n_sr):
        notes.append(f"the signed-rank test does not reach power {target_power} with 200 pairs")
    elif n_sr <= 6:
        notes.append("the exact signed-rank test needs at least 6 pairs to reach p < 0.05 at all")
    # between-subject alternative: Cohen's d with the pooled sd of the two modalities
    from statsmodels.stats.power import TTestIndPower

    pooled = math.sqrt((np.var(x[ok], ddof=1) + np.var(y[ok], ddof=1)) / 2.0)
    d_ind = float((np.mean(x[ok]) - np.mean(y[ok])) / pooled) if pooled > 0 else math.nan
    n_ind = math.nan
    if np.isfinite(d_ind) and d_ind != 0:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                n_ind = float(
                    TTestIndPower().solve_power(
                        effect_size=abs(d_ind), alpha=alpha, power=target_power, alternative="two-sided"
                    )
                )
        except Exception:  # no finite solution for vanishing or enormous effects
            n_ind = math.nan
        if not np.isfinite(n_ind):
            n_ind = math.nan
    return PowerResult(metric, n, dz, power, n_t, n_sr, d_ind, n_ind, "; ".join(notes), power_sr)
