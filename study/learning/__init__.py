"""Learning the desired trajectory from demonstrations: GMM/GMR (paper Sec. II-D, eqs. 6--11).

Pure numerics (:mod:`~study.learning.gmm`, :mod:`~study.learning.gmr`, :mod:`~study.learning.timing`,
:mod:`~study.learning.trajectory`, and :mod:`~study.learning.adapt`, the via-point adaptation of shared
control) plus the model files and the per-participant pipeline (:mod:`~study.learning.store`) and plots
(:mod:`~study.learning.plot`, matplotlib imported lazily).
"""

from study.learning.adapt import GaussianTrajectory, condition_on_via_points, correlation_time_s
from study.learning.gmm import GaussianMixture, fit_gmm, n_parameters
from study.learning.gmr import gmr
from study.learning.timing import dtw_align, dtw_path, normalise_time
from study.learning.trajectory import LearnedTrajectory, learn_trajectory, select_components

__all__ = [
    "GaussianMixture",
    "GaussianTrajectory",
    "LearnedTrajectory",
    "condition_on_via_points",
    "correlation_time_s",
    "dtw_align",
    "dtw_path",
    "fit_gmm",
    "gmr",
    "learn_trajectory",
    "n_parameters",
    "normalise_time",
    "select_components",
]
