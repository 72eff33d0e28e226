"""A model of how a simulated participant answers the NASA-TLX after a modality.

**Ratings.**  For subscale i after modality m a person puts a mark at

    mark_i = mu[m][i] + b + d_i + e_i,   clipped to [0, 100],

where ``mu`` is the population mean of the modality (:data:`DEFAULT_RATING_MEANS`), ``b`` the
person's overall level (some people rate everything higher, sd ``level_sd``), ``d_i`` their own
view of subscale i (sd ``subscale_sd``, fixed per person, shared by both modalities) and ``e_i`` the
noise of one answer (sd ``answer_sd``).  The mark is scored like a pencil mark (the next tick up,
:func:`study.questionnaires.round_to_tick`).

**Weights.**  Each person has an importance per subscale, the modality's population importance
(:data:`DEFAULT_IMPORTANCE`) plus a personal offset (sd ``importance_sd``) plus the rating they
just gave (on a 0-1 scale: what felt heavy also feels important).  A pair (a, b) is answered with a
Bradley-Terry choice, P(a) = 1 / (1 + exp(-(I_a - I_b) / ``choice_temperature``)).

**Calibration to the paper.**  The defaults are fitted (by simulation, ``docs/cohort.md``) so that
10-person studies reproduce Fu et al., Sec. IV-C: weighted-TLX totals 32.14 +- 4.39 (M1) and
26.98 +- 4.75 (M2), physical demand's adjusted score (w r / 15) 7.30 +- 1.53 and 4.37 +- 1.56,
mental demand a little higher in M2, the other subscales similar.  The paper's small spread of the
physical-demand score fixes most of the rest: its weight must be nearly the same for everyone
(consistent pairwise choices, a small ``choice_temperature``), and its rating can vary little
(small ``subscale_sd`` and ``answer_sd``), so the spread of the totals comes mostly from the
person's ``level``, shared by both modalities.  The totals of one person in M1 and M2 therefore
correlate strongly (about 0.88 across people); the paper does not report this correlation, it is
our assumption, and it is what gives the paired signed-rank test its power.  The answers do not
depend on how the simulated demonstrations went.  Everything this model answers is synthetic.

**Shared control (M3, issue #20; no data: our assumption).**  After the shared-control condition
(name ``shared_control``) the robot does the motion and the person only corrects it, so the mean
physical demand is well below M1's (the arm is not hand-guided: 10 instead of 24) and effort a
little lower; watching the robot and deciding where to correct adds mental demand (M1's + 6) and
some temporal demand (the robot sets the pace, though a hold can stop it).  Physical demand weighs
less in the comparisons, mental demand more.  Each number is M1's shifted by a stated amount
(:data:`SHARED_CONTROL_SHIFT`), so the assumption is in one place.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from study.questionnaires.tlx import SUBSCALE_IDS, TlxForm

__all__ = [
    "DEFAULT_ANSWER_SD",
    "DEFAULT_CHOICE_TEMPERATURE",
    "DEFAULT_IMPORTANCE",
    "DEFAULT_IMPORTANCE_SD",
    "DEFAULT_LEVEL_SD",
    "DEFAULT_RATING_MEANS",
    "DEFAULT_SUBSCALE_SD",
    "SHARED_CONTROL_SHIFT",
    "TlxPerson",
    "answer_tlx",
]

#: population mean mark (0-100) per modality *name* and subscale
DEFAULT_RATING_MEANS: dict[str, dict[str, float]] = {
    "kinesthetic": {"MD": 29.2, "PD": 24.0, "TD": 35.2, "PE": 29.4, "EF": 34.3, "FR": 30.5},
    "ar_assisted": {"MD": 20.6, "PD": 21.5, "TD": 13.0, "PE": 21.0, "EF": 33.5, "FR": 27.0},
}
#: population importance (log-odds scale) per modality name and subscale
DEFAULT_IMPORTANCE: dict[str, dict[str, float]] = {
    "kinesthetic": {"MD": 0.3, "PD": 0.9, "TD": -1.1, "PE": -0.3, "EF": 1.1, "FR": -0.9},
    "ar_assisted": {"MD": 1.07, "PD": 0.17, "TD": -0.93, "PE": -0.03, "EF": 0.87, "FR": -1.13},
}
#: the shared-control condition's mean marks and importances: M1's (kinesthetic) shifted by these
SHARED_CONTROL_SHIFT: dict[str, dict[str, float]] = {
    "rating": {"MD": 6.0, "PD": -14.0, "TD": -5.0, "PE": 0.0, "EF": -6.0, "FR": 0.0},
    "importance": {"MD": 0.5, "PD": -0.6, "TD": 0.0, "PE": 0.0, "EF": 0.0, "FR": 0.0},
}
DEFAULT_RATING_MEANS["shared_control"] = {
    i: DEFAULT_RATING_MEANS["kinesthetic"][i] + SHARED_CONTROL_SHIFT["rating"][i] for i in SUBSCALE_IDS
}
DEFAULT_IMPORTANCE["shared_control"] = {
    i: DEFAULT_IMPORTANCE["kinesthetic"][i] + SHARED_CONTROL_SHIFT["importance"][i] for i in SUBSCALE_IDS
}

#: sd of a person's overall level (0-100 scale), of their own view of one subscale, and of their
#: offset of one subscale's importance (log-odds); the noise of one mark; the choice temperature
DEFAULT_LEVEL_SD = 4.2
DEFAULT_SUBSCALE_SD = 2.0
DEFAULT_IMPORTANCE_SD = 0.15
DEFAULT_ANSWER_SD = 2.5
DEFAULT_CHOICE_TEMPERATURE = 0.2


@dataclass(frozen=True)
class TlxPerson:
    """One simulated person's way of answering the NASA-TLX.

    Attributes
    ----------
    level : float
        Overall offset of every mark (0-100 scale).
    subscale_offsets : dict
        Personal offset per subscale (0-100 scale).
    importance_offsets : dict
        Personal offset of each subscale's importance (log-odds scale).
    answer_sd : float
        Noise of one mark (0-100 scale).
    choice_temperature : float
        Bradley-Terry temperature of the pairwise choices (smaller: more consistent).
    """

    level: float = 0.0
    subscale_offsets: dict[str, float] = field(default_factory=lambda: {i: 0.0 for i in SUBSCALE_IDS})
    importance_offsets: dict[str, float] = field(default_factory=lambda: {i: 0.0 for i in SUBSCALE_IDS})
    answer_sd: float = DEFAULT_ANSWER_SD
    choice_temperature: float = DEFAULT_CHOICE_TEMPERATURE
    rating_means: Mapping[str, Mapping[str, float]] = field(default_factory=lambda: DEFAULT_RATING_MEANS)
    importance: Mapping[str, Mapping[str, float]] = field(default_factory=lambda: DEFAULT_IMPORTANCE)

    @classmethod
    def sample(
        cls,
        rng: np.random.Generator,
        *,
        level_sd: float = DEFAULT_LEVEL_SD,
        subscale_sd: float = DEFAULT_SUBSCALE_SD,
        importance_sd: float = DEFAULT_IMPORTANCE_SD,
    ) -> TlxPerson:
        """Draw a person (individual differences around the population)."""
        return cls(
            level=float(rng.normal(0.0, level_sd)),
            subscale_offsets={i: float(rng.normal(0.0, subscale_sd)) for i in SUBSCALE_IDS},
            importance_offsets={i: float(rng.normal(0.0, importance_sd)) for i in SUBSCALE_IDS},
        )

    def marks(self, modality_name: str, rng: np.random.Generator) -> dict[str, float]:
        """Raw mark positions (0-100) for one questionnaire after ``modality_name``."""
        means = self._table(self.rating_means, modality_name)
        return {
            i: float(
                np.clip(means[i] + self.level + self.subscale_offsets[i] + rng.normal(0.0, self.answer_sd), 0.0, 100.0)
            )
            for i in SUBSCALE_IDS
        }

    def importances(self, modality_name: str, ratings: Mapping[str, float]) -> dict[str, float]:
        base = self._table(self.importance, modality_name)
        return {i: base[i] + self.importance_offsets[i] + float(ratings[i]) / 100.0 for i in SUBSCALE_IDS}

    @staticmethod
    def _table(table: Mapping[str, Mapping[str, float]], modality_name: str) -> Mapping[str, float]:
        if modality_name not in table:
            raise ValueError(f"no simulated NASA-TLX answers for modality {modality_name!r}; known: {', '.join(table)}")
        return table[modality_name]


def answer_tlx(form: TlxForm, person: TlxPerson, modality_name: str, rng: np.random.Generator) -> None:
    """Fill in ``form`` as ``person`` would after ``modality_name`` (ratings, then the comparisons
    in the order presented)."""
    for item, mark in person.marks(modality_name, rng).items():
        form.set_rating(item, mark, snap=True)
    if form.variant == "weighted":
        ratings = {k: float(v) for k, v in form.ratings.items() if v is not None}
        imp = person.importances(modality_name, ratings)
        for c in form.comparisons:
            p_left = 1.0 / (1.0 + np.exp(-(imp[c.left] - imp[c.right]) / person.choice_temperature))
            form.choose(c.index, c.left if rng.random() < p_left else c.right)
