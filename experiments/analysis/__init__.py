"""Analysis of campaigns: discomfort questionnaire, optimisation space, statistics, report.

Pure functions on tables (:class:`pandas.DataFrame`); nothing here runs a simulation. The data
shapes are documented in ``docs/analysis.md``:

* :mod:`experiments.analysis.questionnaire`: the paper's Eq. 3 discomfort score, real answers
  from a CSV, and a *model* of virtual subjects' answers and preferences;
* :mod:`experiments.analysis.optspace`: Gaussian-process optimisation surfaces, the optimal
  assistance per payload, the exponential fit, ``optimization.json``;
* :mod:`experiments.analysis.stats`: pipeline accuracy, EMG reductions, mixed models, post-hoc
  tests, ``stats.json``;
* :mod:`experiments.analysis.report`: ``report.md`` and ``figures/*.png`` of a campaign folder.
"""

from exolift.errors import ExoliftError


class AnalysisError(ExoliftError):
    """Bad analysis input (a missing column, an answer out of range, too few samples)."""


__all__ = ["AnalysisError"]
