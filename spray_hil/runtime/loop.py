"""The real-time controller loop: the same TrackingController as offline, talking to drives.

One cycle k (deadline t0 + k·T on the monotonic clock in real time; as fast as
the drives answer in lockstep)::

    fb = drives.cycle(command from cycle k−1, k, timeout)   # all bus I/O of the cycle
    out = controller.step(k·T, fb.counts)                    # pure computation
    telemetry.offer(state); recorder.log_state(state)         # hand-offs, never blocking

Safety (docs/design.md §5; safety section of the README): feedback missing for ``max_missed_feedback``
cycles or (real time) for more than 1.5 drive heartbeat periods, a lost bus link, a drive in FAULT or a silent drive heartbeat, a
non-finite control output, or SIGINT/SIGTERM end the loop in the safe state —
zero voltage commanded, drives disabled, the reason recorded — and, for faults,
:class:`~spray_hil.errors.DriveFaultError` (exit status 3); ``fault_detail`` then
says what was detected when (monotonic ns) and when feedback was last complete.
A supervisor resumes a stopped run with ``start_cycle``/``start_pose``: the
reference continues from that cycle and odometry from that pose.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spray_hil.drivers.base import DrivePair, WheelCommand, WheelFeedback
from spray_hil.config import Config, ScenarioName
from spray_hil.controller import ControlOutput, TrackingController
from spray_hil.errors import BusError, DriveFaultError, TimeoutError_
from spray_hil.kinematics import Pose
from spray_hil.metrics import compute_metrics, path_errors
from spray_hil.protocol import DriveState
from spray_hil.hil_config import HilConfig
from spray_hil.simulator import TraceRecorder
from spray_hil.state import SCHEMA_VERSION, LoopState, WheelState
from spray_hil.trajectories import make_trajectory

TWO_PI = 2.0 * math.pi


@dataclass
class LoopResult:
    cycles: int
    metrics: dict[str, Any]
    timing: dict[str, Any]
    fault: str = ""
    stopped_by_signal: str = ""
    trace: Any = None
    commands: list[tuple[float, float]] = field(default_factory=list)
    counts: list[tuple[int, int]] = field(default_factory=list)


def _percentiles(values: np.ndarray, scale: float = 1e-3) -> dict[str, float]:
    if values.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    return {
        "p50": float(np.percentile(values, 50)) * scale,
        "p99": float(np.percentile(values, 99)) * scale,
        "max": float(values.max()) * scale,
    }


class ControlLoop:
    """Runs one scenario against a :class:`~spray_hil.drivers.base.DrivePair` and returns what happened."""

    def __init__(
        self, cfg: Config, hil: HilConfig, scenario: ScenarioName, drives: DrivePair, *,
        duration_s: float | None = None, telemetry: Any = None, recorder: Any = None,
        keep_history: bool = False, install_signal_handlers: bool = True,
        on_cycle: Callable[[int, ControlOutput], None] | None = None,
        start_cycle: int = 0, start_pose: Pose | None = None,
    ) -> None:
        self.cfg, self.hil, self.scenario, self.drives = cfg, hil, scenario, drives
        self.duration_s = cfg.scenario.duration_s if duration_s is None else duration_s
        self.telemetry, self.recorder = telemetry, recorder
        self.keep_history = keep_history
        self._signals = install_signal_handlers
        self._on_cycle = on_cycle
        self.trajectory = make_trajectory(scenario, cfg.scenario)
        self.controller = TrackingController(cfg, self.trajectory, self.trajectory.initial_pose)
        self.period_ns = cfg.controller.period_ns
        self.lockstep = hil.loop.time_mode == "lockstep"
        self._stop_reason = ""
        self._stop = threading.Event()
        self._wheel_per_motor = 1.0 / cfg.drive.gear_ratio
        self._rad_per_count = TWO_PI / cfg.drive.encoder_counts_per_rev
        self._health_every = max(1, round(10_000_000 / self.period_ns))
        if start_cycle < 0:
            raise ValueError(f"start_cycle must be >= 0, got {start_cycle}")
        self._k0, self._start_pose = start_cycle, start_pose
        self._k = start_cycle
        # a silent drive must be noticed within 1.5 of its heartbeat periods, however many
        # missed cycles the loop tolerates otherwise
        self.silence_limit_ns = int(1.5 * hil.drive_logic.heartbeat_period_ns)
        self._last_feedback_ns: int | None = None
        self.fault_detail: dict[str, Any] | None = None
        self.last_result: LoopResult | None = None

    @property
    def cycle_reached(self) -> int:
        """The cycle the loop was in when it ended (where a resumed run starts)."""
        return self._k

    def request_stop(self, reason: str) -> None:
        self._stop_reason = reason
        self._stop.set()

    # ----------------------------------------------------------------- safety

    def _fault(self, t_ns: int, code: str, reason: str) -> str:
        self.fault_detail = {
            "code": code, "reason": reason, "cycle": self._k, "detected_ns": time.monotonic_ns(),
            "last_feedback_ns": self._last_feedback_ns,
        }
        if self.recorder is not None:
            self.recorder.log_fault(t_ns, "controller", code, reason)
        if self.telemetry is not None:
            self.telemetry.offer_fault(t_ns, "controller", code, reason)
        return reason

    def _safe_stop(self) -> None:
        """Zero voltage with enable cleared, then disable; every step tolerates a dead bus."""
        self.controller.hold_zero()
        answer: WheelFeedback | None = None
        # the zero command leaves at once; waiting up to 50 ms for the answer costs nothing here
        wait_ns = max(self.period_ns, 50_000_000)
        for action in (lambda: self.drives.cycle(WheelCommand(0.0, 0.0, enable=False), self._k + 1, wait_ns), self.drives.disable):
            try:
                answer = action() or answer
            except (BusError, TimeoutError_, DriveFaultError, ValueError):
                pass
        if self.fault_detail is not None:
            # what the drives said in answer to the stop (e.g. FAULT after a watchdog trip)
            self.fault_detail["drive_states_at_stop"] = None if answer is None else [DriveState(s).name for s in answer.drive_state]
            self.fault_detail["drive_flags_at_stop"] = None if answer is None else list(answer.fault_flags)

    def _check_drives(self, fb: WheelFeedback) -> str:
        for side, state, flags in zip(("left", "right"), fb.drive_state, fb.fault_flags):
            if state == DriveState.FAULT:
                return f"{side} drive reports FAULT (flags 0x{flags:02X})"
        # heartbeats come every 100 ms: looking every ~10 ms bounds detection and spares the loop
        if not self.lockstep and self._k % self._health_every == 0:
            for side, node in zip(("left", "right"), self.drives.health().nodes):
                if node.last_heartbeat is not None and not node.heartbeat_alive:
                    return f"{side} drive heartbeat lost (last {node.heartbeat_age_ns / 1e6:.0f} ms ago)"
        return ""

    # ------------------------------------------------------------------- run

    def _sleep_until(self, deadline_ns: int) -> None:
        spin = self.hil.loop.spin_us * 1000
        while True:
            left = deadline_ns - time.monotonic_ns()
            if left <= 0:
                return
            if left > spin:
                time.sleep((left - spin) / 1e9)

    def _startup(self) -> WheelFeedback:
        timeout = int(self.hil.loop.startup_timeout_s * 1e9)
        self.drives.clear_fault()
        fb = self.drives.cycle(None, self._k0, timeout)
        self.controller.reset(fb.counts, self._start_pose)
        self.drives.enable()
        self._last_feedback_ns = fb.received_ns
        return fb

    def run(self) -> LoopResult:
        n = int(round(self.duration_s * 1e9 / self.period_ns))
        old_handlers = {}
        if self._signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old_handlers[sig] = signal.signal(sig, lambda s, _f: self.request_stop(signal.Signals(s).name))
        k0 = self._k0
        rec = TraceRecorder(max(n - k0, 0) + 1)
        # np.full writes every page now: the buffers are resident from the start, so the
        # process's memory stays flat for the whole run (zeros would be mapped lazily)
        jitter = np.full(max(n - k0, 0) + 1, 0, dtype=np.int64)
        latency = np.full_like(jitter, 0)
        compute = np.full_like(jitter, 0)
        history_u: list[tuple[float, float]] = []
        history_c: list[tuple[int, int]] = []
        fault, overruns, missed, total_missed, miss_start = "", 0, 0, 0, 0
        timeout_ns = int(self.hil.loop.lockstep_feedback_timeout_s * 1e9) if self.lockstep else max(
            1, int(self.hil.loop.feedback_timeout_fraction * self.period_ns)
        )
        self._k = k0
        cpu0 = time.process_time_ns()
        try:
            fb = self._startup()
            command: WheelCommand | None = None
            t0 = time.monotonic_ns() - k0 * self.period_ns
            k = k0
            while k < n and not self._stop.is_set():
                self._k = k
                deadline = t0 + k * self.period_ns
                if not self.lockstep:
                    behind = (time.monotonic_ns() - deadline) // self.period_ns
                    if behind >= 1 and k > k0:
                        # the process was stalled: the drives' physics ran on without us. Coast the
                        # controller through the lost periods (no bus I/O) and resume on the clock.
                        if behind * self.period_ns > self.hil.loop.max_stall_s * 1e9:
                            fault = self._fault(
                                time.monotonic_ns(), "overrun",
                                f"control loop stalled for {behind} periods ({behind * self.period_ns / 1e6:.1f} ms)",
                            )
                            break
                        for _ in range(int(behind)):
                            coasted = self.controller.step(k * self.period_ns, None)
                            k += 1
                        command = WheelCommand(coasted.voltage_v[0], coasted.voltage_v[1])
                        overruns += int(behind)
                        if k >= n:
                            break
                        self._k = k
                        deadline = t0 + k * self.period_ns
                    self._sleep_until(deadline)
                start = time.monotonic_ns()
                try:
                    if k > k0:  # the first cycle's feedback came with the startup SYNC
                        fb = self.drives.cycle(command, k, timeout_ns)
                        self._last_feedback_ns = fb.received_ns
                    missed = 0
                except TimeoutError_ as exc:
                    missed += 1
                    total_missed += 1
                    if missed >= self.hil.loop.max_missed_feedback:
                        fault = self._fault(start, "feedback_timeout", f"feedback missing for {missed} cycles: {exc}")
                        break
                    now = time.monotonic_ns()
                    if now - start > timeout_ns + self.hil.loop.max_stall_s * 1e9:
                        # this wait overran its timeout by a stall of ours (the stall check at the top
                        # of the loop judges it): the drives' silence is measured afresh from here
                        miss_start = now + self.period_ns
                    elif missed == 1:
                        miss_start = start
                    # silence counts from the last feedback, but not through a stall of our own
                    silent_ns = now - max(self._last_feedback_ns or start, miss_start - self.period_ns)
                    # stop before the next wait could take the silence past the limit
                    if not self.lockstep and silent_ns + timeout_ns > self.silence_limit_ns:
                        fault = self._fault(start, "feedback_timeout", (
                            f"feedback missing for {silent_ns / 1e6:.0f} ms ({missed} cycles; limit "
                            f"{self.silence_limit_ns / 1e6:.0f} ms = 1.5 heartbeat periods): {exc}"))
                        break
                    coast = True
                except BusError as exc:
                    fault = self._fault(start, "bus_lost", f"bus link lost: {exc}")
                    break
                else:
                    coast = False
                if k > k0 and not coast:
                    fault = self._check_drives(fb)
                    if fault:
                        self._fault(start, "drive_fault", fault)
                        break
                t_ns = k * self.period_ns
                # a lost feedback: the controller coasts one period on its model
                out = self.controller.step(t_ns, None if coast else fb.counts)
                if out.fault:
                    fault = self._fault(start, "controller", out.fault)
                    break
                command = WheelCommand(out.voltage_v[0], out.voltage_v[1])
                done = time.monotonic_ns()
                i = k - k0
                jitter[i] = start - deadline if not self.lockstep else 0
                latency[i] = fb.received_ns - fb.sync_sent_ns if not coast else -1
                compute[i] = done - fb.received_ns
                ref = self.trajectory.sample(t_ns * 1e-9)
                p = out.pose
                rec.add(t_ns * 1e-9, (p.x_m, p.y_m, p.theta_rad), (ref.x_m, ref.y_m, ref.theta_rad), 0.0,
                        out.voltage_v, fb.current_a, (out.left.sliding_s, out.right.sliding_s),
                        (out.left.estimate.speed_rad_s, out.right.estimate.speed_rad_s))
                if self.keep_history:
                    history_u.append(out.voltage_v)
                    history_c.append(fb.counts)
                if self.telemetry is not None or self.recorder is not None:
                    state = self._state(k, t_ns, out, ref, fb, int(jitter[i]), int(latency[i]), int(compute[i]), overruns)
                    if self.telemetry is not None:
                        self.telemetry.offer(state)
                    if self.recorder is not None:
                        self.recorder.log_state(state)
                if self._on_cycle is not None:
                    self._on_cycle(k, out)
                k += 1
            self._k = k
        except TimeoutError_ as exc:
            fault = self._fault(time.monotonic_ns(), "startup", f"drives did not answer at startup: {exc}")
        except BusError as exc:
            fault = self._fault(time.monotonic_ns(), "bus_lost", f"bus link lost: {exc}")
        finally:
            self._safe_stop()
            for sig, handler in old_handlers.items():
                signal.signal(sig, handler)
        cpu = time.process_time_ns() - cpu0
        trace = rec.trace()
        cycles = trace.t_s.size
        metrics: dict[str, Any] = {}
        if cycles > 1:
            trace = path_errors(trace, self.trajectory)
            metrics = compute_metrics(trace, self.cfg.scenario.settle_tolerance_m)
        wall = (time.monotonic_ns() - t0 - k0 * self.period_ns) * 1e-9 if cycles else math.nan
        timing = {
            "time_mode": self.hil.loop.time_mode,
            "rate_hz": self.cfg.controller.rate_hz,
            "cycles": cycles,
            "achieved_rate_hz": cycles / wall if cycles and wall > 0 else math.nan,
            "overruns": overruns,
            "missed_feedback": total_missed,
            "jitter_us": _percentiles(np.abs(jitter[:cycles])),
            "latency_us": _percentiles(latency[:cycles][latency[:cycles] >= 0]),
            "compute_us": _percentiles(compute[:cycles]),
            "cpu_us_per_cycle": cpu / max(cycles, 1) / 1e3,
        }
        result = LoopResult(cycles, metrics, timing, fault, self._stop_reason, trace, history_u, history_c)
        self.last_result = result  # also after a safety stop: what ran until then is still worth reporting
        if fault:
            raise DriveFaultError(fault)
        return result

    def _state(
        self, k: int, t_ns: int, out: ControlOutput, ref: Any, fb: WheelFeedback,
        jitter_ns: int, latency_ns: int, compute_ns: int, overruns: int,
    ) -> LoopState:
        wheels = []
        for i, w in enumerate((out.left, out.right)):
            e = w.estimate
            wheels.append(WheelState(
                e.angle_rad, e.angle_rad * self._wheel_per_motor, e.speed_rad_s, e.speed_rad_s * self._wheel_per_motor,
                w.desired_angle_rad, w.error_rad, w.error_rate_rad_s, w.error_accel_rad_s2, w.sliding_s,
                w.voltage_v, fb.current_a[i], DriveState(fb.drive_state[i]).name, int(fb.fault_flags[i]),
            ))
        p = out.pose
        ex, ey = ref.x_m - p.x_m, ref.y_m - p.y_m
        return LoopState(
            SCHEMA_VERSION, self.cfg.robot.name, t_ns, k, self.cfg.controller.kind, self.scenario,
            ref.x_m, ref.y_m, ref.theta_rad, p.x_m, p.y_m, p.theta_rad,
            out.pose_error[0], out.pose_error[1], out.pose_error[2], math.hypot(ex, ey),
            wheels[0], wheels[1], self.period_ns, jitter_ns, latency_ns, compute_ns, overruns, False, "",
        )
