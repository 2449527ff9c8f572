"""Bounded-memory statistics of a run of any length: what a shift-long ``run`` reports.

Pure. The offline simulator keeps its exact trace and computes
:func:`spray_hil.metrics.compute_metrics` from it; the real-time loop, which may
run for hours (until SIGINT/SIGTERM), feeds the same quantities one cycle at a
time into fixed-size accumulators instead. Their memory does not depend on the
number of cycles (``nbytes`` says how much they hold; tests check it stays put).

:class:`StreamingMetrics` — the keys and definitions of
:func:`~spray_hil.metrics.compute_metrics` (see that module's docstring):

- settling times, final error, peak voltage and current, and the max position
  error after settling are exact (the same floats, up to ``math.hypot`` against
  ``np.hypot`` in the last bit);
- the RMS errors after settling and the control total variation are exact sums
  taken in another order: relative difference below 1e-9;
- "after settling" is the tail after the last sample at or above the tolerance,
  kept by resetting an accumulator at every such sample — exact. Only the
  fallback of a run that never settles, "the last half of the run", needs the
  past: it is summed from :data:`BLOCKS` fixed-size blocks whose size doubles as
  the run grows, so the half's start is exact up to ``BLOCKS`` cycles and within
  ``n / BLOCKS`` cycles of ``n // 2`` beyond (0.025 % of the run).

:class:`LogHistogram` — timing percentiles from log-spaced bins (the DDSketch
mapping): every reported percentile is within ``relative_error`` (1 %) of an
order statistic next to the exact one (``np.percentile`` interpolates between
the two neighbours); the max is exact.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from spray_hil.streaming_kernel import (
    BLOCK_SIZE,
    FINAL_POS,
    FULL,
    H_COUNT,
    H_MAX,
    N,
    OPEN_BLOCK,
    PATH_SETTLING,
    PEAK_I,
    PEAK_U,
    POS_SETTLING,
    T_FIRST,
    T_LAST,
    TAIL,
    TV,
    kernels,
    metrics_initial_state,
)

BLOCKS = 4096  # fallback "last half" blocks: exact up to this many cycles
DEFAULT_RELATIVE_ERROR = 0.01
# 1000 s in ns: any longer interval lands in the last bin (the max stays exact)
DEFAULT_MAX_NS = 10**12


class LogHistogram:
    """Non-negative values (ns) in log-spaced bins of relative width ``2·relative_error``.

    Bin 0 holds values below 1; bin i ≥ 1 holds (γ^(i−2), γ^(i−1)] with
    γ = (1 + α)/(1 − α), reported as 2γ^(i−1)/(γ + 1): within α of every value in it.
    :meth:`add_many` books a batch in one call (:func:`~spray_hil.streaming_kernel.histogram_add_many`).
    """

    def __init__(self, relative_error: float = DEFAULT_RELATIVE_ERROR, max_value: float = DEFAULT_MAX_NS) -> None:
        if not 0.0 < relative_error < 1.0 or max_value < 1.0:
            raise ValueError(f"LogHistogram needs 0 < relative_error < 1 and max_value >= 1, got {relative_error}, {max_value}")
        self.relative_error = relative_error
        self._gamma = (1.0 + relative_error) / (1.0 - relative_error)
        self._inv_log_gamma = 1.0 / math.log(self._gamma)
        # filled, not lazily mapped (np.zeros): resident from the start, like the trace window
        self._counts = np.full(int(math.ceil(math.log(max_value) * self._inv_log_gamma)) + 2, 0, dtype=np.int64)
        self._state = np.array([0.0, math.nan])  # count, max
        self._add_many = kernels()[1]

    @property
    def nbytes(self) -> int:
        return int(self._counts.nbytes)

    @property
    def count(self) -> int:
        return int(self._state[H_COUNT])

    @property
    def arrays(self) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """The bin counts and (count, max): the state a batch kernel books into (:mod:`spray_hil.streaming_kernel`)."""
        return self._counts, self._state

    @property
    def inv_log_gamma(self) -> float:
        return self._inv_log_gamma

    @property
    def max(self) -> float:
        return float(self._state[H_MAX])

    def add(self, value: float) -> None:
        self.add_many(np.array([value], dtype=np.float64))

    def add_many(self, values: NDArray[np.float64]) -> None:
        """Values in order (a contiguous float64 array), as :meth:`add` of each."""
        self._add_many(self._counts, self._state, values, self._inv_log_gamma)

    def _value(self, i: int) -> float:
        return 0.0 if i == 0 else 2.0 * self._gamma ** (i - 1) / (self._gamma + 1.0)

    def quantile(self, q: float) -> float:
        """The q-quantile (0 ≤ q ≤ 1) as the order statistic of rank ⌊q·(n − 1)⌋; NaN if empty."""
        count = self.count
        if count == 0:
            return math.nan
        rank = int(math.floor(q * (count - 1)))
        i = int(np.searchsorted(np.cumsum(self._counts), rank, side="right"))
        return min(self._value(i), self.max)

    def percentiles(self, scale: float = 1e-3) -> dict[str, float]:
        """p50, p99 and max, times ``scale`` (ns → µs by default): the keys of the loop's timing summary."""
        return {"p50": self.quantile(0.50) * scale, "p99": self.quantile(0.99) * scale, "max": self.max * scale}


def _rms(s: NDArray[np.float64], at: int) -> tuple[float, float, float, float]:
    """(rms position, max position, rms path, rms heading) of the tail of sums at ``s[at:at + TAIL]``; NaN if empty."""
    n = float(s[at])
    if n == 0.0:
        return math.nan, math.nan, math.nan, math.nan
    return math.sqrt(s[at + 1] / n), float(s[at + 2]), math.sqrt(s[at + 3] / n), math.sqrt(s[at + 4] / n)


class StreamingMetrics:
    """:func:`~spray_hil.metrics.compute_metrics` one cycle at a time, in fixed memory.

    The state is two arrays (:mod:`spray_hil.streaming_kernel`'s layout); :meth:`add_many` books a batch
    of cycles in one call, :meth:`add` one.
    """

    def __init__(self, tolerance_m: float, blocks: int = BLOCKS) -> None:
        self.tolerance_m = tolerance_m
        self._s = metrics_initial_state()
        # per-block sums over the whole run in at most ``blocks`` blocks (pairs merge when full)
        self._blocks = np.full((blocks, TAIL), 0.0)
        self._add_many = kernels()[0]

    @property
    def nbytes(self) -> int:
        return int(self._blocks.nbytes + self._s.nbytes)

    @property
    def n(self) -> int:
        return int(self._s[N])

    @property
    def arrays(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The state and the closed blocks: what a batch kernel books into (:mod:`spray_hil.streaming_kernel`)."""
        return self._s, self._blocks

    def add(self, t_s: float, pos_err_m: float, path_err_m: float, heading_err_rad: float,
            voltage_v: tuple[float, float], current_a: tuple[float, float]) -> None:
        """One cycle: its errors (position, path, wrapped heading), voltages sent and currents measured."""
        one = [np.array([v], dtype=np.float64) for v in (t_s, pos_err_m, path_err_m, heading_err_rad, *voltage_v, *current_a)]
        self.add_many(*one)

    def add_many(self, t_s: NDArray[np.float64], pos_err_m: NDArray[np.float64], path_err_m: NDArray[np.float64],
                 heading_err_rad: NDArray[np.float64], u_left_v: NDArray[np.float64], u_right_v: NDArray[np.float64],
                 i_left_a: NDArray[np.float64], i_right_a: NDArray[np.float64]) -> None:
        """Cycles in order (contiguous float64 arrays of one length), as :meth:`add` of each."""
        self._add_many(self._s, self._blocks, self.tolerance_m, t_s, pos_err_m, path_err_m, heading_err_rad,
                       u_left_v, u_right_v, i_left_a, i_right_a)

    def _settled_s(self, at: int) -> float | None:
        s = self._s
        return None if s[at + TAIL] != 0.0 else float(s[at + TAIL + 1])

    def _since(self, start: int) -> tuple[float, float, float, float]:
        """The fallback's sums from the block boundary nearest cycle ``start`` to the end, as :func:`_rms`."""
        s = self._s
        size, full = float(s[BLOCK_SIZE]), int(s[FULL])
        j = min(int(round(start / size)), full)
        b = self._blocks[j:full]
        o = OPEN_BLOCK
        tail = np.array([float(b[:, 0].sum()) + s[o], float(b[:, 1].sum()) + s[o + 1],
                         max(float(b[:, 2].max()) if b.size else -math.inf, float(s[o + 2])),
                         float(b[:, 3].sum()) + s[o + 3], float(b[:, 4].sum()) + s[o + 4]])
        return _rms(tail, 0)

    def result(self) -> dict[str, float | None]:
        """The keys of :func:`~spray_hil.metrics.compute_metrics`; {} before two cycles."""
        s = self._s
        if self.n < 2:
            return {}
        pos_settled, path_settled = self._settled_s(POS_SETTLING), self._settled_s(PATH_SETTLING)
        if pos_settled is not None:
            rms_pos, max_pos, rms_path, rms_head = _rms(s, POS_SETTLING)
        elif path_settled is not None:
            rms_pos, max_pos, rms_path, rms_head = _rms(s, PATH_SETTLING)
        else:
            rms_pos, max_pos, rms_path, rms_head = self._since(self.n // 2)
        duration = float(s[T_LAST] - s[T_FIRST])
        return {
            "settling_time_s": pos_settled,
            "path_settling_time_s": path_settled,
            "rms_position_error_m": rms_pos,
            "max_position_error_m": max_pos,
            "rms_path_error_m": rms_path,
            "rms_heading_error_rad": rms_head,
            "final_position_error_m": float(s[FINAL_POS]),
            "control_total_variation_v_per_s": float(s[TV]) / duration,
            "peak_voltage_v": float(s[PEAK_U]),
            "peak_current_a": float(s[PEAK_I]),
            "tolerance_m": self.tolerance_m,
        }


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [−π, π), as :func:`spray_hil.metrics.wrap` does elementwise."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
