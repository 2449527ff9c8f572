"""ControlLoop in process: real python-can virtual buses, the virtual drives, real sinks of values.

What the steps hand the sinks, and the one safety-stop path: each detection
ends in a SafetyStop (a DriveFaultError), recorded once, with zero volts and
DISABLE on the bus after it.
"""

from __future__ import annotations

import pickle
import threading
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from spray_hil.config import Config, load_config_file
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import frame_to_message, message_to_frame
from spray_hil.errors import DriveFaultError, SafetyStop
from spray_hil.frames import CanFrame
from spray_hil.protocol import NmtCommand, NmtCommandCode, VoltageCommand, decode, encode
from spray_hil.hil_config import HilConfig
from spray_hil.runtime.loop import ControlLoop
from spray_hil.simulator import simulate
from spray_hil.state import LoopState
from spray_hil.virtual_bus.drive_sim import VirtualDrives

from spray_hil.runtime.rig import config_with_hil

DURATION_S = 0.2


class ListSink:
    """A LoopSink that keeps what it is handed."""

    def __init__(self) -> None:
        self.states: list[LoopState] = []
        self.faults: list[tuple[int, str, str, str]] = []
        self.events: list[str] = []

    def log_state(self, state: LoopState) -> None:
        self.states.append(state)

    def log_fault(self, t_ns: int, source: str, code: str, reason: str) -> None:
        self.faults.append((t_ns, source, code, reason))

    def log_frame(self, direction: str, frame: CanFrame) -> None:
        pass

    def log_event(self, t_ns: int, name: str, data: Mapping[str, Any]) -> None:
        self.events.append(name)


@pytest.fixture
def setup(tmp_path: Path) -> tuple[Config, HilConfig]:
    cfg = load_config_file(config_with_hil("asr", out_dir=tmp_path, hil={"loop": {
        "time_mode": "lockstep", "startup_timeout_s": 0.2, "lockstep_feedback_timeout_s": 0.5}}))
    return cfg, cfg.hil


@pytest.fixture
def channel() -> str:
    return f"loop-{uuid.uuid4().hex}"


@pytest.fixture
def drives(setup: tuple[Config, HilConfig], channel: str) -> Iterator[VirtualDrives]:
    cfg, hil = setup
    sim = VirtualDrives(can.Bus(interface="virtual", channel=channel), cfg, "straight", hil.protocol,
                        hil.drive_logic, "lockstep")
    thread = threading.Thread(target=sim.serve, daemon=True)
    thread.start()
    yield sim
    sim.close()
    thread.join(5)


@pytest.fixture
def sniffer(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


def _decoded(bus: can.BusABC, hil: HilConfig) -> list[Any]:
    out = []
    while (msg := bus.recv(timeout=0.05)) is not None:
        out.append(decode(message_to_frame(msg), hil.protocol))
    return out


def _assert_safe_stop_after(frames: list[Any]) -> None:
    """The bus's last word from the controller: 0 V without enable to both drives, then DISABLE."""
    commands = [i for i, m in enumerate(frames) if isinstance(m, VoltageCommand)]
    last_two = [frames[i] for i in commands[-2:]]
    assert len(last_two) == 2 and all(c.voltage_v == 0.0 and not c.enable for c in last_two), last_two
    disables = [i for i, m in enumerate(frames) if isinstance(m, NmtCommand) and m.command is NmtCommandCode.DISABLE]
    assert disables and disables[-1] > commands[-1]


def test_states_reach_every_sink_once_per_cycle_and_match_the_simulator(
    setup: tuple[Config, HilConfig], channel: str, drives: VirtualDrives,
) -> None:
    cfg, hil = setup
    tele, rec = ListSink(), ListSink()
    with CanDrivePair(can.Bus(interface="virtual", channel=channel), hil.protocol) as pair:
        res = ControlLoop(cfg, hil, "straight", pair, duration_s=DURATION_S, telemetry=tele, recorder=rec,
                          keep_history=True, install_signal_handlers=False).run()
    n = round(DURATION_S * cfg.controller.rate_hz)
    assert res.cycles == n and res.fault == "" and tele.faults == rec.faults == []
    assert tele.states == rec.states and [s.cycle for s in rec.states] == list(range(n))
    assert [s.t_ns for s in rec.states] == [k * cfg.controller.period_ns for k in range(n)]
    u = np.array(res.commands)
    assert np.array_equal(u, [(s.left.voltage_v, s.right.voltage_v) for s in rec.states])
    assert np.array_equal(u, simulate(cfg, "straight", DURATION_S).trace.voltage_v)  # the sinks change nothing
    assert all(s.latency_ns >= 0 and s.jitter_ns == 0 and s.overruns == 0 for s in rec.states)
    assert res.timing["cycles"] == n and res.timing["missed_feedback"] == 0 and res.timing["overruns"] == 0


def test_no_drives_is_a_startup_safety_stop_recorded_once(
    setup: tuple[Config, HilConfig], channel: str, sniffer: can.BusABC,
) -> None:
    cfg, hil = setup
    sink = ListSink()
    with CanDrivePair(can.Bus(interface="virtual", channel=channel), hil.protocol) as pair:
        loop = ControlLoop(cfg, hil, "straight", pair, duration_s=DURATION_S, recorder=sink,
                           install_signal_handlers=False)
        with pytest.raises(SafetyStop) as caught:
            loop.run()
    stop = caught.value
    assert isinstance(stop, DriveFaultError) and stop.code == "startup"
    assert str(stop) == stop.reason and stop.reason.startswith("drives did not answer at startup")
    again = pickle.loads(pickle.dumps(stop))
    assert (again.code, again.reason, again.t_ns) == (stop.code, stop.reason, stop.t_ns)
    assert [(s, c, r) for _, s, c, r in sink.faults] == [("controller", "startup", stop.reason)]
    assert loop.fault_detail is not None and loop.fault_detail["code"] == "startup"
    assert loop.fault_detail["drive_states_at_stop"] is None  # nobody answered the stop either
    assert loop.last_result is not None and loop.last_result.cycles == 0 and loop.last_result.fault == stop.reason
    # no drive ever announced a session, so none can be addressed: nothing that could move one went out
    frames = _decoded(sniffer, hil)
    assert not [m for m in frames if isinstance(m, VoltageCommand)]
    assert not [m for m in frames if isinstance(m, NmtCommand) and m.command is NmtCommandCode.ENABLE]


def test_a_drive_fault_mid_run_stops_at_the_next_feedback(
    setup: tuple[Config, HilConfig], channel: str, drives: VirtualDrives, sniffer: can.BusABC,
) -> None:
    cfg, hil = setup
    sink = ListSink()
    operator = can.Bus(interface="virtual", channel=channel)

    def estop_at_20(k: int, _out: Any) -> None:
        if k == 20:  # an emergency stop from elsewhere on the bus: the drives latch FAULT
            operator.send(frame_to_message(encode(NmtCommand(NmtCommandCode.ESTOP), hil.protocol)))

    try:
        with CanDrivePair(can.Bus(interface="virtual", channel=channel), hil.protocol) as pair:
            loop = ControlLoop(cfg, hil, "straight", pair, duration_s=DURATION_S, telemetry=sink,
                               on_cycle=estop_at_20, install_signal_handlers=False)
            with pytest.raises(DriveFaultError) as caught:
                loop.run()
    finally:
        operator.shutdown()
    stop = caught.value
    assert isinstance(stop, SafetyStop) and stop.code == "drive_fault"
    assert stop.reason.startswith("left drive reports FAULT"), stop.reason
    assert loop.cycle_reached == 21 and loop.fault_detail is not None and loop.fault_detail["cycle"] == 21
    assert [c for _, _, c, _ in sink.faults] == ["drive_fault"]
    assert [s.cycle for s in sink.states] == list(range(21))  # the faulted cycle is not controlled
    assert loop.last_result is not None and loop.last_result.cycles == 21
    assert loop.fault_detail["drive_states_at_stop"] == ["FAULT", "FAULT"]
    _assert_safe_stop_after(_decoded(sniffer, hil))
