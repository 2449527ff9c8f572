"""TraceRecorder: rows in, RunTrace columns out, also past an undercounted length."""

from __future__ import annotations

import numpy as np

from spray_hil.trace import TraceRecorder


def _row(k: int) -> tuple:
    f = float(k)
    return (f * 1e-3, (f, f + 0.1, f + 0.2), (f + 0.3, f + 0.4, f + 0.5), f + 0.6,
            (f + 0.7, f + 0.8), (f + 0.9, f + 1.0), (f + 1.1, f + 1.2), (f + 1.3, f + 1.4))


def test_columns_land_in_their_fields() -> None:
    rec = TraceRecorder(4)
    for k in range(3):
        rec.add(*_row(k))
    tr = rec.trace()
    assert tr.t_s.shape == (3,) and tr.pose.shape == (3, 3)
    assert np.array_equal(tr.t_s, [0.0, 1e-3, 2e-3])
    assert np.array_equal(tr.pose[2], [2.0, 2.1, 2.2])
    assert np.array_equal(tr.reference[1], [1.3, 1.4, 1.5])
    assert np.array_equal(tr.path_error_m, [0.6, 1.6, 2.6])
    assert np.array_equal(tr.voltage_v[0], [0.7, 0.8])
    assert np.array_equal(tr.current_a[0], [0.9, 1.0])
    assert np.array_equal(tr.sliding_s[0], [1.1, 1.2])
    assert np.array_equal(tr.motor_speed_rad_s[0], [1.3, 1.4])


def test_an_undercounted_buffer_grows_and_keeps_every_row() -> None:
    rec = TraceRecorder(0)  # a zero-length run still gets a buffer of one row
    for k in range(5):
        rec.add(*_row(k))
    tr = rec.trace()
    assert rec.n == 5
    assert np.array_equal(tr.voltage_v[:, 0], [k + 0.7 for k in range(5)])


def test_empty_recorder_gives_an_empty_trace() -> None:
    tr = TraceRecorder(10).trace()
    assert tr.t_s.size == 0 and tr.pose.shape == (0, 3)


def test_window_keeps_the_latest_rows_in_time_order_in_fixed_memory() -> None:
    from spray_hil.trace import TraceWindow

    win = TraceWindow(4)
    before = win.nbytes
    for k in range(3):
        win.add(*_row(k))
    assert np.array_equal(win.trace().t_s, [0.0, 1e-3, 2e-3])
    for k in range(3, 11):
        win.add(*_row(k))
    tr = win.trace()
    assert win.n == 11 and win.nbytes == before and win.capacity == 4
    assert np.array_equal(tr.voltage_v[:, 0], [k + 0.7 for k in range(7, 11)])
    assert np.array_equal(tr.motor_speed_rad_s[:, 1], [k + 1.4 for k in range(7, 11)])


def test_window_needs_a_row() -> None:
    import pytest

    from spray_hil.trace import TraceWindow

    with pytest.raises(ValueError):
        TraceWindow(0)
