"""The Monte-Carlo robustness study: every controller on the same randomly drawn robots.

:mod:`~spray_hil.study.sampling` draws the samples (documented ranges,
:class:`~spray_hil.study.sampling.StudyRanges`), :mod:`~spray_hil.study.runs` runs one
sample through the compiled offline loop and judges it, :mod:`~spray_hil.study.execute`
spreads the samples over local processes or a Dask cluster, and
:mod:`~spray_hil.study.stats` reduces them to quantiles and failure rates
(docs/montecarlo.md). Every sample's draw and run depend only on (seed, sample index),
so the result does not depend on how many workers ran it, or where.
"""

from spray_hil.study.execute import StudyError, StudyResult, run_study
from spray_hil.study.runs import FailureRules, SampleOutcome
from spray_hil.study.sampling import Sample, StudyRanges, draw_sample
from spray_hil.study.stats import summarize

__all__ = [
    "FailureRules", "Sample", "SampleOutcome", "StudyError", "StudyRanges", "StudyResult", "draw_sample", "run_study",
    "summarize",
]
