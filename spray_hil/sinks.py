"""What the control loop hands on: the typed sink protocol for telemetry and recording.

Pure: the loop and the supervisor talk to :class:`LoopSink` only; the Zenoh
publisher (:class:`~spray_hil.runtime.telemetry.TelemetryPublisher`), the MCAP
recorder (:class:`~spray_hil.runtime.recorder.FlightRecorder`) and
:class:`NullSink` implement it. Every method is called from the control loop's
thread and must return at once and never raise for a full queue or a dead
link: a sink that falls behind drops (and counts), it never slows control.

=================  =========================================================
``log_state``      one :class:`~spray_hil.state.LoopState` per control cycle (a sink may
                   also offer ``log_state_row``, taking the same state as one flat tuple,
                   :data:`~spray_hil.state.ROW_FIELDS`: the loop then builds no objects for it)
``log_fault``      a fault declared by ``source`` (the controller, a drive)
``log_frame``      one CAN frame sent ("tx") or received ("rx")
``log_event``      a named event with a JSON-serialisable object (supervisor)
=================  =========================================================
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol

from spray_hil.frames import CanFrame
from spray_hil.state import LoopState, StateRow, state_from_row


class LoopSink(Protocol):
    """Receives the control loop's records; see the module docstring for the contract."""

    def log_state(self, state: LoopState) -> None: ...

    def log_fault(self, t_ns: int, source: str, code: str, reason: str) -> None: ...

    def log_frame(self, direction: str, frame: CanFrame) -> None: ...

    def log_event(self, t_ns: int, name: str, data: Mapping[str, Any]) -> None: ...


class NullSink:
    """Takes every record and keeps none: the loop with neither telemetry nor a flight log."""

    def log_state(self, state: LoopState) -> None:
        pass

    def log_fault(self, t_ns: int, source: str, code: str, reason: str) -> None:
        pass

    def log_frame(self, direction: str, frame: CanFrame) -> None:
        pass

    def log_event(self, t_ns: int, name: str, data: Mapping[str, Any]) -> None:
        pass


class SinkFanout:
    """Hands each record to every one of ``sinks`` in order (``None`` entries are left out)."""

    def __init__(self, *sinks: LoopSink | None) -> None:
        self.sinks: tuple[LoopSink, ...] = tuple(s for s in sinks if s is not None)
        # per sink: its log_state_row if it takes rows, else None (it is handed the LoopState)
        self._row_takers: tuple[Callable[[StateRow], None] | None, ...] = tuple(
            getattr(s, "log_state_row", None) for s in self.sinks)

    @property
    def row_takers(self) -> tuple[Callable[[StateRow], None], ...] | None:
        """Every sink's ``log_state_row`` when they all take rows (the loop then calls them itself), else None."""
        if any(take is None for take in self._row_takers):
            return None
        return tuple(take for take in self._row_takers if take is not None)

    @property
    def empty(self) -> bool:
        """No sink at all: the loop then need not even build the records."""
        return not self.sinks

    def log_state(self, state: LoopState) -> None:
        for sink in self.sinks:
            sink.log_state(state)

    def log_state_row(self, row: StateRow) -> None:
        """The cycle's state as a row (spray_hil.state.ROW_FIELDS): sinks that take rows get it as
        it is, the others one LoopState built from it (once, shared)."""
        state: LoopState | None = None
        for sink, take_row in zip(self.sinks, self._row_takers):
            if take_row is not None:
                take_row(row)
            else:
                if state is None:
                    state = state_from_row(row)
                sink.log_state(state)

    def log_fault(self, t_ns: int, source: str, code: str, reason: str) -> None:
        for sink in self.sinks:
            sink.log_fault(t_ns, source, code, reason)

    def log_frame(self, direction: str, frame: CanFrame) -> None:
        for sink in self.sinks:
            sink.log_frame(direction, frame)

    def log_event(self, t_ns: int, name: str, data: Mapping[str, Any]) -> None:
        for sink in self.sinks:
            sink.log_event(t_ns, name, data)
