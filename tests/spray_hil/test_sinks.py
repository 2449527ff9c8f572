"""The sink protocol: the null sink and the fan-out, with recording sinks made of real values."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from spray_hil.frames import CanFrame
from spray_hil.sinks import LoopSink, NullSink, SinkFanout
from spray_hil.state import LoopState, example_state


class ListSink:
    """Keeps every record in arrival order, tagged with the sink's name."""

    def __init__(self, name: str, log: list[tuple[Any, ...]]) -> None:
        self.name, self.log = name, log

    def log_state(self, state: LoopState) -> None:
        self.log.append((self.name, "state", state.cycle))

    def log_fault(self, t_ns: int, source: str, code: str, reason: str) -> None:
        self.log.append((self.name, "fault", t_ns, source, code, reason))

    def log_frame(self, direction: str, frame: CanFrame) -> None:
        self.log.append((self.name, "frame", direction, frame.arbitration_id))

    def log_event(self, t_ns: int, name: str, data: Mapping[str, Any]) -> None:
        self.log.append((self.name, "event", t_ns, name, dict(data)))


def _feed(sink: LoopSink) -> None:
    sink.log_state(example_state(cycle=7))
    sink.log_fault(11, "controller", "bus_lost", "bus link lost: x")
    sink.log_frame("tx", CanFrame(arbitration_id=0x101, data=b"\x01"))
    sink.log_event(12, "supervisor.running", {"detail": "from cycle 0"})


def test_fanout_hands_every_record_to_every_sink_in_order() -> None:
    log: list[tuple[Any, ...]] = []
    fan = SinkFanout(ListSink("a", log), None, ListSink("b", log))
    assert not fan.empty and len(fan.sinks) == 2
    _feed(fan)
    assert log == [
        ("a", "state", 7), ("b", "state", 7),
        ("a", "fault", 11, "controller", "bus_lost", "bus link lost: x"),
        ("b", "fault", 11, "controller", "bus_lost", "bus link lost: x"),
        ("a", "frame", "tx", 0x101), ("b", "frame", "tx", 0x101),
        ("a", "event", 12, "supervisor.running", {"detail": "from cycle 0"}),
        ("b", "event", 12, "supervisor.running", {"detail": "from cycle 0"}),
    ]


def test_fanout_of_nothing_is_empty_and_takes_records() -> None:
    fan = SinkFanout(None, None)
    assert fan.empty and fan.sinks == ()
    _feed(fan)


def test_null_sink_takes_every_record() -> None:
    sink = NullSink()
    _feed(sink)
    fan = SinkFanout(sink)
    assert not fan.empty  # an explicit null sink is a sink: the loop builds its records
    _feed(fan)


class RowTaker(ListSink):
    def log_state_row(self, row: tuple[Any, ...]) -> None:
        self.log.append((self.name, "row", row[3]))


def test_row_takers_are_handed_out_only_when_every_sink_takes_rows() -> None:
    """The loop's books call the sinks' log_state_row themselves only if no sink needs a LoopState built."""
    log: list[tuple[Any, ...]] = []
    a, b = RowTaker("a", log), RowTaker("b", log)
    takers = SinkFanout(a, None, b).row_takers
    assert takers is not None and [t.__self__ for t in takers] == [a, b]  # type: ignore[attr-defined]
    assert SinkFanout().row_takers == ()
    assert SinkFanout(a, ListSink("c", log)).row_takers is None
