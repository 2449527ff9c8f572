"""CycleBooks: each cycle's row to the sinks at once, into the metrics, trace and histograms by the batch.

Driven by the real controller on the real trajectory (no drives: the books are pure), so the
rows and the trace hold what a run holds.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from spray_hil.config import Config, load_config_file
from spray_hil.controller import ControlOutput
from spray_hil.controller_kernel import flat_output, make_controller
from spray_hil.drivers.base import WheelFeedback
from spray_hil.metrics import compute_metrics
from spray_hil.protocol import DriveState
from spray_hil.runtime.cycle_books import ACCOUNT_BATCH, CycleBooks
from spray_hil.runtime.rig import config_with_hil
from spray_hil.sinks import NullSink, SinkFanout
from spray_hil.state import ROW_FIELDS, ROW_INDEX, StateRow, state_from_row
from spray_hil.trajectories import make_trajectory


class RowSink(NullSink):
    """A sink that takes rows (as the recorder and telemetry do) and keeps them."""

    def __init__(self) -> None:
        self.rows: list[StateRow] = []

    def log_state_row(self, row: StateRow) -> None:
        self.rows.append(row)

    def log_state(self, state: object) -> None:  # pragma: no cover - rows are taken
        raise AssertionError("a row taker is handed rows")


@pytest.fixture
def cfg(tmp_path: Path) -> Config:
    return load_config_file(config_with_hil("asr", out_dir=tmp_path, hil={}))


def _cycles(cfg: Config, n: int) -> list[tuple[ControlOutput, WheelFeedback]]:
    """The controller's outputs (as objects: the books take them flat) and feedbacks of ``n`` cycles."""
    traj = make_trajectory("straight", cfg.scenario)
    ctrl = make_controller(cfg, traj, traj.initial_pose)
    out = []
    for k in range(n):
        counts = (3 * k, 2 * k)
        fb = WheelFeedback(cycle=k, counts=counts, raw_counts=counts, current_a=(0.01 * k, -0.02 * k),
                           drive_state=(DriveState.ENABLED, DriveState.FAULT if k == n - 1 else DriveState.ENABLED),
                           fault_flags=(0, 4), sync_sent_ns=0, received_ns=0, cmd_fresh=(True, True))
        out.append((ctrl.step(k * cfg.controller.period_ns, counts), fb))
    return out


def test_rows_reach_the_sink_at_once_and_the_books_by_the_batch(cfg: Config) -> None:
    sink = RowSink()
    traj = make_trajectory("straight", cfg.scenario)
    books = CycleBooks(cfg, "straight", traj, 1000, SinkFanout(sink))
    n = 2 * ACCOUNT_BATCH + 5
    cycles = _cycles(cfg, n)
    for k, (out, fb) in enumerate(cycles[:ACCOUNT_BATCH - 1]):
        books.book(k, flat_output(out), fb, 10 * k, -1 if k % 3 == 0 else 1000 + k, 500 + k, k // 4)
    assert len(sink.rows) == ACCOUNT_BATCH - 1 and books.metrics.n == 0  # booked with the batch
    for k, (out, fb) in enumerate(cycles[ACCOUNT_BATCH - 1:], ACCOUNT_BATCH - 1):
        books.book(k, flat_output(out), fb, 10 * k, -1 if k % 3 == 0 else 1000 + k, 500 + k, k // 4)
    assert books.metrics.n == 2 * ACCOUNT_BATCH
    books.flush()
    assert books.metrics.n == n and len(sink.rows) == n

    period = cfg.controller.period_ns
    for k, (row, (out, fb)) in enumerate(zip(sink.rows, cycles)):
        assert len(row) == len(ROW_FIELDS)
        state = state_from_row(row)  # a row is a valid LoopState
        ref = traj.sample(k * period * 1e-9)
        assert (state.cycle, state.t_ns, state.scenario) == (k, k * period, "straight")
        assert (state.ref_x_m, state.ref_y_m, state.x_m) == (ref.x_m, ref.y_m, out.pose.x_m)
        assert (state.left.voltage_v, state.right.voltage_v) == out.voltage_v
        assert (state.left.current_a, state.right.current_a) == fb.current_a
        assert (state.jitter_ns, state.latency_ns, state.compute_ns, state.overruns) == (
            10 * k, -1 if k % 3 == 0 else 1000 + k, 500 + k, k // 4)
    assert (sink.rows[-1][ROW_INDEX["right.drive_state"]], sink.rows[-1][ROW_INDEX["right.fault_flags"]]) == ("FAULT", 4)

    trace = books.trace.trace()
    assert np.array_equal(trace.t_s, [k * period * 1e-9 for k in range(n)])
    assert np.array_equal(trace.voltage_v, [out.voltage_v for out, _ in cycles])
    assert np.array_equal(trace.reference[:, 0], [r[ROW_INDEX["ref_x_m"]] for r in sink.rows])
    # the streamed metrics are the offline definitions on the same trace
    streamed, offline = books.metrics.result(), compute_metrics(trace, cfg.scenario.settle_tolerance_m)
    for key, value in offline.items():
        if value is None or streamed[key] is None:
            assert streamed[key] == value, key
        else:
            assert math.isclose(streamed[key], value, rel_tol=1e-9, abs_tol=1e-12), key

    timing = books.timing()
    assert books.latency_ns.count == sum(1 for k in range(n) if k % 3)  # no feedback: no latency
    assert books.jitter_ns.count == books.compute_ns.count == n
    assert timing["jitter_us"]["max"] == pytest.approx(10 * (n - 1) / 1e3)
    assert timing["compute_us"]["max"] == pytest.approx((500 + n - 1) / 1e3)


def test_no_sink_still_books_every_cycle(cfg: Config) -> None:
    books = CycleBooks(cfg, "straight", make_trajectory("straight", cfg.scenario), 10, SinkFanout())
    held = books.nbytes
    for k, (out, fb) in enumerate(_cycles(cfg, 40)):
        books.book(k, flat_output(out), fb, 0, 100, 100, 0)
    books.flush()
    assert books.metrics.n == 40 and books.trace.trace().t_s.size == 10  # the window keeps the last 10
    assert books.nbytes == held  # fixed buffers, whatever the cycle count
