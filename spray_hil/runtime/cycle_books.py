"""What the control loop books of every cycle: its state row, the timing histograms, the streaming metrics, the trace window.

Pure bookkeeping, apart from handing each row to the loop's sinks (the recorder and telemetry,
which never block). :class:`CycleBooks` takes its fixed-size buffers when a run begins
(:mod:`spray_hil.streaming`, :class:`~spray_hil.trace.TraceWindow`): a run of a shift holds no
more than a run of a minute.

Each cycle becomes one :data:`~spray_hil.state.StateRow` (the LoopState's fields in
``ROW_FIELDS`` order), built once: the sinks get it as it is, and the metrics, the trace and the
histograms read theirs from it, :data:`ACCOUNT_BATCH` cycles at a time.
"""

from __future__ import annotations

import itertools
import math
import operator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from spray_hil.config import Config, ScenarioName
from spray_hil.controller_kernel import (
    FLAT_ANGLE,
    FLAT_DESIRED,
    FLAT_POSE,
    FLAT_POSE_ERR,
    FLAT_SENT,
    FLAT_SPEED,
    FLAT_WHEEL_L,
    FLAT_WHEEL_R,
)
from spray_hil.drivers.base import WheelFeedback
from spray_hil.protocol import DriveState
from spray_hil.sinks import SinkFanout
from spray_hil.state import ROW_INDEX, SCHEMA_VERSION, StateRow
from spray_hil.streaming import LogHistogram, StreamingMetrics
from spray_hil.streaming_kernel import BOOK_COLUMNS, kernels
from spray_hil.trace import TraceWindow
from spray_hil.trajectories import Trajectory

#: cycles booked into the metrics, trace and histograms together: in a row the bookkeeping's code
#: and data stay in the caches, where one cycle at a time it comes back to a cold core every period
#: (a real-time cycle wakes after sleeping most of it) at twice the CPU or more; 16 cycles' booking
#: (≈ 0.1 ms here) stays small beside a period, after the cycle's SYNC has left
ACCOUNT_BATCH = 16

_STATE_NAMES = {int(s): s.name for s in DriveState}  # DriveState(code).name costs an enum call per wheel and cycle

# the numbers flush takes from a row (one C call a row), in book_rows' columns
_NUMBERS = operator.itemgetter(*(ROW_INDEX[n] for n in BOOK_COLUMNS))
_WIDTH = len(BOOK_COLUMNS)
_chain = itertools.chain.from_iterable
# where _row finds its numbers in the controller's flat output
_X_M, _Y_M, _TH_RAD, _E, _L, _R = FLAT_POSE, FLAT_POSE + 1, FLAT_POSE + 2, FLAT_POSE_ERR, FLAT_WHEEL_L, FLAT_WHEEL_R


class CycleBooks:
    """One run's books: ``book`` each cycle, ``flush`` before reading them (``metrics``, ``trace``, the histograms).

    ``window`` is the trace window's length in cycles; ``sink`` gets every cycle's row.
    """

    __slots__ = ("metrics", "trace", "jitter_ns", "latency_ns", "compute_ns", "_pending", "_sink", "_takers", "_sample",
                 "_path_distance", "_path_distances_of", "_book", "_inv_log_gamma", "_robot", "_controller", "_scenario", "_wheel_per_motor", "_period_ns")

    def __init__(self, cfg: Config, scenario: ScenarioName, trajectory: Trajectory, window: int,
                 sink: SinkFanout) -> None:
        self.metrics = StreamingMetrics(cfg.scenario.settle_tolerance_m)
        self.trace = TraceWindow(window)  # the last hil.loop.trace_window_s, for figures
        self.jitter_ns = LogHistogram()  # |start − deadline|
        self.latency_ns = LogHistogram()  # SYNC → feedback, cycles with feedback only
        self.compute_ns = LogHistogram()  # the cycle's work (see ControlLoop._record)
        self._inv_log_gamma = self.jitter_ns.inv_log_gamma  # the three histograms' bins are alike
        self._book = kernels()[2]  # compiled, or loaded from numba's cache, here: not in a period
        self._pending: list[StateRow] = []  # cycles not yet in the metrics, trace and histograms
        self._sink = sink
        self._takers = sink.row_takers
        self._path_distance = trajectory.path_distance
        self._sample = trajectory.sample_fields  # the reference as a tuple: no object per cycle
        self._path_distances_of = getattr(trajectory, "path_distances", None)
        self._path_distances(np.zeros(1), np.zeros(1))  # a compiled one is built or loaded now, not in a period
        self._robot, self._controller, self._scenario = cfg.robot.name, cfg.controller.kind, scenario
        self._wheel_per_motor = 1.0 / cfg.drive.gear_ratio
        self._period_ns = cfg.controller.period_ns

    @property
    def nbytes(self) -> int:
        """Bytes held by the buffers: fixed when the books are opened, whatever the cycle count."""
        return (self.trace.nbytes + self.metrics.nbytes + self.jitter_ns.nbytes + self.latency_ns.nbytes
                + self.compute_ns.nbytes)

    def book(self, k: int, out: list[float], fb: WheelFeedback, jitter_ns: int, latency_ns: int,
             compute_ns: int, overruns: int) -> None:
        """Cycle ``k``'s row, to the sinks now and to the books with its batch; ``out`` is the controller's
        flat output (``controller_kernel.FLAT_*``); ``latency_ns`` −1: no feedback."""
        t_ns = k * self._period_ns
        row = self._row(k, t_ns, out, fb, jitter_ns, latency_ns, compute_ns, overruns)
        pending = self._pending
        pending.append(row)
        if len(pending) >= ACCOUNT_BATCH:
            self.flush()
        takers = self._takers
        if takers is None:
            self._sink.log_state_row(row)
        else:
            for take in takers:  # the recorder's and telemetry's log_state_row, without the fan-out's call
                take(row)

    def flush(self) -> None:
        """The pending cycles into the metrics, the trace window and the timing histograms, in order.

        One array of the rows' numbers, then one compiled call (:func:`~spray_hil.streaming_kernel.book_rows`):
        16 cycles' bookkeeping costs less than one cycle's did in Python (≈ 8 µs a cycle hot).
        """
        pending = self._pending
        if not pending:
            return
        n = len(pending)
        rows = np.fromiter(_chain(map(_NUMBERS, pending)), dtype=np.float64, count=n * _WIDTH).reshape(n, _WIDTH)
        path_m = self._path_distances(rows[:, 1], rows[:, 2])
        metrics_state, blocks = self.metrics.arrays
        trace = self.trace
        trace.n = self._book(rows, path_m, metrics_state, blocks, self.metrics.tolerance_m, trace.ring, trace.n,
                             *self.jitter_ns.arrays, *self.latency_ns.arrays, *self.compute_ns.arrays,
                             self._inv_log_gamma)
        pending.clear()

    def _path_distances(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        """Distance to the reference path of each (x, y): the trajectory's vectorised form where it has one."""
        many = self._path_distances_of
        if many is not None:
            return np.ascontiguousarray(many(x, y), dtype=np.float64)
        one = self._path_distance
        return np.array([one(float(xi), float(yi)) for xi, yi in zip(x, y)], dtype=np.float64)

    def timing(self) -> dict[str, Any]:
        """The histograms' percentiles (µs) under the loop summary's keys; call :meth:`flush` first."""
        return {"jitter_us": self.jitter_ns.percentiles(), "latency_us": self.latency_ns.percentiles(),
                "compute_us": self.compute_ns.percentiles()}

    def _row(self, k: int, t_ns: int, o: list[float], fb: WheelFeedback, jitter_ns: int, latency_ns: int,
             compute_ns: int, overruns: int) -> StateRow:
        """The cycle's LoopState as its row (the one place the loop builds it; order: ROW_FIELDS), from the
        controller's flat output ``o`` (:mod:`spray_hil.controller_kernel`'s ``FLAT_*`` layout).

        One tuple instead of three frozen objects: the recorder packs it as it is, telemetry
        builds its JSON in its own thread for the samples it publishes.
        """
        _, ref_x, ref_y, ref_th = self._sample(t_ns * 1e-9)[:4]
        x, y = o[_X_M], o[_Y_M]
        g = self._wheel_per_motor
        current, state, flags = fb.current_a, fb.drive_state, fb.fault_flags
        ang_l, spd_l, ang_r, spd_r = o[_L + FLAT_ANGLE], o[_L + FLAT_SPEED], o[_R + FLAT_ANGLE], o[_R + FLAT_SPEED]
        return (
            SCHEMA_VERSION, self._robot, t_ns, k, self._controller, self._scenario,
            ref_x, ref_y, ref_th, x, y, o[_TH_RAD],
            o[_E], o[_E + 1], o[_E + 2], math.hypot(ref_x - x, ref_y - y),
            # left, then right: WHEEL_FIELDS
            ang_l, ang_l * g, spd_l, spd_l * g, *o[_L + FLAT_DESIRED:_L + FLAT_SENT + 1],
            current[0], _STATE_NAMES[state[0]], int(flags[0]),
            ang_r, ang_r * g, spd_r, spd_r * g, *o[_R + FLAT_DESIRED:_R + FLAT_SENT + 1],
            current[1], _STATE_NAMES[state[1]], int(flags[1]),
            self._period_ns, jitter_ns, latency_ns, compute_ns, overruns, False, "",
        )
