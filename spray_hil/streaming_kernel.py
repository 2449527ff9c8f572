"""The streaming statistics' sample-by-sample updates over a batch of samples: one compiled call per batch.

Pure. :class:`~spray_hil.streaming.StreamingMetrics` and :class:`~spray_hil.streaming.LogHistogram`
keep their state in numpy arrays and feed it through the two functions here, one sample at a time
in order — the same float operations, in the same order, as a plain Python ``add`` per sample.
Why: the real-time loop books its cycles 16 at a time (:mod:`spray_hil.runtime.cycle_books`);
in Python each cycle's metrics, histograms and trace cost it ≈ 8 µs hot (2–3 × that on the cold
core of a period), most of the cycle's bookkeeping. Compiled by numba (same source, same bits;
``fast`` extra), the batch is one call; without numba the same functions run as Python.

State layout of :func:`metrics_add_many`'s ``s`` (``METRICS_STATE`` floats): the counters first,
then two settling trackers (position, path) of :data:`SETTLING` floats each, then the open block
of the fallback's block sums; ``blocks`` holds the closed blocks (count, Σpos², max pos, Σpath²,
Σhead²), pairs merged when full (:mod:`spray_hil.streaming`'s docstring).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

# the counters
N, T_FIRST, T_LAST, FINAL_POS, HAS_U, U0, U1, TV, PEAK_U, PEAK_I = range(10)
# a tail of sums: count, Σpos², max pos, Σpath², Σhead²
TAIL = 5
# a settling tracker: its tail, then pending (1.0: the latest sample was above the tolerance, or none
# yet) and since (when the tail began)
SETTLING = TAIL + 2
POS_SETTLING = 10
PATH_SETTLING = POS_SETTLING + SETTLING
OPEN_BLOCK = PATH_SETTLING + SETTLING  # the block being summed
FULL = OPEN_BLOCK + TAIL  # closed blocks
BLOCK_SIZE = FULL + 1  # cycles per block
METRICS_STATE = BLOCK_SIZE + 1

# LogHistogram's state: count, max
H_COUNT, H_MAX = 0, 1


def metrics_initial_state() -> NDArray[np.float64]:
    """A :func:`metrics_add_many` state before the first sample."""
    s = np.zeros(METRICS_STATE)
    s[T_FIRST] = s[T_LAST] = s[FINAL_POS] = math.nan
    s[PEAK_U] = s[PEAK_I] = -math.inf
    for tail in (POS_SETTLING, PATH_SETTLING, OPEN_BLOCK):
        s[tail + 2] = -math.inf
    for tracker in (POS_SETTLING, PATH_SETTLING):
        s[tracker + TAIL] = 1.0
        s[tracker + TAIL + 1] = math.nan
    s[BLOCK_SIZE] = 1.0
    return s


def _tail_add(s: NDArray[np.float64], at: int, pos: float, path: float, head: float) -> None:
    s[at] += 1.0
    s[at + 1] += pos * pos
    if pos > s[at + 2]:
        s[at + 2] = pos
    s[at + 3] += path * path
    s[at + 4] += head * head


def _tail_reset(s: NDArray[np.float64], at: int) -> None:
    s[at] = 0.0
    s[at + 1] = 0.0
    s[at + 2] = -math.inf
    s[at + 3] = 0.0
    s[at + 4] = 0.0


def _peak_add(s: NDArray[np.float64], at: int, a: float, b: float) -> None:
    """``s[at]`` = max(s[at], |a|, |b|), as Python's max takes them (the first of equals)."""
    peak = s[at]
    if abs(a) > peak:
        peak = abs(a)
    if abs(b) > peak:
        peak = abs(b)
    s[at] = peak


def _settling_add(s: NDArray[np.float64], at: int, tolerance: float, error: float, t_s: float, pos: float,
                  path: float, head: float) -> None:
    """The tail after the last sample at or above the tolerance (:class:`~spray_hil.streaming.StreamingMetrics`)."""
    if error >= tolerance:
        _tail_reset(s, at)
        s[at + TAIL] = 1.0
        return
    if s[at + TAIL] != 0.0:
        s[at + TAIL] = 0.0
        s[at + TAIL + 1] = t_s
    _tail_add(s, at, pos, path, head)


def _merge_blocks(blocks: NDArray[np.float64]) -> None:
    """Neighbouring pairs of closed blocks summed into one: the first half holds them, the rest is cleared."""
    half = blocks.shape[0] // 2
    for j in range(half):
        a, b = 2 * j, 2 * j + 1
        count, pos_sq = blocks[a, 0] + blocks[b, 0], blocks[a, 1] + blocks[b, 1]
        pos_max = blocks[a, 2] if blocks[a, 2] >= blocks[b, 2] else blocks[b, 2]
        path_sq, head_sq = blocks[a, 3] + blocks[b, 3], blocks[a, 4] + blocks[b, 4]
        blocks[j, 0], blocks[j, 1], blocks[j, 2], blocks[j, 3], blocks[j, 4] = count, pos_sq, pos_max, path_sq, head_sq
    for j in range(half, blocks.shape[0]):
        for c in range(TAIL):
            blocks[j, c] = 0.0


def metrics_add(s: NDArray[np.float64], blocks: NDArray[np.float64], tolerance: float, t: float, pos: float,
                path: float, head: float, a: float, b: float, i0: float, i1: float) -> None:
    """One cycle: time, errors (position, path, wrapped heading), the voltages sent and the currents measured."""
    if s[N] == 0.0:
        s[T_FIRST] = t
    s[N] += 1.0
    s[T_LAST] = t
    s[FINAL_POS] = pos
    if s[HAS_U] != 0.0:
        s[TV] += abs(a - s[U0]) + abs(b - s[U1])
    s[HAS_U], s[U0], s[U1] = 1.0, a, b
    _peak_add(s, PEAK_U, a, b)
    _peak_add(s, PEAK_I, i0, i1)
    _settling_add(s, POS_SETTLING, tolerance, pos, t, pos, path, head)
    _settling_add(s, PATH_SETTLING, tolerance, path, t, pos, path, head)
    _tail_add(s, OPEN_BLOCK, pos, path, head)
    if s[OPEN_BLOCK] < s[BLOCK_SIZE]:
        return
    if s[FULL] == blocks.shape[0]:
        _merge_blocks(blocks)
        s[FULL] = float(blocks.shape[0] // 2)
        s[BLOCK_SIZE] *= 2.0
    j = int(s[FULL])
    for c in range(TAIL):
        blocks[j, c] = s[OPEN_BLOCK + c]
    s[FULL] += 1.0
    _tail_reset(s, OPEN_BLOCK)


def metrics_add_many(s: NDArray[np.float64], blocks: NDArray[np.float64], tolerance: float,
                     t_s: NDArray[np.float64], pos_m: NDArray[np.float64], path_m: NDArray[np.float64],
                     head_rad: NDArray[np.float64], u0: NDArray[np.float64], u1: NDArray[np.float64],
                     i0: NDArray[np.float64], i1: NDArray[np.float64]) -> None:
    """Samples ``k`` of the arrays in order (:func:`metrics_add` each)."""
    for k in range(t_s.shape[0]):
        metrics_add(s, blocks, tolerance, t_s[k], pos_m[k], path_m[k], head_rad[k], u0[k], u1[k], i0[k], i1[k])


def histogram_add(counts: NDArray[np.int64], state: NDArray[np.float64], v: float, inv_log_gamma: float) -> None:
    """A value (≥ 0) into the log-spaced bins (:class:`~spray_hil.streaming.LogHistogram`): bin 0 below 1,
    else ⌈ln v / ln γ⌉ + 1, the last bin for anything beyond; ``state`` holds the count and the max."""
    if v < 1.0:
        i = 0
    else:
        i = int(math.ceil(math.log(v) * inv_log_gamma)) + 1
        last = counts.shape[0] - 1
        if i > last:
            i = last
    counts[i] += 1
    state[H_COUNT] += 1.0
    if not v <= state[H_MAX]:  # also the first value (the max is NaN)
        state[H_MAX] = v


def histogram_add_many(counts: NDArray[np.int64], state: NDArray[np.float64], values: NDArray[np.float64],
                       inv_log_gamma: float) -> None:
    """Values in order (:func:`histogram_add` each)."""
    for k in range(values.shape[0]):
        histogram_add(counts, state, values[k], inv_log_gamma)


#: the columns of :func:`book_rows`' rows: the trace's columns without the path error, then the timing
BOOK_COLUMNS = ("t_ns", "x_m", "y_m", "theta_rad", "ref_x_m", "ref_y_m", "ref_theta_rad", "left.voltage_v",
                "right.voltage_v", "left.current_a", "right.current_a", "left.sliding_s", "right.sliding_s",
                "left.motor_speed_rad_s", "right.motor_speed_rad_s", "jitter_ns", "latency_ns", "compute_ns")
_TWO_PI = 2.0 * math.pi


def book_rows(rows: NDArray[np.float64], path_m: NDArray[np.float64], s: NDArray[np.float64],
              blocks: NDArray[np.float64], tolerance: float, trace: NDArray[np.float64], trace_n: int,
              jitter: NDArray[np.int64], jitter_state: NDArray[np.float64], latency: NDArray[np.int64],
              latency_state: NDArray[np.float64], compute: NDArray[np.int64], compute_state: NDArray[np.float64],
              inv_log_gamma: float) -> int:
    """Cycles (:data:`BOOK_COLUMNS` each, oldest first) with their path errors into the metrics, the trace
    ring (from row ``trace_n``) and the three timing histograms; returns the trace's new row count.

    What :class:`~spray_hil.runtime.cycle_books.CycleBooks` books of a cycle: the position error
    ``hypot(x − x_ref, y − y_ref)``, the heading error wrapped to [−π, π), |jitter|, the latency of
    a cycle with feedback (≥ 0) and the compute time.
    """
    cap = trace.shape[0]
    for k in range(rows.shape[0]):
        t = rows[k, 0] * 1e-9
        x, y, th, ref_x, ref_y, ref_th = rows[k, 1], rows[k, 2], rows[k, 3], rows[k, 4], rows[k, 5], rows[k, 6]
        # np.hypot, not math.hypot: CPython's math.hypot is its own and rounds differently in the last bit
        # from the C library's, which numba and numpy call (and compute_metrics takes) — the Python
        # build must be the compiled one to the bit
        pos = np.hypot(x - ref_x, y - ref_y)
        head = (ref_th - th + math.pi) % _TWO_PI - math.pi
        path = path_m[k]
        metrics_add(s, blocks, tolerance, t, pos, path, head, rows[k, 7], rows[k, 8], rows[k, 9], rows[k, 10])
        r = trace_n % cap
        trace[r, 0] = t
        for c in range(1, 7):
            trace[r, c] = rows[k, c]
        trace[r, 7] = path
        for c in range(7, 15):
            trace[r, c + 1] = rows[k, c]
        trace_n += 1
        histogram_add(jitter, jitter_state, abs(rows[k, 15]), inv_log_gamma)
        if rows[k, 16] >= 0.0:
            histogram_add(latency, latency_state, rows[k, 16], inv_log_gamma)
        histogram_add(compute, compute_state, rows[k, 17], inv_log_gamma)
    return trace_n


_HELPERS = (_tail_add, _tail_reset, _peak_add, _settling_add, _merge_blocks, metrics_add, histogram_add)


@functools.cache
def kernels() -> tuple[Callable[..., None], Callable[..., None], Callable[..., int]]:
    """(metrics_add_many, histogram_add_many, book_rows): numba's builds where numba is installed (compiled,
    or loaded from its cache, at the first call of this — not in a control period), else the Python ones."""
    try:
        import numba  # type: ignore[import-not-found,import-untyped,unused-ignore]
        from numba.extending import register_jitable  # type: ignore[import-not-found,import-untyped,unused-ignore]
    except ImportError:
        return metrics_add_many, histogram_add_many, book_rows
    for helper in _HELPERS:
        register_jitable(helper)
    vec, mat, ivec, f64 = numba.float64[::1], numba.float64[:, ::1], numba.int64[::1], numba.float64
    options: dict[str, Any] = {"cache": True, "fastmath": False, "error_model": "python"}
    metrics = numba.njit(numba.void(vec, mat, f64, vec, vec, vec, vec, vec, vec, vec, vec), **options)(metrics_add_many)
    histogram = numba.njit(numba.void(ivec, vec, vec, f64), **options)(histogram_add_many)
    books_signature = numba.int64(mat, vec, vec, mat, f64, mat, numba.int64, ivec, vec, ivec, vec, ivec, vec, f64)
    books = numba.njit(books_signature, **options)(book_rows)
    # the loop's call: the compiled entry point of that one signature, which skips the dispatcher's
    # matching of fourteen argument types (a cold call paid it in full every 16 cycles)
    books_entry: Callable[..., int] = books.overloads[books_signature.args].entry_point
    return metrics, histogram, books_entry
