"""statsmodels' linear mixed model, minus a repeated computation.

The optimiser of ``MixedLM.fit`` asks for the profile log-likelihood and for its score at the same
covariance parameters, and statsmodels computes the GLS fixed effects (a pass over every group) for
each of the two, then once more for the result.  :class:`MixedLM` keeps the last ones it computed,
keyed by the exact bits of the covariance parameters, so the second request is a look-up: the same
arrays, so the fit takes the same steps to the same estimates, to the bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from statsmodels.regression.mixed_linear_model import MixedLM as _StatsmodelsMixedLM


class MixedLM(_StatsmodelsMixedLM):  # type: ignore[misc]
    """``statsmodels.regression.mixed_linear_model.MixedLM`` remembering its last GLS fixed effects."""

    def get_fe_params(self, cov_re: Any, vcomp: Any, tol: float = 1e-10) -> tuple[np.ndarray, bool]:
        """statsmodels' ``get_fe_params``, computed once per distinct (cov_re, vcomp, tol)."""
        key = (np.asarray(cov_re, dtype=float).tobytes(), np.asarray(vcomp, dtype=float).tobytes(), tol)
        if getattr(self, "_fe_key", None) != key:
            self._fe_value = super().get_fe_params(cov_re, vcomp, tol)
            self._fe_key = key
        fe_params, singular = self._fe_value
        return fe_params.copy(), singular
