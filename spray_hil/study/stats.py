"""Per-controller quantiles and failure rates of a study (docs/montecarlo.md).

Quantiles are numpy's linear-interpolation percentiles over every sample, failed or
not; a never-settled run has settling time +inf, so a quantile that reaches one is
+inf (``null`` in JSON, "never" in the table). NaN metrics (a non-finite run) count
as +inf for the same reason: a quantile never hides a failed run.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from spray_hil.study.runs import METRICS, SampleOutcome

QUANTILES = (("p50", 50.0), ("p95", 95.0), ("max", 100.0))
FAILURE_KINDS = ("never settles", "current limit held", "non-finite output")


def summarize(outcomes: Sequence[SampleOutcome], controller: str) -> dict[str, Any]:
    """{metric: {p50, p95, max}, failure_rate, failures: {kind: count}, samples} of one controller."""
    mine = sorted((o for o in outcomes if o.controller == controller), key=lambda o: o.index)
    out: dict[str, Any] = {"controller": controller, "samples": len(mine)}
    for metric in METRICS:
        values = np.array([getattr(o, metric) for o in mine], dtype=float)
        out[metric] = {name: quantile(values, q) for name, q in QUANTILES}
    failed = sum(1 for o in mine if o.failed)
    out["failure_rate"] = failed / len(mine) if mine else math.nan
    out["failures"] = {kind: sum(1 for o in mine if kind in o.failures) for kind in FAILURE_KINDS}
    return out


def quantile(values: np.ndarray, q: float) -> float:
    """Linear-interpolation percentile; +inf when it reaches a non-finite value (NaN counts as +inf)."""
    if values.size == 0:
        return math.nan
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return math.inf
    top = float(finite.max())
    # a stand-in above every finite value keeps numpy's interpolation from inf − inf = NaN
    v = float(np.percentile(np.where(np.isfinite(values), values, 2.0 * abs(top) + 1.0), q))
    return math.inf if v > top else v


def json_safe(value: Any) -> Any:
    """Non-finite floats as null (JSON has no inf)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value
