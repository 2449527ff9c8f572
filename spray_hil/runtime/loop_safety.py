"""The control loop's safety checks and its safe stop, mixed into :class:`~spray_hil.runtime.loop.ControlLoop`.

What ends a run (the README's "Faults and safety"): a stall of the loop's own process longer
than ``max_stall_s``; feedback missing for ``max_missed_feedback`` cycles or (real time) for
longer than 1.5 drive heartbeat periods; a drive in FAULT, or a drive whose heartbeats stopped;
an estimated motor speed beyond any the motor can reach (a diverged observer). Each check
raises :class:`~spray_hil.errors.SafetyStop`; :meth:`ControlLoop.run` catches it in one place,
records it (:meth:`LoopSafety._declare_fault`) and stops in the safe state
(:meth:`LoopSafety._safe_stop`: zero volts without enable, then DISABLE, on a link that may be gone).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from spray_hil.config import Config
from spray_hil.controller_kernel import FLAT_SPEED, FLAT_WHEEL_L, FLAT_WHEEL_R
from spray_hil.drivers.base import DrivePair, WheelCommand, WheelFeedback
from spray_hil.errors import BusError, DriveFaultError, SafetyStop, TimeoutError_
from spray_hil.hil_config import HilConfig
from spray_hil.protocol import DriveState, describe_faults
from spray_hil.sinks import SinkFanout

#: heartbeats in a row a drive may lose on the bus while it answers every SYNC (docs/protocol.md).
#: Why three: a lost frame is ordinary (0.1 % on a real bus), and losses are independent, so k in a
#: row from one drive at 10 Hz come once per 0.1·1000^k s: one every ~100 s, two every ~28 hours —
#: a false safety stop a day on one robot, as a 10-minute soak here met — three every ~3 years,
#: four never. The feedback of every SYNC carries the drive's state, so a drive in FAULT still
#: stops the run at once; only the heartbeat producer's own failure is noticed later (450 ms).
HEARTBEATS_LOST_TOLERATED = 3

_SPEED_L, _SPEED_R = FLAT_WHEEL_L + FLAT_SPEED, FLAT_WHEEL_R + FLAT_SPEED  # the estimated motor speeds

if TYPE_CHECKING:
    from spray_hil.controller_kernel import AnyController
    from spray_hil.runtime.loop_run import LoopRun


class LoopSafety:
    """The checks of :class:`~spray_hil.runtime.loop.ControlLoop`, which sets up these attributes."""

    cfg: Config
    hil: HilConfig
    drives: DrivePair
    controller: AnyController
    lockstep: bool
    period_ns: int
    silence_limit_ns: int  # a silent drive: 1.5 heartbeat periods
    heartbeat_loss_limit_ns: int  # heartbeats missing while feedback flows
    speed_limit_rad_s: float  # an estimated motor speed beyond any the motor can reach
    fault_detail: dict[str, Any] | None
    _sink: SinkFanout
    _k: int
    _health_every: int
    _last_feedback_ns: int | None

    def _check_stall(self, late_ns: int) -> None:
        """A stall of this process longer than ``max_stall_s`` (whole periods of ``late_ns``): a safety stop."""
        behind = late_ns // self.period_ns
        if behind >= 1 and behind * self.period_ns > self.hil.loop.max_stall_s * 1e9:
            raise SafetyStop(
                "overrun", f"control loop stalled for {behind} periods ({behind * self.period_ns / 1e6:.1f} ms)",
                time.monotonic_ns(),
            )

    def _watch_feedback(self, run: LoopRun, start_ns: int, exc: TimeoutError_) -> None:
        """A missing feedback: coast one period, or stop if too many cycles or too long without."""
        run.missed += 1
        run.total_missed += 1
        if run.missed >= self.hil.loop.max_missed_feedback:
            raise SafetyStop("feedback_timeout", f"feedback missing for {run.missed} cycles: {exc}", start_ns)
        now = time.monotonic_ns()
        if now - start_ns > run.timeout_ns + self.hil.loop.max_stall_s * 1e9:
            # this wait overran its timeout by a stall of ours (the catch-up step judges
            # it): the drives' silence is measured afresh from here
            run.miss_start_ns = now + self.period_ns
        elif run.missed == 1:
            run.miss_start_ns = start_ns
        # silence counts from the last feedback, but not through a stall of our own
        silent_ns = now - max(self._last_feedback_ns or start_ns, run.miss_start_ns - self.period_ns)
        # stop before the next wait could take the silence past the limit
        if not self.lockstep and silent_ns + run.timeout_ns > self.silence_limit_ns:
            raise SafetyStop("feedback_timeout", (
                f"feedback missing for {silent_ns / 1e6:.0f} ms ({run.missed} cycles; limit "
                f"{self.silence_limit_ns / 1e6:.0f} ms = 1.5 heartbeat periods): {exc}"), start_ns)

    def _check_drives(self, fb: WheelFeedback, start_ns: int) -> None:
        """A drive in FAULT, or (real time) a drive whose heartbeat stopped: a safety stop."""
        if DriveState.FAULT in fb.drive_state:
            for side, state, flags in zip(("left", "right"), fb.drive_state, fb.fault_flags):
                if state == DriveState.FAULT:
                    raise SafetyStop("drive_fault", f"{side} drive reports FAULT: {describe_faults(flags)}", start_ns)
        # heartbeats come every 100 ms: looking every ~10 ms bounds detection and spares the loop
        if not self.lockstep and self._k % self._health_every == 0:
            self._check_heartbeats(start_ns)

    def _check_heartbeats(self, start_ns: int) -> None:
        """A drive whose heartbeat stopped (real time, every ``_health_every`` cycles): a safety stop."""
        try:
            nodes = self.drives.health().nodes
        except BusError as exc:
            raise SafetyStop("bus_lost", f"bus link lost: {exc}", time.monotonic_ns()) from exc
        for side, node in zip(("left", "right"), nodes):
            if node.last_heartbeat is None or node.heartbeat_alive:
                continue
            # a silent drive (no feedback either) stops the run at the driver's bound (1.5
            # heartbeat periods); a drive still answering every SYNC is only declared lost when
            # more of its heartbeats are missing in a row than lost frames explain
            # (HEARTBEATS_LOST_TOLERATED)
            fb_age = node.feedback_age_ns
            silent = fb_age is None or fb_age > self.silence_limit_ns
            assert node.heartbeat_age_ns is not None
            if silent or node.heartbeat_age_ns > self.heartbeat_loss_limit_ns:
                raise SafetyStop(
                    "drive_fault", f"{side} drive heartbeat lost (last {node.heartbeat_age_ns / 1e6:.0f} ms ago"
                    f"{', no feedback either' if silent else ''})", start_ns,
                )

    def _check_estimate(self, run: LoopRun, out: list[float], start_ns: int) -> None:
        """A diverged observer: an estimated motor speed beyond any the motor can reach, cycle after cycle.

        Judged on cycles with a measurement only: while the loop coasts, the estimate is the model's
        open-loop prediction, and the missing-feedback limits are what stop a long coast.
        """
        speed_l, speed_r, limit = out[_SPEED_L], out[_SPEED_R], self.speed_limit_rad_s
        if not (-limit < speed_l < limit and -limit < speed_r < limit):
            # a sample taken far off its time makes a spike of a cycle or three on a loaded machine; a
            # diverging observer stays beyond (its swings grow by a few per cent a cycle)
            run.implausible += 1
            if run.implausible >= self.hil.loop.max_speed_estimate_cycles:
                side, speed = ("left", speed_l) if not -limit < speed_l < limit else ("right", speed_r)
                raise SafetyStop("controller", (
                    f"{side} wheel's estimated motor speed {speed:.0f} rad/s is beyond any the motor can reach "
                    f"({self.hil.loop.max_speed_estimate_ratio:g} × its no-load speed at "
                    f"{self.cfg.drive.supply_voltage_v:g} V = {limit:.0f} rad/s) in {run.implausible} measured cycles in a row: "
                    "the observer has diverged"), start_ns)
        elif run.implausible:
            run.implausible = 0

    def _declare_fault(self, stop: SafetyStop) -> None:
        self.fault_detail = {
            "code": stop.code, "reason": stop.reason, "cycle": self._k, "detected_ns": time.monotonic_ns(),
            "last_feedback_ns": self._last_feedback_ns,
        }
        self._sink.log_fault(stop.t_ns, "controller", stop.code, stop.reason)

    def _safe_stop(self) -> None:
        """Zero voltage with enable cleared, then disable; every step tolerates a dead bus."""
        self.controller.hold_zero()
        answer: WheelFeedback | None = None
        # the zero command leaves at once; waiting up to 50 ms for the answer costs nothing here
        wait_ns = max(self.period_ns, 50_000_000)
        failed: list[str] = []
        for what, action in (
            ("zero command", lambda: self.drives.cycle(WheelCommand(0.0, 0.0, enable=False), self._k + 1, wait_ns)),
            ("disable", self.drives.disable),
        ):
            try:
                answer = action() or answer
            except (BusError, TimeoutError_, DriveFaultError, ValueError) as exc:
                # a dead bus or a silent drive: the next step is tried all the same (the drives'
                # watchdogs fall to 0 V without commands); what failed goes into the fault record
                failed.append(f"{what}: {exc}")
        if self.fault_detail is not None:
            if failed:
                self.fault_detail["safe_stop_failed"] = failed
            # what the drives said in answer to the stop (e.g. FAULT after a watchdog trip)
            self.fault_detail["drive_states_at_stop"] = None if answer is None else [DriveState(s).name for s in answer.drive_state]
            self.fault_detail["drive_flags_at_stop"] = None if answer is None else list(answer.fault_flags)
