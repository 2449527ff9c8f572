"""``spray-hil run --supervise``: outlive safety stops and lost links; resume only on request.

A plain ``spray-hil run`` ends at its first safety stop (exit status 3). Under
the supervisor the process stays up instead::

    RUNNING ──safety stop (drive fault, silent drive, stall)──► SAFE
    RUNNING ──bus link lost──► SAFE, disconnected ──reconnect (backoff)──► SAFE
    SAFE ──SIGUSR1 (operator re-enable)──► RUNNING   (resumes the reference where it stopped)
    any ──SIGINT / SIGTERM──► summary, exit

In SAFE the drives get no voltage: the stopping loop already commanded zero and
disabled them, the supervisor sends DISABLE again after every reconnect and
whenever a poll finds a drive ENABLED, and it never sends CLEAR_FAULT — a
latched drive fault stays latched until the operator's re-enable starts a new
:class:`~spray_hil.runtime.loop.ControlLoop` segment (whose startup clears
faults, enables and sends fresh commands). A SIGUSR1 is honoured only while
connected and safe; one that arrives while running or disconnected is dropped,
so that a stale request cannot restart the wheels after a reconnect.

While SAFE the link is polled (a SYNC every ``poll_period_s``) so a lost hub is
noticed and the drives' states are known. Reconnection attempts back off
exponentially (:class:`Backoff`); nothing spins on a dead socket.

Every transition is an event: printed to stderr as ``spray-hil supervise:
EVENT detail``, offered to ``on_event`` and handed to the sinks
(:class:`~spray_hil.sinks.LoopSink`: the flight recorder logs it; telemetry
does not stream events).
The run's summary lists the segments and events; ``fault`` is the safety stop
the process ended in ("" if it ended running or completed the scenario).

A supervised run may last a shift: each segment's loop holds fixed-size buffers
only (:mod:`spray_hil.runtime.loop`), and the supervisor keeps the latest
:data:`KEEP_EVENTS` events and :data:`KEEP_SEGMENTS` segments (the counts in the
summary cover all of them; the flight record has every event).
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from spray_hil.drivers.base import DrivePair
from spray_hil.config import Config, ScenarioName
from spray_hil.errors import BusError, DriveFaultError, TimeoutError_
from spray_hil.kinematics import Pose
from spray_hil.protocol import DriveState
from spray_hil.hil_config import HilConfig
from spray_hil.runtime.loop import ControlLoop
from spray_hil.sinks import LoopSink, SinkFanout

EventSink = Callable[[dict[str, Any]], None]
KEEP_EVENTS = 1000
KEEP_SEGMENTS = 100


@dataclass(frozen=True, slots=True)
class Backoff:
    """Delays between reconnection attempts: ``initial_s · factor^n``, capped at ``max_s``."""

    initial_s: float = 0.05
    factor: float = 2.0
    max_s: float = 2.0

    def __post_init__(self) -> None:
        if not (0 < self.initial_s <= self.max_s) or self.factor < 1.0:
            raise ValueError(f"Backoff needs 0 < initial_s <= max_s and factor >= 1, got {self}")

    def delays(self) -> Iterator[float]:
        delay = self.initial_s
        while True:
            yield delay
            delay = min(delay * self.factor, self.max_s)


class Supervisor:
    """Runs one scenario in segments of :class:`ControlLoop`, across faults and reconnects.

    ``open_drives()`` returns a fresh, connected :class:`DrivePair` or raises
    :class:`BusError` (it is retried with ``backoff``). Call :meth:`run` from
    the main thread to have SIGINT/SIGTERM stop it and SIGUSR1 re-enable.
    """

    def __init__(
        self, cfg: Config, hil: HilConfig, scenario: ScenarioName, open_drives: Callable[[], DrivePair], *,
        duration_s: float | None = None, telemetry: LoopSink | None = None,
        recorder: LoopSink | None = None, backoff: Backoff = Backoff(), poll_period_s: float = 0.1, poll_timeout_s: float = 0.05,
        install_signal_handlers: bool = True, on_event: EventSink | None = None, echo_events: bool = True,
    ) -> None:
        if poll_period_s <= 0 or poll_timeout_s <= 0:
            raise ValueError(f"poll_period_s ({poll_period_s}) and poll_timeout_s ({poll_timeout_s}) must be > 0")
        self.cfg, self.hil, self.scenario = cfg, hil, scenario
        self._open = open_drives
        self.duration_s = cfg.scenario.duration_s if duration_s is None else duration_s
        self.telemetry, self.recorder = telemetry, recorder
        self._sink = SinkFanout(telemetry, recorder)
        self.backoff = backoff
        self._poll_period_s, self._poll_timeout_ns = poll_period_s, int(poll_timeout_s * 1e9)
        self._signals = install_signal_handlers
        self._on_event, self._echo = on_event, echo_events
        self._stop = threading.Event()
        self._enable = threading.Event()
        self._stop_reason = ""
        self._loop: ControlLoop | None = None
        self._drives: DrivePair | None = None
        self.events: deque[dict[str, Any]] = deque(maxlen=KEEP_EVENTS)
        self.segments: deque[dict[str, Any]] = deque(maxlen=KEEP_SEGMENTS)
        self.event_counts: Counter[str] = Counter()
        self.segment_count = 0
        self._poll_k = 0
        self._drive_view = ""

    # --------------------------------------------------------------- requests
    def request_enable(self) -> None:
        """The operator's re-enable (SIGUSR1); acted on only while connected and safe."""
        self._enable.set()

    def request_stop(self, reason: str) -> None:
        self._stop_reason = reason
        self._stop.set()
        self._enable.set()  # wakes the idle wait
        loop = self._loop
        if loop is not None:
            loop.request_stop(reason)

    # ------------------------------------------------------------------ events
    def _event(self, name: str, detail: str = "", **data: Any) -> None:
        t_ns = time.monotonic_ns()
        event = {"t_ns": t_ns, "event": name, "detail": detail, **data}
        self.events.append(event)
        self.event_counts[name] += 1
        if self._echo:
            print(f"spray-hil supervise: {name} {detail}".rstrip(), file=sys.stderr, flush=True)
        self._sink.log_event(t_ns, f"supervisor.{name}", {"detail": detail})
        if self._on_event is not None:
            self._on_event(event)

    # -------------------------------------------------------------- connection
    def _connect(self) -> DrivePair | None:
        """Open the drives, backing off between attempts; None if stopped meanwhile."""
        attempts = 0
        for delay in self.backoff.delays():
            if self._stop.is_set():
                return None
            attempts += 1
            try:
                drives = self._open()
            except BusError as exc:
                if attempts == 1:
                    self._event("connect_failed", str(exc))
                if self._stop.wait(delay):
                    return None
                continue
            self._event("connected", f"after {attempts} attempt(s)", attempts=attempts)
            return drives
        raise AssertionError("unreachable: Backoff.delays() is endless")

    def _drop(self, reason: str) -> None:
        drives, self._drives = self._drives, None
        self._drive_view = ""
        self._event("link_lost", reason)
        if drives is not None:
            try:
                drives.close()
            except BusError:
                pass  # the link is already gone

    def _hold_safe(self, drives: DrivePair) -> None:
        """Disable the drives (no CLEAR_FAULT: a latched fault stays latched)."""
        drives.disable()

    def _poll(self, drives: DrivePair) -> None:
        """One SYNC without a command: is the link up, what state are the drives in."""
        self._poll_k += 1
        try:
            fb = drives.cycle(None, self._poll_k, self._poll_timeout_ns)
        except TimeoutError_:
            view = "silent"
        else:
            states = [DriveState(s).name for s in fb.drive_state]
            view = "/".join(states)
            if DriveState.ENABLED in fb.drive_state:
                self._hold_safe(drives)
        if view != self._drive_view:
            self._drive_view = view
            self._event("drives", view)

    # --------------------------------------------------------------------- run
    def _segment(self, drives: DrivePair, start_cycle: int, pose: Pose | None) -> tuple[bool, int, Pose | None]:
        """One ControlLoop from ``start_cycle``; returns (done, where it stopped, pose there)."""
        if self._stop.is_set():  # stopped before it began: do not enable the drives just to stop them
            return True, start_cycle, pose
        loop = ControlLoop(
            self.cfg, self.hil, self.scenario, drives, duration_s=self.duration_s, telemetry=self.telemetry,
            recorder=self.recorder, install_signal_handlers=False, start_cycle=start_cycle, start_pose=pose,
        )
        self._loop = loop
        if self._stop.is_set():  # a stop that raced the segment's creation
            loop.request_stop(self._stop_reason)
        self._event("running", f"from cycle {start_cycle}", cycle=start_cycle)
        seg: dict[str, Any] = {"start_cycle": start_cycle, "fault": "", "fault_detail": None, "stopped_by": ""}
        self.segment_count += 1
        try:
            result = loop.run()
        except DriveFaultError as exc:
            seg.update(fault=str(exc), fault_detail=loop.fault_detail, end_cycle=loop.cycle_reached)
            self.segments.append(seg)
            code = (loop.fault_detail or {}).get("code", "")
            self._event("safety_stop", str(exc), code=code, cycle=loop.cycle_reached)
            if code == "bus_lost":
                self._drop(str(exc))
            return False, loop.cycle_reached, loop.controller.pose
        finally:
            self._loop = None
        seg.update(end_cycle=loop.cycle_reached, stopped_by=result.stopped_by_signal,
                   metrics=result.metrics, timing=result.timing)
        self.segments.append(seg)
        done = not result.stopped_by_signal
        self._event("completed" if done else "stopped", result.stopped_by_signal, cycle=loop.cycle_reached)
        return True, loop.cycle_reached, loop.controller.pose

    def run(self) -> dict[str, Any]:
        old: dict[int, Any] = {}
        if self._signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, lambda s, _f: self.request_stop(signal.Signals(s).name))
            old[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda _s, _f: self.request_enable())
        armed = True  # starting the process is the operator's first enable
        next_cycle, pose, safe_fault, connects = 0, None, "", 0
        try:
            while not self._stop.is_set():
                if self._drives is None:
                    self._drives = self._connect()
                    if self._drives is None:
                        break
                    connects += 1
                    self._enable.clear()  # a request made while disconnected is stale
                    if connects > 1:
                        self._event("reconnected", f"connection {connects}")
                    if not armed:
                        try:
                            self._hold_safe(self._drives)
                        except BusError as exc:
                            self._drop(str(exc))
                            continue
                if armed:
                    armed = False
                    ended, next_cycle, pose = self._segment(self._drives, next_cycle, pose)
                    if ended:
                        safe_fault = ""
                        break
                    safe_fault = self.segments[-1]["fault"]
                    self._enable.clear()  # a request made while running is not a re-enable
                    continue
                try:
                    self._poll(self._drives)
                except BusError as exc:
                    self._drop(str(exc))
                    self._enable.clear()
                    continue
                if self._enable.wait(self._poll_period_s) and not self._stop.is_set():
                    self._enable.clear()
                    self._event("enable_requested", f"resuming at cycle {next_cycle}")
                    armed = True
        finally:
            if self._drives is not None:
                try:
                    self._drives.close()
                except BusError:
                    pass
                self._drives = None
            for sig, handler in old.items():
                signal.signal(sig, handler)
        return self._summary(safe_fault)

    def _summary(self, safe_fault: str) -> dict[str, Any]:
        last_ok = next((s for s in reversed(self.segments) if "metrics" in s), None)
        out: dict[str, Any] = dict(last_ok["metrics"]) if last_ok else {}
        if last_ok:
            out["timing"] = last_ok["timing"]
        count = self.event_counts.__getitem__
        out.update(
            supervised=True, fault=safe_fault, stopped_by=self._stop_reason,
            completed=bool(self.segments) and self.segments[-1].get("stopped_by") == "" and not self.segments[-1]["fault"],
            segments=list(self.segments), events=list(self.events), segment_count=self.segment_count,
            event_count=sum(self.event_counts.values()), reconnects=count("reconnected"),
            link_losses=count("link_lost"), safety_stops=count("safety_stop"),
        )
        return out
