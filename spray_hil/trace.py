"""The per-cycle trace of a closed-loop run, shared by the offline simulator and the real-time loop.

Pure: one row per control cycle in a numpy buffer taken up front, turned into a
:class:`~spray_hil.metrics.RunTrace` at the end. Both loops fill it in the same
order (pose, reference, path error, voltages, currents, sliding variables, motor
speeds), so their figures are drawn by the same code from the same columns.

:class:`TraceRecorder` keeps every row (the offline simulator: its runs are
bounded by ``scenario.duration_s``); :class:`TraceWindow` keeps only the last
``capacity`` rows in a ring (the real-time loop, which may run for a shift: its
figures show the last ``hil.loop.trace_window_s`` seconds, the MCAP file is the
full record, the metrics are streamed by :mod:`spray_hil.streaming`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from spray_hil.metrics import RunTrace

COLUMNS = 16  # t, pose (3), reference (3), path error, u (2), i (2), s (2), ω (2)


def _as_trace(a: np.ndarray) -> RunTrace:
    return RunTrace(a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7], a[:, 8:10], a[:, 10:12], a[:, 12:14], a[:, 14:16])


class TraceRecorder:
    """One row per control cycle in a buffer allocated up front (no growth during a run)."""

    _COLUMNS = COLUMNS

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
        return _as_trace(self._buf[: self.n])


class TraceWindow:
    """The last ``capacity`` rows of a run of any length, in a ring allocated up front.

    ``n`` counts every row added; :meth:`trace` returns the kept ones (at most
    ``capacity``, the latest) in time order.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"TraceWindow capacity must be >= 1, got {capacity}")
        # filled now, not lazily mapped: the ring is resident from the start, memory stays flat
        self._buf = np.full((capacity, COLUMNS), np.nan)
        self.n = 0

    @property
    def capacity(self) -> int:
        return int(self._buf.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self._buf.nbytes)

    @property
    def ring(self) -> NDArray[np.float64]:
        """The ring itself: row ``n % capacity`` is the next written (a batch kernel writes it, then sets ``n``)."""
        return self._buf

    def add(
        self, t_s: float, pose: tuple[float, float, float], ref: tuple[float, float, float], path_m: float,
        u: tuple[float, float], i: tuple[float, float], s: tuple[float, float], w: tuple[float, float],
    ) -> None:
        self._buf[self.n % self._buf.shape[0]] = (t_s, *pose, *ref, path_m, *u, *i, *s, *w)
        self.n += 1

    def trace(self) -> RunTrace:
        cap = self._buf.shape[0]
        if self.n <= cap:
            return _as_trace(self._buf[: self.n].copy())
        i = self.n % cap
        return _as_trace(np.concatenate([self._buf[i:], self._buf[:i]]))
