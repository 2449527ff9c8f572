"""The real-time controller loop: the same controller as offline (its cycle compiled where numba covers it), talking to drives.

One cycle k is a sequence of named steps. In lockstep (as fast as the drives answer)::

    _exchange        drives.cycle(command from cycle k−1, k, timeout): command, SYNC k, both
                     answers; a missing feedback goes to _watch_feedback (coast or stop)
    _check_drives    a drive in FAULT, a silent heartbeat
    _control         out = controller's step(k·T, counts): pure computation (its output as numbers)
    _record          timing accounts, trace row, LoopState to the sinks (never blocking)

In real time (:meth:`ControlLoop._period`; SYNC k is due at t0 + k·T on the monotonic clock)
the loop wakes once a period, when SYNC k's answers are already in (ros2_control's read →
update → write)::

    _sleep_until     the deadline of SYNC k+1
    _collect         drives.collect(k): SYNC k's answers, already received (a missing one coasts)
    _check_drives, _control   as above, on sample k
    _catch_up_to_send  SYNC k+1 a period or more late (a stall): coast those periods instead
                     (_catch_up, _coast); nothing computed before a stall is sent. A SYNC less
                     late leaves late: the controller is told its sample's time (``late_ns``)
    _send            drives.send_cycle(command from sample k, k+1): command and SYNC in one write
    _record          as above

preceded once by ``_start`` (clear faults, first SYNC, reset, enable).

Safety (the README's "Faults and safety"; the checks: :mod:`spray_hil.runtime.loop_safety`):
feedback missing too long, a lost bus link, a drive in FAULT or a silent one, a non-finite
control output, a diverged observer, or SIGINT/SIGTERM end the loop in the safe state — zero
voltage commanded, drives disabled, the reason recorded. Each detection raises
:class:`~spray_hil.errors.SafetyStop` (a :class:`~spray_hil.errors.DriveFaultError`: exit
status 3), caught in one place, :meth:`ControlLoop.run`, which records it, stops safely and
raises it on; ``fault_detail`` then says what was detected when (monotonic ns) and when
feedback was last complete.
A supervisor resumes a stopped run with ``start_cycle``/``start_pose``: the
reference continues from that cycle and odometry from that pose.

Memory (a run may last a shift): ``duration_s=UNTIL_STOPPED`` runs until a stop
request, SIGINT/SIGTERM or the end of the trajectory
(:func:`~spray_hil.trajectories.end_time_s`: only ``rows`` ends). Whatever the
duration, the loop holds fixed-size buffers only — streaming metrics and timing
histograms (:mod:`spray_hil.streaming`), the last ``hil.loop.trace_window_s`` of
the trace for figures (:class:`~spray_hil.trace.TraceWindow`) — taken in
``_begin``; :meth:`ControlLoop.buffer_bytes` sums them. The flight record (MCAP)
is the full record. ``keep_history`` (tests only) keeps every command and grows.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from spray_hil.drivers.base import DrivePair, WheelCommand, WheelFeedback
from spray_hil.drivers.cycle_lane import CycleLane
from spray_hil.config import Config, ScenarioName
from spray_hil.controller import ControlOutput, DriveOutput
from spray_hil.controller_kernel import FLAT_FAULT, FLAT_NONFINITE, flat_step, make_controller, output_of_flat
from spray_hil.errors import BusError, SafetyStop, TimeoutError_
from spray_hil.kinematics import Pose
from spray_hil.hil_config import HilConfig
from spray_hil.sinks import LoopSink, SinkFanout
from spray_hil.runtime.cycle_books import CycleBooks
from spray_hil.runtime.loop_run import UNTIL_STOPPED, LoopResult, LoopRun, drive_output, sleep_until  # noqa: F401 - UNTIL_STOPPED: part of this module's surface
from spray_hil.runtime.loop_safety import HEARTBEATS_LOST_TOLERATED, LoopSafety
from spray_hil.trajectories import end_time_s, make_trajectory

TWO_PI = 2.0 * math.pi
#: the usual delay from a wake-up to its SYNC's write is a moving average over about 16 cycles
SEND_DELAY_GAIN = 1.0 / 16.0


class ControlLoop(LoopSafety):
    """Runs one scenario against a :class:`~spray_hil.drivers.base.DrivePair` and returns what happened.

    ``telemetry`` and ``recorder`` are :class:`~spray_hil.sinks.LoopSink` s (either may be None):
    each gets every cycle's :class:`~spray_hil.state.LoopState` and the controller's faults.
    """

    def __init__(
        self, cfg: Config, hil: HilConfig, scenario: ScenarioName, drives: DrivePair, *,
        duration_s: float | None = None, telemetry: LoopSink | None = None, recorder: LoopSink | None = None,
        keep_history: bool = False, install_signal_handlers: bool = True,
        on_cycle: Callable[[int, ControlOutput], None] | None = None,
        start_cycle: int = 0, start_pose: Pose | None = None,
    ) -> None:
        self.cfg, self.hil, self.scenario, self.drives = cfg, hil, scenario, drives
        self.duration_s = cfg.scenario.duration_s if duration_s is None else duration_s
        self.telemetry, self.recorder = telemetry, recorder
        self._sink = SinkFanout(telemetry, recorder)
        self.keep_history = keep_history
        self._signals = install_signal_handlers
        self._on_cycle = on_cycle
        self.trajectory = make_trajectory(scenario, cfg.scenario)
        # one compiled call per cycle where numba covers the law and trajectory (compiled or loaded
        # from numba's cache here, not in a period), else the Python TrackingController: same bits
        self.controller = make_controller(cfg, self.trajectory, self.trajectory.initial_pose)
        # the step with its output as numbers (controller_kernel.FLAT_*): the loop reads four of them
        # and the state row takes them all, so nothing builds the output's objects every cycle
        self._step = flat_step(self.controller)
        self.period_ns = cfg.controller.period_ns
        self.lockstep = hil.loop.time_mode == "lockstep"
        # real time: the plain cycle as one compiled call where the link and controller allow (built,
        # or loaded from numba's cache, here); every other cycle, and lockstep, in Python
        self._lane = None if self.lockstep or not hil.loop.compiled_cycle else CycleLane.for_pair(drives, self.controller)
        self._stop_reason = ""
        self._stop = threading.Event()
        self._rad_per_count = TWO_PI / cfg.drive.encoder_counts_per_rev
        self._health_every = max(1, round(10_000_000 / self.period_ns))
        self.speed_limit_rad_s = (hil.loop.max_speed_estimate_ratio * cfg.drive.supply_voltage_v
                                  * cfg.motor.no_load_speed_rad_s_per_v)
        if start_cycle < 0:
            raise ValueError(f"start_cycle must be >= 0, got {start_cycle}")
        self._k0, self._start_pose = start_cycle, start_pose
        self._k = start_cycle
        self._run: LoopRun | None = None
        # a silent drive must be noticed within 1.5 of its heartbeat periods, however many
        # missed cycles the loop tolerates otherwise
        self.silence_limit_ns = int(1.5 * hil.drive_logic.heartbeat_period_ns)
        # heartbeats missing while feedback flows: more in a row than lost frames explain
        self.heartbeat_loss_limit_ns = int((HEARTBEATS_LOST_TOLERATED + 1.5) * hil.drive_logic.heartbeat_period_ns)
        self._last_feedback_ns: int | None = None
        self.fault_detail: dict[str, Any] | None = None
        self.startup_syncs = 1  # SYNCs sent before cycle k0's control: the first, then any warm-up
        self.last_result: LoopResult | None = None

    @property
    def cycle_reached(self) -> int:
        """The cycle the loop was in when it ended (where a resumed run starts)."""
        return self._k

    def buffer_bytes(self) -> int:
        """Bytes held by the current (or last) run's buffers: fixed at ``_begin``, whatever the cycle count."""
        run = self._run
        if run is None:
            return 0
        return run.books.nbytes

    def request_stop(self, reason: str) -> None:
        self._stop_reason = reason
        self._stop.set()

    # ------------------------------------------------------------------- run

    def run(self) -> LoopResult:
        """The scenario from ``start_cycle`` to its end, a stop request or a safety stop.

        A :class:`~spray_hil.errors.SafetyStop` raised by any step is caught here and
        only here: recorded, then the safe stop, then raised on (``last_result`` holds
        what ran until then).
        """
        run = self._begin()
        stop: SafetyStop | None = None
        with self._signal_handlers():
            try:
                self._start(run)
                while run.k < run.n and not self._stop.is_set():
                    self._cycle(run)
                self._k = run.k
            except SafetyStop as exc:
                stop = exc
                self._declare_fault(exc)
            finally:
                if self._lane is not None:
                    self._lane.release()  # the driver's own state for the safe stop's frames
                self._safe_stop()
        result = self._result(run, stop)
        self.last_result = result  # also after a safety stop: what ran until then is still worth reporting
        if stop is not None:
            raise stop
        return result

    @contextmanager
    def _signal_handlers(self) -> Iterator[None]:
        """SIGINT/SIGTERM request a stop while the loop runs (main thread only)."""
        old = {}
        if self._signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda s, _f: self.request_stop(signal.Signals(s).name))
        try:
            yield
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)

    def _end_cycle(self) -> int:
        """The cycle the run ends at (exclusive): the duration's, or the trajectory's end, or never."""
        if math.isfinite(self.duration_s):
            return int(round(self.duration_s * 1e9 / self.period_ns))
        end_s = end_time_s(self.trajectory)
        # the cycle at the trajectory's end is the last one run
        return sys.maxsize if end_s is None else int(math.ceil(end_s * 1e9 / self.period_ns)) + 1

    def _begin(self) -> LoopRun:
        n = self._end_cycle()
        k0 = self._k0
        # the window is never longer than the run; TraceWindow and the histograms fill their
        # buffers now, so the process's memory stays flat for the whole run
        window = min(max(n - k0, 0), int(math.ceil(self.hil.loop.trace_window_s * 1e9 / self.period_ns))) + 1
        timeout_ns = int(self.hil.loop.lockstep_feedback_timeout_s * 1e9) if self.lockstep else max(
            1, int(self.hil.loop.feedback_timeout_fraction * self.period_ns)
        )
        self._k = k0
        books = CycleBooks(self.cfg, self.scenario, self.trajectory, window, self._sink)
        self._run = LoopRun(n=n, k0=k0, k=k0, timeout_ns=timeout_ns, books=books, cpu0_ns=time.process_time_ns())
        return self._run

    # ----------------------------------------------------------------- steps

    def _start(self, run: LoopRun) -> None:
        """Warm-up: clear faults, the first SYNC (its feedback is cycle k0's), reset, enable."""
        try:
            run.fb = self._startup()
        except TimeoutError_ as exc:
            raise SafetyStop("startup", f"drives did not answer at startup: {exc}", time.monotonic_ns()) from exc
        except BusError as exc:
            raise SafetyStop("bus_lost", f"bus link lost: {exc}", time.monotonic_ns()) from exc
        run.t0_ns = time.monotonic_ns() - run.k0 * self.period_ns

    def _startup(self) -> WheelFeedback:
        timeout = int(self.hil.loop.startup_timeout_s * 1e9)
        self.drives.clear_fault()
        fb = self.drives.cycle(None, self._k0, timeout)
        if not self.lockstep and self.hil.loop.warmup_s > 0:
            self._warm_up()
            fb = self.drives.cycle(None, self._k0, timeout)  # the counts the run starts from
        self.controller.reset(fb.counts, self._start_pose)
        self.drives.enable()
        self._last_feedback_ns = fb.received_ns
        return fb

    def _warm_up(self) -> None:
        """SYNC exchanges at the loop's rate with the drives disabled (nothing moves): every hop,
        cache and compiled path is warm before the first cycle that counts. Lost answers are fine here."""
        n = int(self.hil.loop.warmup_s * 1e9 / self.period_ns)
        self.startup_syncs += n + 1  # and the SYNC after them, whose counts the run starts from
        wait = max(1, int(self.hil.loop.feedback_timeout_fraction * self.period_ns))
        t0 = time.monotonic_ns()
        for i in range(n):
            sleep_until(t0 + i * self.period_ns)
            try:
                self.drives.cycle(None, self._k0, wait)
            except TimeoutError_:
                continue
            # the same cycle every time: a controller step here would advance its state, so the
            # warm-up exercises the bus and the drives, and one throw-away step warms the law below
        probe = make_controller(self.cfg, self.trajectory, self.trajectory.initial_pose)
        probe.step(0, (0, 0))
        probe.step(self.period_ns, (0, 0))

    def _cycle(self, run: LoopRun) -> None:
        """Control period k (module docstring): lockstep's exchange, or real time's :meth:`_period`; advances ``run.k``."""
        if not self.lockstep:
            self._period(run)
            return
        self._k = run.k
        start_ns = time.monotonic_ns()
        got_feedback = self._exchange(run, start_ns)
        if run.k > run.k0 and got_feedback:
            self._check_drives(run.fb, start_ns)
        out = self._control(run, got_feedback, start_ns)
        self._record(run, run.k, 0, start_ns, got_feedback, out)
        run.k += 1

    def _period(self, run: LoopRun) -> None:
        """Real time: sample k's control, then SYNC k+1 at its deadline; one wake-up a period.

        SYNC k went out a period ago and its answers are in by now: wake at the deadline of
        SYNC k+1, collect them (what is buffered; a missing one coasts), step the controller on
        sample k, send its command and SYNC k+1 in one write, then record. ros2_control's
        read → update → write, with the bus's arrival stamps for the round trip: the loop does
        not wait for the answers, and sleeps once a period instead of twice.
        """
        k = run.k
        # a process frozen while it slept sends nothing it computed before the freeze: nothing is
        # computed before the wake-up, and the stall check runs after it (_catch_up_to_send)
        self._k = k + 1  # (while it sleeps to the deadline of SYNC k+1)
        deadline_ns = run.t0_ns + (k + 1) * self.period_ns
        self._sleep_until(deadline_ns)
        self._k = k
        start_ns = time.monotonic_ns()
        # a stall past the limit stops before anything is judged on bookkeeping it froze (the drives'
        # heartbeats wait unread in the socket, and would look a stall's length old)
        self._check_stall(start_ns - deadline_ns)
        lane = self._lane
        if lane is not None and k > run.k0 and run.sent_k == k and self._lane_period(run, lane, k, deadline_ns, start_ns):
            return
        got_feedback = self._collect(run, start_ns) if k > run.k0 else True
        late_ns = 0
        if k > run.k0 and got_feedback:
            self._check_drives(run.fb, start_ns)
            late_ns, send_delay = self._sample_timing(run, k, run.fb.sync_sent_ns)
            self._book_sample_timing(run, late_ns, send_delay)
        run.wake_ns = start_ns
        # SYNC k+1, which carries this command, leaves the usual delay after this wake-up
        out = self._control(run, got_feedback, start_ns, late_ns, start_ns - deadline_ns + run.send_delay_ns)
        run.k += 1
        if run.k < run.n:
            self._catch_up_to_send(run)
            self._send(run)
        self._record(run, k, deadline_ns, start_ns, got_feedback, out)

    def _lane_period(self, run: LoopRun, lane: CycleLane, k: int, deadline_ns: int, start_ns: int) -> bool:
        """:meth:`_period` after its wake-up with collect, control and the codec as one compiled call
        (:class:`~spray_hil.drivers.cycle_lane.CycleLane`); the same checks, books and sends around it.

        False: the cycle is not a plain one (a heartbeat or another frame came with the answers, one
        is missing or stale, a drive is in FAULT); nothing was changed, :meth:`_period` runs it.
        """
        period = self.period_ns
        # what the Python path books before its step, booked only once the lane has taken the cycle
        late_ns, send_delay = self._sample_timing(run, k, lane.sync_sent_ns)
        try:
            if not lane.step(k, k * period, late_ns, start_ns - deadline_ns + send_delay):
                return False
        except BusError as exc:
            raise SafetyStop("bus_lost", f"bus link lost: {exc}", start_ns) from exc
        fb = run.fb = lane.feedback(k)
        self._last_feedback_ns = fb.received_ns
        run.missed = 0
        self._book_sample_timing(run, late_ns, send_delay)
        run.wake_ns = start_ns
        if k % self._health_every == 0:
            self._check_heartbeats(start_ns)
        out = lane.output()
        if lane.held:
            run.stale_commands += 1
        self._judge_output(run, out, start_ns, measured=True)
        run.k += 1
        if run.k < run.n:
            next_deadline_ns = run.t0_ns + run.k * period
            if lane.refused or time.monotonic_ns() - next_deadline_ns >= period:
                # a stall since the wake-up (coast, as _catch_up_to_send does), or a voltage the
                # codec refuses (the driver's path says why): what the lane encoded is not sent
                lane.discard()
                self._catch_up(run, next_deadline_ns)
                self._send(run)
            else:
                try:
                    lane.send(run.k)
                except BusError as exc:
                    raise SafetyStop("bus_lost", f"bus link lost: {exc}", time.monotonic_ns()) from exc
                run.sent_k = run.k
        else:
            lane.discard()  # the run's last sample: nothing is sent after it (the safe stop's frames follow)
        self._record(run, k, deadline_ns, start_ns, True, out)
        return True

    def _catch_up_to_send(self, run: LoopRun) -> None:
        """Before SYNC ``run.k`` leaves: if its deadline is a period or more behind, coast the periods
        instead (:meth:`_catch_up`).

        Less late, it leaves late (a late wake-up, a preemption while computing): the drives sample
        when it comes, and the next cycle tells the controller so (``late_ns``), whose observer
        propagates over the interval the samples really ended. Half a period late, the cycle is
        counted in ``late_samples``; it is not an overrun (no period is lost).
        """
        self._catch_up(run, run.t0_ns + run.k * self.period_ns)

    def _send(self, run: LoopRun) -> None:
        """The command and SYNC ``run.k`` (real time); a heartbeat still unheard leaves it unsent (its sample is missing)."""
        if run.k >= run.n:
            return
        self._k = run.k
        try:
            self.drives.send_cycle(run.command, run.k)
            run.sent_k = run.k
        except TimeoutError_ as exc:
            run.unsent = exc
        except BusError as exc:
            raise SafetyStop("bus_lost", f"bus link lost: {exc}", time.monotonic_ns()) from exc

    def _collect(self, run: LoopRun, start_ns: int) -> bool:
        """Sample ``run.k``'s answers, sent a period ago (real time); False if one is missing (coast)."""
        if run.sent_k != run.k:
            exc, run.unsent = run.unsent or TimeoutError_(f"cycle {run.k}: no SYNC was sent"), None
            self._watch_feedback(run, start_ns, exc)
            return False
        # what is already received, and at most until the feedback timeout after the SYNC's deadline
        wait_ns = run.t0_ns + run.k * self.period_ns + run.timeout_ns - start_ns
        return self._feedback(run, start_ns, self.drives.collect, run.k, wait_ns if wait_ns > 0 else 1)

    def _feedback(self, run: LoopRun, start_ns: int, fetch: Callable[..., WheelFeedback], *args: int | WheelCommand | None) -> bool:
        """``run.fb = fetch(*args)``; False if a feedback is missing (to _watch_feedback: coast or stop)."""
        try:
            run.fb = fetch(*args)
            self._last_feedback_ns = run.fb.received_ns
        except TimeoutError_ as exc:
            self._watch_feedback(run, start_ns, exc)
            return False
        except BusError as exc:
            raise SafetyStop("bus_lost", f"bus link lost: {exc}", start_ns) from exc
        run.missed = 0
        return True

    def _catch_up(self, run: LoopRun, deadline_ns: int) -> int:
        """After a stall of this process: coast through the lost periods; returns the new deadline.

        The drives' physics ran on without us. The controller coasts through the
        lost periods on its model (no bus I/O) and the loop resumes on the clock;
        a stall longer than ``max_stall_s`` is a safety stop.
        """
        behind = (time.monotonic_ns() - deadline_ns) // self.period_ns
        if behind < 1 or run.k <= run.k0:
            return deadline_ns
        self._check_stall(behind * self.period_ns)
        # a stall that runs past the scenario's end only costs the periods that were left
        behind = min(int(behind), run.n - run.k)
        if behind < 1:
            return deadline_ns
        self._coast(run, behind)
        run.overruns += int(behind)
        return run.t0_ns + run.k * self.period_ns

    def _coast(self, run: LoopRun, periods: int) -> None:
        """``periods`` cycles on the controller's model alone (no bus I/O); the last one's command is sent next."""
        for _ in range(periods):
            coasted = self._step(run.k * self.period_ns, None)
            run.k += 1
        run.command = WheelCommand(coasted[0], coasted[1])

    def _sleep_until(self, deadline_ns: int) -> None:
        sleep_until(deadline_ns, self.hil.loop.spin_us * 1000)

    def _exchange(self, run: LoopRun, start_ns: int) -> bool:
        """Cycle k−1's command out, SYNC k, both feedbacks in (lockstep); False if feedback is missing (coast)."""
        if run.k <= run.k0:  # the first cycle's feedback came with the startup SYNC
            return True
        return self._feedback(run, start_ns, self.drives.cycle, run.command, run.k, run.timeout_ns)

    def _control(self, run: LoopRun, got_feedback: bool, start_ns: int, late_ns: float = 0,
                 next_late_ns: float = 0) -> list[float]:
        """The controller's step (on a lost feedback it coasts one period on its model).

        The feedback says what each drive did at this SYNC (``cmd_fresh``, its state): the
        controller's model is driven by the voltage actually applied, so a late or lost command
        is not mistaken for a disturbance. ``late_ns``: the sample's time after its deadline,
        ``next_late_ns`` the next SYNC's expected one (real time; the observer's intervals).
        """
        applied = None
        if got_feedback:
            fb = run.fb
            applied = (drive_output(fb.drive_state[0], fb.cmd_fresh[0]), drive_output(fb.drive_state[1], fb.cmd_fresh[1]))
            if run.k > run.k0 and DriveOutput.HELD in applied:
                run.stale_commands += 1
        out = self._step(run.k * self.period_ns, run.fb.counts if got_feedback else None, applied, late_ns, next_late_ns)
        self._judge_output(run, out, start_ns, got_feedback)
        return out

    def _judge_output(self, run: LoopRun, out: list[float], start_ns: int, measured: bool) -> None:
        """The step's output ``out`` judged — a non-finite one, or (on a measured cycle) a diverged
        estimate, is a safety stop before anything is sent — and made the command to send."""
        if out[FLAT_NONFINITE]:
            raise SafetyStop("controller", FLAT_FAULT, start_ns)
        if measured:
            self._check_estimate(run, out, start_ns)
        run.command = WheelCommand(out[0], out[1])

    def _sample_timing(self, run: LoopRun, k: int, sent_ns: int) -> tuple[int, float]:
        """Sample k's time after its deadline, and the wake-up → write delay's moving average with its SYNC's.

        The drives sampled when the SYNC left (``sent_ns``): a wake-up or a preemption before its write
        put the sample off the grid, and the observer propagates over the interval the samples really ended.
        """
        late_ns = sent_ns - (run.t0_ns + k * self.period_ns)
        send_delay = run.send_delay_ns
        delay = sent_ns - run.wake_ns  # from the wake-up that sent it to its write
        if 0 <= delay < self.period_ns // 2:
            send_delay += (delay - send_delay) * SEND_DELAY_GAIN
        return late_ns, send_delay

    def _book_sample_timing(self, run: LoopRun, late_ns: int, send_delay_ns: float) -> None:
        """:meth:`_sample_timing`'s figures into the run: a sample half a period late or more counted."""
        if late_ns >= self.period_ns // 2:
            run.late_samples += 1
        run.send_delay_ns = send_delay_ns

    def _record(self, run: LoopRun, k: int, deadline_ns: int, start_ns: int, got_feedback: bool, out: list[float]) -> None:
        """Sample k's timing, its row to the books and the sinks (:class:`~spray_hil.runtime.cycle_books.CycleBooks`),
        history, ``on_cycle``.

        Real time: ``jitter`` is the period's wake-up lateness, ``compute`` its work from the wake-up
        (collect, control, send, this); lockstep: feedback read → recorded.
        """
        done = time.monotonic_ns()
        fb = run.fb
        jitter = start_ns - deadline_ns if not self.lockstep else 0
        latency = fb.received_ns - fb.sync_sent_ns if got_feedback else -1
        compute = done - (fb.received_ns if self.lockstep else start_ns)
        run.books.book(k, out, fb, jitter, latency, compute, run.overruns)
        if self.keep_history:
            run.history_u.append((out[0], out[1]))
            run.history_c.append(fb.counts)
        if self._on_cycle is not None:
            self._on_cycle(k, output_of_flat(out))

    # ---------------------------------------------------------------- result

    def _result(self, run: LoopRun, stop: SafetyStop | None) -> LoopResult:
        """The summary from the streamed metrics and histograms; the trace is the last window."""
        books = run.books
        books.flush()
        cpu = time.process_time_ns() - run.cpu0_ns
        trace = books.trace.trace()
        cycles = books.metrics.n
        metrics: dict[str, Any] = books.metrics.result()
        wall = (time.monotonic_ns() - run.t0_ns - run.k0 * self.period_ns) * 1e-9 if cycles else math.nan
        timing = {
            "time_mode": self.hil.loop.time_mode,
            "rate_hz": self.cfg.controller.rate_hz,
            "cycles": cycles,
            "achieved_rate_hz": cycles / wall if cycles and wall > 0 else math.nan,
            "overruns": run.overruns,
            "missed_feedback": run.total_missed,
            "stale_commands": run.stale_commands,
            "late_samples": run.late_samples,
            # real time: cycles run as one compiled call (drivers/cycle_lane.py), the rest in Python
            "compiled_cycles": 0 if self._lane is None else self._lane.taken,
            "startup_syncs": self.startup_syncs,
            **books.timing(),
            "cpu_us_per_cycle": cpu / max(cycles, 1) / 1e3,
        }
        fault = "" if stop is None else stop.reason
        return LoopResult(cycles, metrics, timing, fault, self._stop_reason, trace, run.history_u, run.history_c)
