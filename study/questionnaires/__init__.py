"""Questionnaires: NASA-TLX scoring (pure functions) and the form model the console renders."""

from study.questionnaires.errors import QuestionnaireError
from study.questionnaires.tlx import (
    PAIRS,
    SUBSCALES,
    TLX_FORMAT_VERSION,
    Comparison,
    Subscale,
    TlxForm,
    TlxScores,
    read_tlx_record,
    round_to_tick,
    score_tlx,
    tlx_equations,
    weights_from_comparisons,
)

__all__ = [
    "PAIRS",
    "SUBSCALES",
    "TLX_FORMAT_VERSION",
    "Comparison",
    "QuestionnaireError",
    "Subscale",
    "TlxForm",
    "TlxScores",
    "read_tlx_record",
    "round_to_tick",
    "score_tlx",
    "tlx_equations",
    "weights_from_comparisons",
]
