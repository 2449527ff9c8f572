"""The per-cycle trace of a closed-loop run, shared by the offline simulator and the real-time loop.

Pure: one row per control cycle in a numpy buffer taken up front, turned into a
:class:`~spray_hil.metrics.RunTrace` at the end. Both loops fill it in the same
order (pose, reference, voltages, currents, sliding variables, motor speeds), so
their metrics are computed by the same code from the same columns.
"""

from __future__ import annotations

import numpy as np

from spray_hil.metrics import RunTrace


class TraceRecorder:
    """One row per control cycle in a buffer allocated up front (no growth during a run)."""

    _COLUMNS = 16

    def __init__(self, n: int) -> None:
        # filled now, not lazily mapped: memory is taken at the start of a run and stays flat
        self._buf = np.full((max(n, 1), self._COLUMNS), np.nan)
        self.n = 0

    def add(
        self, t_s: float, pose: tuple[float, float, float], ref: tuple[float, float, float], path_m: float,
        u: tuple[float, float], i: tuple[float, float], s: tuple[float, float], w: tuple[float, float],
    ) -> None:
        k = self.n
        if k == self._buf.shape[0]:  # a caller that undercounted: grow once by doubling
            self._buf = np.concatenate([self._buf, np.empty_like(self._buf)])
        self._buf[k] = (t_s, *pose, *ref, path_m, *u, *i, *s, *w)
        self.n = k + 1

    def trace(self) -> RunTrace:
        a = self._buf[: self.n]
        return RunTrace(a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7], a[:, 8:10], a[:, 10:12], a[:, 12:14], a[:, 14:16])
