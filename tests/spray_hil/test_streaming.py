"""Streaming metrics and log histograms against the exact computations they replace."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.config import resolve_config
from spray_hil.metrics import RunTrace, compute_metrics, wrap
from spray_hil.simulator import simulate
from spray_hil.streaming import LogHistogram, StreamingMetrics

RMS_RTOL = 1e-9  # the module docstring's bound for sums taken in another order


def _stream(trace: RunTrace, tolerance_m: float, blocks: int = 4096) -> dict:
    m = StreamingMetrics(tolerance_m, blocks)
    pos = np.hypot(trace.pose[:, 0] - trace.reference[:, 0], trace.pose[:, 1] - trace.reference[:, 1])
    head = wrap(trace.reference[:, 2] - trace.pose[:, 2])
    for k in range(trace.t_s.size):
        m.add(float(trace.t_s[k]), float(pos[k]), float(trace.path_error_m[k]), float(head[k]),
              (float(trace.voltage_v[k, 0]), float(trace.voltage_v[k, 1])),
              (float(trace.current_a[k, 0]), float(trace.current_a[k, 1])))
    return m.result()


# sums in another order; every other key is the same float
SUMMED = {"rms_position_error_m", "rms_path_error_m", "rms_heading_error_rad", "control_total_variation_v_per_s"}


def _assert_match(got: dict, exact: dict) -> None:
    assert got.keys() == exact.keys()
    for key, want in exact.items():
        if want is None or key not in SUMMED:
            assert got[key] == want, key
        else:
            assert got[key] == pytest.approx(want, rel=RMS_RTOL, abs=0.0), key


@pytest.fixture(scope="module")
def sim_trace() -> RunTrace:
    return simulate(resolve_config("asr"), "straight", 6.0).trace


@pytest.mark.parametrize("tolerance_m", [
    0.03,  # settles: the tail after the last sample above the tolerance
    0.0008,  # settles later than the path does
    1e-9,  # never settles: the last half of the run
])
def test_streaming_metrics_equal_the_exact_ones_on_a_simulated_run(sim_trace: RunTrace, tolerance_m: float) -> None:
    exact = compute_metrics(sim_trace, tolerance_m)
    _assert_match(_stream(sim_trace, tolerance_m), exact)


def test_path_settled_position_not_uses_the_path_tail() -> None:
    """A robot on the path that lags its reference point: only the path error settles."""
    n = 3000
    t = np.arange(n) * 2e-3
    x = 0.3 * t
    lateral = 0.2 * np.exp(-t)
    pose = np.column_stack([x - 0.1, 1.0 + lateral, np.zeros(n)])
    ref = np.column_stack([x, np.ones(n), np.full(n, 0.01)])
    u = np.column_stack([np.sin(t), np.cos(3 * t)])
    trace = RunTrace(t, pose, ref, lateral, u, 0.1 * u, u, u)
    exact = compute_metrics(trace, 0.03)
    assert exact["settling_time_s"] is None and exact["path_settling_time_s"] is not None
    _assert_match(_stream(trace, 0.03), exact)


def test_the_three_cases_are_all_exercised(sim_trace: RunTrace) -> None:
    settled = compute_metrics(sim_trace, 0.03)
    assert settled["settling_time_s"] is not None
    never = compute_metrics(sim_trace, 1e-9)
    assert never["settling_time_s"] is None and never["path_settling_time_s"] is None


def test_beyond_the_blocks_the_last_half_starts_within_one_block(sim_trace: RunTrace) -> None:
    """Few blocks force merges: the fallback's start moves by at most n / blocks cycles."""
    n, blocks = sim_trace.t_s.size, 16
    got = _stream(sim_trace, 1e-9, blocks)
    pos = np.hypot(sim_trace.pose[:, 0] - sim_trace.reference[:, 0], sim_trace.pose[:, 1] - sim_trace.reference[:, 1])
    slack = math.ceil(n / blocks)
    candidates = [math.sqrt(np.mean(np.square(pos[s:]))) for s in range(n // 2 - slack, n // 2 + slack + 1)]
    assert min(candidates) * (1 - RMS_RTOL) <= got["rms_position_error_m"] <= max(candidates) * (1 + RMS_RTOL)
    exact = compute_metrics(sim_trace, 1e-9)
    assert got["rms_position_error_m"] != exact["rms_position_error_m"]  # the merge did happen


def test_fewer_than_two_cycles_give_no_metrics() -> None:
    m = StreamingMetrics(0.03)
    assert m.result() == {}
    m.add(0.0, 0.1, 0.1, 0.0, (1.0, 1.0), (0.1, 0.1))
    assert m.result() == {}


def test_memory_does_not_grow_with_cycles() -> None:
    m = StreamingMetrics(0.03, blocks=64)
    before = m.nbytes
    for k in range(10_000):
        m.add(k * 1e-3, 0.01 * (k % 7), 0.01, 0.001, (1.0, -1.0), (0.2, 0.2))
    assert m.nbytes == before and m.n == 10_000


def _check_percentile(h: LogHistogram, values: np.ndarray, q: float) -> None:
    s = np.sort(values)
    r = q * (s.size - 1)
    lo, hi = s[int(math.floor(r))], s[int(math.ceil(r))]
    got = h.quantile(q)
    a = h.relative_error
    assert lo * (1 - a) - 1e-9 <= got <= hi * (1 + a) + 1e-9, (q, lo, hi, got)
    # and within the relative error of np.percentile's interpolation between those two
    exact = float(np.percentile(values, 100 * q))
    assert got == pytest.approx(exact, rel=a + (hi - lo) / max(exact, 1e-300), abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.just(0), st.integers(1, 10**11)), min_size=1, max_size=400),
       st.sampled_from([0.0, 0.5, 0.9, 0.99, 1.0]))
def test_histogram_percentiles_are_within_the_relative_error(values: list[int], q: float) -> None:
    h = LogHistogram()
    for v in values:
        h.add(v)
    arr = np.array(values, dtype=float)
    _check_percentile(h, arr, q)
    assert h.max == arr.max() and h.count == arr.size


def test_histogram_on_a_latency_like_sample() -> None:
    rng = np.random.default_rng(11)
    values = np.round(rng.lognormal(math.log(600_000), 0.6, 50_000))
    h = LogHistogram()
    before = h.nbytes
    for v in values:
        h.add(float(v))
    for q in (0.5, 0.99):
        _check_percentile(h, values, q)
        assert h.quantile(q) == pytest.approx(np.percentile(values, 100 * q), rel=0.011)
    p = h.percentiles()
    assert p["max"] == values.max() * 1e-3 and h.nbytes == before


def test_empty_histogram_reports_nan_and_bad_parameters_are_refused() -> None:
    p = LogHistogram().percentiles()
    assert all(math.isnan(v) for v in p.values())
    with pytest.raises(ValueError):
        LogHistogram(relative_error=0.0)


# ------------------------------------------------------------ batches (spray_hil.streaming_kernel)

_FINITE = st.floats(-50.0, 50.0, allow_nan=False)
_CYCLES = st.lists(st.tuples(st.floats(0.0, 0.05), st.floats(0.0, 0.05), _FINITE, _FINITE, _FINITE, _FINITE, _FINITE),
                   min_size=1, max_size=200)


@settings(max_examples=60, deadline=None)
@given(_CYCLES, st.integers(1, 40), st.sampled_from([2, 4, 4096]))
def test_a_batch_is_booked_as_its_cycles_one_by_one_bit_for_bit(cycles: list[tuple[float, ...]], cut: int,
                                                                  blocks: int) -> None:
    """add_many of a batch (in pieces of any length) leaves the state add leaves, cycle by cycle; also with merges."""
    one, many = StreamingMetrics(0.02, blocks), StreamingMetrics(0.02, blocks)
    cols = [np.array(c, dtype=np.float64) for c in zip(*cycles)]
    t = np.arange(len(cycles)) * 1e-3
    for k, (pos, path, head, u0, u1, i0, i1) in enumerate(cycles):
        one.add(float(t[k]), pos, path, head, (u0, u1), (i0, i1))
    for start in range(0, len(cycles), cut):
        piece = slice(start, start + cut)
        many.add_many(np.ascontiguousarray(t[piece]), *(np.ascontiguousarray(c[piece]) for c in cols))
    for a, b in zip(one.arrays, many.arrays):
        assert np.array_equal(a, b, equal_nan=True)
    assert one.result() == many.result() or all(
        x == y or (x != x and y != y) for x, y in zip(one.result().values(), many.result().values()))


@settings(max_examples=40, deadline=None)
@given(_CYCLES)
def test_the_compiled_batch_is_the_python_one_bit_for_bit(cycles: list[tuple[float, ...]]) -> None:
    from spray_hil import streaming_kernel as sk

    compiled_metrics, compiled_histogram, _ = sk.kernels()
    cols = [np.array(c, dtype=np.float64) for c in zip(*cycles)]
    t = np.arange(len(cycles)) * 1e-3
    states = []
    for metrics in (compiled_metrics, sk.metrics_add_many):
        s, blocks = sk.metrics_initial_state(), np.zeros((4, sk.TAIL))
        metrics(s, blocks, 0.02, t, *cols)
        states.append((s, blocks))
    for a, b in zip(*states):
        assert np.array_equal(a, b, equal_nan=True)
    values = np.abs(cols[2]) * 1e6
    hists = []
    for histogram in (compiled_histogram, sk.histogram_add_many):
        h = LogHistogram()
        counts, state = h.arrays
        histogram(counts, state, values, h.inv_log_gamma)
        hists.append((counts.copy(), state.copy()))
    assert np.array_equal(hists[0][0], hists[1][0]) and np.array_equal(hists[0][1], hists[1][1], equal_nan=True)


def test_histogram_batches_count_as_single_values() -> None:
    rng = np.random.default_rng(5)
    values = np.round(rng.lognormal(math.log(300_000), 1.0, 3000))
    one, many = LogHistogram(), LogHistogram()
    for v in values:
        one.add(float(v))
    for start in range(0, values.size, 16):
        many.add_many(np.ascontiguousarray(values[start:start + 16]))
    assert np.array_equal(one.arrays[0], many.arrays[0]) and one.count == many.count == values.size
    assert one.max == many.max == values.max()


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(*(st.floats(-5.0, 5.0) for _ in range(15)), st.integers(-10**6, 10**6),
                          st.integers(-1, 10**7), st.integers(0, 10**7)), min_size=1, max_size=40),
       st.integers(1, 50))
def test_the_books_batch_compiled_is_the_python_one_bit_for_bit(rows: list[tuple[float, ...]], capacity: int) -> None:
    """book_rows (the loop's books, 16 cycles a call): numba's build leaves the state the Python one leaves,
    the trace ring wrapping or not."""
    from spray_hil import streaming_kernel as sk

    a = np.array(rows, dtype=np.float64)
    a[:, 0] = np.arange(len(rows)) * 1e6  # t_ns
    path = np.abs(a[:, 2] - 1.0)
    results = []
    for book in (sk.kernels()[2], sk.book_rows):
        s, blocks, trace = sk.metrics_initial_state(), np.zeros((8, sk.TAIL)), np.full((capacity, 16), np.nan)
        hists = [LogHistogram() for _ in range(3)]
        n = book(a, path, s, blocks, 0.5, trace, 3, *(x for h in hists for x in h.arrays), hists[0].inv_log_gamma)
        results.append((n, s, blocks, trace, [h.arrays[0].copy() for h in hists], [h.arrays[1].copy() for h in hists]))
    (n1, *got), (n2, *want) = results
    assert n1 == n2 == 3 + len(rows)
    for g, w in zip(got[:3], want[:3]):
        assert np.array_equal(g, w, equal_nan=True)
    for g, w in zip(got[3] + got[4], want[3] + want[4]):
        assert np.array_equal(g, w, equal_nan=True)
    kept = min(len(rows), capacity)  # the newest rows, where the ring put them
    for j in range(len(rows) - kept, len(rows)):
        row = got[2][(3 + j) % capacity]
        assert row[0] == a[j, 0] * 1e-9 and row[7] == path[j] and np.array_equal(row[8:], a[j, 7:15])
