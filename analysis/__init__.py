"""Analysis of a study's data root: metrics (eqs. (16)-(17)), statistics, figures and the report.

Modules, lowest layer first: :mod:`analysis.metrics` and :mod:`analysis.stats` (pure maths),
:mod:`analysis.dataset` (reads the data layout), :mod:`analysis.results` (tables),
:mod:`analysis.figures` and :mod:`analysis.paper` (figures, the paper side by side) and
:mod:`analysis.report` (``study report``).  Nothing here imports Qt or pybullet.
See ``docs/analysis.md``.
"""
