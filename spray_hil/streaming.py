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
from dataclasses import dataclass, field

import numpy as np

BLOCKS = 4096  # fallback "last half" blocks: exact up to this many cycles
DEFAULT_RELATIVE_ERROR = 0.01
# 1000 s in ns: any longer interval lands in the last bin (the max stays exact)
DEFAULT_MAX_NS = 10**12


class LogHistogram:
    """Non-negative values (ns) in log-spaced bins of relative width ``2·relative_error``.

    Bin 0 holds values below 1; bin i ≥ 1 holds (γ^(i−2), γ^(i−1)] with
    γ = (1 + α)/(1 − α), reported as 2γ^(i−1)/(γ + 1): within α of every value in it.
    """

    def __init__(self, relative_error: float = DEFAULT_RELATIVE_ERROR, max_value: float = DEFAULT_MAX_NS) -> None:
        if not 0.0 < relative_error < 1.0 or max_value < 1.0:
            raise ValueError(f"LogHistogram needs 0 < relative_error < 1 and max_value >= 1, got {relative_error}, {max_value}")
        self.relative_error = relative_error
        self._gamma = (1.0 + relative_error) / (1.0 - relative_error)
        self._inv_log_gamma = 1.0 / math.log(self._gamma)
        # filled, not lazily mapped (np.zeros): resident from the start, like the trace window
        self._counts = np.full(int(math.ceil(math.log(max_value) * self._inv_log_gamma)) + 2, 0, dtype=np.int64)
        self._last = self._counts.size - 1
        self.count = 0
        self.max: float = math.nan

    @property
    def nbytes(self) -> int:
        return int(self._counts.nbytes)

    def add(self, value: float) -> None:
        if value < 1.0:
            i = 0
        else:
            i = min(int(math.ceil(math.log(value) * self._inv_log_gamma)) + 1, self._last)
        self._counts[i] += 1
        self.count += 1
        if not value <= self.max:  # also the first value (max is NaN)
            self.max = float(value)

    def _value(self, i: int) -> float:
        return 0.0 if i == 0 else 2.0 * self._gamma ** (i - 1) / (self._gamma + 1.0)

    def quantile(self, q: float) -> float:
        """The q-quantile (0 ≤ q ≤ 1) as the order statistic of rank ⌊q·(n − 1)⌋; NaN if empty."""
        if self.count == 0:
            return math.nan
        rank = int(math.floor(q * (self.count - 1)))
        i = int(np.searchsorted(np.cumsum(self._counts), rank, side="right"))
        return min(self._value(i), self.max)

    def percentiles(self, scale: float = 1e-3) -> dict[str, float]:
        """p50, p99 and max, times ``scale`` (ns → µs by default): the keys of the loop's timing summary."""
        return {"p50": self.quantile(0.50) * scale, "p99": self.quantile(0.99) * scale, "max": self.max * scale}


@dataclass(slots=True)
class _Tail:
    """Sums over a stretch of cycles: position, path and heading error."""

    count: int = 0
    pos_sq: float = 0.0
    pos_max: float = -math.inf
    path_sq: float = 0.0
    head_sq: float = 0.0

    def add(self, pos: float, path: float, head: float) -> None:
        self.count += 1
        self.pos_sq += pos * pos
        if pos > self.pos_max:
            self.pos_max = pos
        self.path_sq += path * path
        self.head_sq += head * head

    def reset(self) -> None:
        self.count, self.pos_sq, self.pos_max, self.path_sq, self.head_sq = 0, 0.0, -math.inf, 0.0, 0.0

    def rms(self) -> tuple[float, float, float, float]:
        """(rms position, max position, rms path, rms heading); NaN if empty."""
        if self.count == 0:
            return math.nan, math.nan, math.nan, math.nan
        n = self.count
        return math.sqrt(self.pos_sq / n), self.pos_max, math.sqrt(self.path_sq / n), math.sqrt(self.head_sq / n)


@dataclass(slots=True)
class _Settling:
    """The tail after the last sample at or above the tolerance, and when it began."""

    tolerance: float
    tail: _Tail = field(default_factory=_Tail)
    pending: bool = True  # the latest sample was above (or none yet): the next one below starts the tail
    since_s: float = math.nan

    def add(self, error: float, t_s: float, pos: float, path: float, head: float) -> None:
        if error >= self.tolerance:
            self.tail.reset()
            self.pending = True
            return
        if self.pending:
            self.pending, self.since_s = False, t_s
        self.tail.add(pos, path, head)

    @property
    def settled_s(self) -> float | None:
        return None if self.pending else self.since_s


class _Blocks:
    """Per-block sums over the whole run in at most :data:`BLOCKS` blocks (pairs merge when full)."""

    # columns: count, Σpos², max pos, Σpath², Σhead²
    def __init__(self, blocks: int = BLOCKS) -> None:
        self._a = np.full((blocks, 5), 0.0)
        self._full = 0
        self.size = 1  # cycles per block
        self._open = _Tail()

    @property
    def nbytes(self) -> int:
        return int(self._a.nbytes)

    def add(self, pos: float, path: float, head: float) -> None:
        o = self._open
        o.add(pos, path, head)
        if o.count < self.size:
            return
        if self._full == self._a.shape[0]:
            self._merge()
        self._a[self._full] = (o.count, o.pos_sq, o.pos_max, o.path_sq, o.head_sq)
        self._full += 1
        o.reset()

    def _merge(self) -> None:
        a = self._a
        even, odd = a[0::2].copy(), a[1::2]
        merged = np.column_stack([even[:, 0] + odd[:, 0], even[:, 1] + odd[:, 1], np.maximum(even[:, 2], odd[:, 2]),
                                  even[:, 3] + odd[:, 3], even[:, 4] + odd[:, 4]])
        half = a.shape[0] // 2
        a[:half] = merged
        a[half:] = 0.0
        self._full = half
        self.size *= 2

    def since(self, start: int) -> _Tail:
        """Sums from the block boundary nearest cycle ``start`` to the end."""
        j = min(int(round(start / self.size)), self._full)
        b = self._a[j:self._full]
        o = self._open
        out = _Tail(int(b[:, 0].sum()) + o.count, float(b[:, 1].sum()) + o.pos_sq,
                    max(float(b[:, 2].max()) if b.size else -math.inf, o.pos_max),
                    float(b[:, 3].sum()) + o.path_sq, float(b[:, 4].sum()) + o.head_sq)
        return out


class StreamingMetrics:
    """:func:`~spray_hil.metrics.compute_metrics` one cycle at a time, in fixed memory."""

    def __init__(self, tolerance_m: float, blocks: int = BLOCKS) -> None:
        self.tolerance_m = tolerance_m
        self.n = 0
        self._t_first = self._t_last = math.nan
        self._final_pos = math.nan
        self._u_prev: tuple[float, float] | None = None
        self._tv = 0.0
        self._peak_u = self._peak_i = -math.inf
        self._pos = _Settling(tolerance_m)
        self._path = _Settling(tolerance_m)
        self._blocks = _Blocks(blocks)

    @property
    def nbytes(self) -> int:
        return self._blocks.nbytes

    def add(self, t_s: float, pos_err_m: float, path_err_m: float, heading_err_rad: float,
            voltage_v: tuple[float, float], current_a: tuple[float, float]) -> None:
        """One cycle: its errors (position, path, wrapped heading), voltages sent and currents measured."""
        if self.n == 0:
            self._t_first = t_s
        self.n += 1
        self._t_last, self._final_pos = t_s, pos_err_m
        u0, u1 = voltage_v
        if self._u_prev is not None:
            self._tv += abs(u0 - self._u_prev[0]) + abs(u1 - self._u_prev[1])
        self._u_prev = (u0, u1)
        self._peak_u = max(self._peak_u, abs(u0), abs(u1))
        self._peak_i = max(self._peak_i, abs(current_a[0]), abs(current_a[1]))
        self._pos.add(pos_err_m, t_s, pos_err_m, path_err_m, heading_err_rad)
        self._path.add(path_err_m, t_s, pos_err_m, path_err_m, heading_err_rad)
        self._blocks.add(pos_err_m, path_err_m, heading_err_rad)

    def result(self) -> dict[str, float | None]:
        """The keys of :func:`~spray_hil.metrics.compute_metrics`; {} before two cycles."""
        if self.n < 2:
            return {}
        pos_settled, path_settled = self._pos.settled_s, self._path.settled_s
        if pos_settled is not None:
            tail = self._pos.tail
        elif path_settled is not None:
            tail = self._path.tail
        else:
            tail = self._blocks.since(self.n // 2)
        rms_pos, max_pos, rms_path, rms_head = tail.rms()
        duration = self._t_last - self._t_first
        return {
            "settling_time_s": pos_settled,
            "path_settling_time_s": path_settled,
            "rms_position_error_m": rms_pos,
            "max_position_error_m": max_pos,
            "rms_path_error_m": rms_path,
            "rms_heading_error_rad": rms_head,
            "final_position_error_m": self._final_pos,
            "control_total_variation_v_per_s": self._tv / duration,
            "peak_voltage_v": self._peak_u,
            "peak_current_a": self._peak_i,
            "tolerance_m": self.tolerance_m,
        }


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [−π, π), as :func:`spray_hil.metrics.wrap` does elementwise."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
