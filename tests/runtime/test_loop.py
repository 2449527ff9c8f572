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
from typing import Any, NamedTuple

import can
import numpy as np
import pytest

from spray_hil.config import Config, load_config_file
from spray_hil.controller_kernel import FLAT_SPEED, FLAT_WHEEL_R
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import frame_to_message, message_to_frame
from spray_hil.errors import DriveFaultError, SafetyStop
from spray_hil.frames import CanFrame
from spray_hil.protocol import NmtCommand, NmtCommandCode, VoltageCommand, decode, encode
from spray_hil.hil_config import HilConfig
from spray_hil.runtime.loop import ControlLoop
from spray_hil.simulator import simulate
from spray_hil.state import ROW_FIELDS, LoopState, state_from_row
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


class RowSink(ListSink):
    """A sink that takes rows (as the flight recorder and telemetry do); keeps them."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[tuple[Any, ...]] = []

    def log_state_row(self, row: tuple[Any, ...]) -> None:
        self.rows.append(row)


def test_the_row_a_cycle_hands_the_sinks_is_the_cycles_state_field_by_field(
    setup: tuple[Config, HilConfig], channel: str, drives: VirtualDrives,
) -> None:
    cfg, hil = setup
    rows, objs, outs = RowSink(), ListSink(), []
    with CanDrivePair(can.Bus(interface="virtual", channel=channel), hil.protocol) as pair:
        ControlLoop(cfg, hil, "straight", pair, duration_s=DURATION_S, telemetry=rows, recorder=objs,
                    install_signal_handlers=False, on_cycle=lambda k, out: outs.append(out)).run()
    assert rows.states == [] and len(rows.rows) == len(objs.states) == len(outs) > 0
    g = 1.0 / cfg.drive.gear_ratio
    for row, state, out in zip(rows.rows, objs.states, outs):
        assert state_from_row(row) == state  # the other sink was handed the LoopState of the same row
        by_name = dict(zip((n for n, _ in ROW_FIELDS), row))
        for side, wheel, internals, volts in (("left", state.left, out.left, out.voltage_v[0]),
                                              ("right", state.right, out.right, out.voltage_v[1])):
            assert by_name[f"{side}.voltage_v"] == wheel.voltage_v == volts == internals.voltage_v
            assert by_name[f"{side}.motor_angle_rad"] == internals.estimate.angle_rad
            assert by_name[f"{side}.wheel_speed_rad_s"] == internals.estimate.speed_rad_s * g
            assert by_name[f"{side}.sliding_s"] == internals.sliding_s
            assert by_name[f"{side}.drive_state"] == wheel.drive_state
        assert (state.x_m, state.y_m, state.theta_rad) == (out.pose.x_m, out.pose.y_m, out.pose.theta_rad)
        assert (state.err_x_m, state.err_y_m, state.err_theta_rad) == out.pose_error
        assert state.period_ns == cfg.controller.period_ns and state.fault == "" and not state.safe_state
    # the first cycle's counts come from the SYNC before ENABLE
    assert [s.left.drive_state for s in objs.states] == ["DISABLED"] + ["ENABLED"] * (len(outs) - 1)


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
    # and the record says which steps of the safe stop could not be done
    assert [f.split(":")[0] for f in loop.fault_detail["safe_stop_failed"]] == ["zero command", "disable"]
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


def _diverging_from(loop: ControlLoop, first: int, last: int) -> None:
    """From cycle ``first`` to ``last`` the controller reports an estimated speed just beyond the plausible."""
    real_step = loop._step  # the loop's step, its output as numbers (controller_kernel.FLAT_*)

    def diverging(t_ns: int, counts: Any, drive_output: Any = None, *times: float) -> Any:
        out = list(real_step(t_ns, counts, drive_output, *times))
        if first * loop.period_ns <= t_ns <= last * loop.period_ns:
            out[FLAT_WHEEL_R + FLAT_SPEED] = -1.01 * loop.speed_limit_rad_s
        return out

    loop._step = diverging  # type: ignore[method-assign]


def test_a_diverged_observer_is_a_safety_stop_before_its_command_is_sent(
    setup: tuple[Config, HilConfig], channel: str, drives: VirtualDrives, sniffer: can.BusABC,
) -> None:
    """An estimated motor speed no motor of this kind can reach, cycle after cycle, means the observer
    diverged (a loop starved of its periods did that in a soak on a loaded host: full-scale commands
    both ways for seconds); the loop stops in the safe state instead of steering the robot by it."""
    cfg, hil = setup
    sink = ListSink()
    cycles = hil.loop.max_speed_estimate_cycles
    with CanDrivePair(can.Bus(interface="virtual", channel=channel), hil.protocol) as pair:
        loop = ControlLoop(cfg, hil, "straight", pair, duration_s=DURATION_S, telemetry=sink,
                           install_signal_handlers=False)
        assert 4.0 * cfg.drive.supply_voltage_v * cfg.motor.no_load_speed_rad_s_per_v < loop.speed_limit_rad_s
        _diverging_from(loop, 20, 10**9)
        with pytest.raises(DriveFaultError) as caught:
            loop.run()
    stop = caught.value
    assert isinstance(stop, SafetyStop) and stop.code == "controller"
    assert stop.reason.startswith("right wheel's estimated motor speed -") and "observer has diverged" in stop.reason
    assert f"in {cycles} measured cycles in a row" in stop.reason
    assert [c for _, _, c, _ in sink.faults] == ["controller"]
    last = 20 + cycles - 1  # the cycle that stopped: neither recorded nor its command sent
    assert [s.cycle for s in sink.states] == list(range(last))
    _assert_safe_stop_after(_decoded(sniffer, hil))


def test_a_spike_of_the_speed_estimate_shorter_than_the_limit_does_not_stop_the_run(
    setup: tuple[Config, HilConfig], channel: str, drives: VirtualDrives,
) -> None:
    cfg, hil = setup
    with CanDrivePair(can.Bus(interface="virtual", channel=channel), hil.protocol) as pair:
        loop = ControlLoop(cfg, hil, "straight", pair, duration_s=DURATION_S, install_signal_handlers=False)
        _diverging_from(loop, 20, 20 + hil.loop.max_speed_estimate_cycles - 2)  # one cycle short, twice
        _diverging_from(loop, 40, 40 + hil.loop.max_speed_estimate_cycles - 2)
        result = loop.run()
    assert result.fault == "" and result.cycles == round(DURATION_S * cfg.controller.rate_hz)


class _HealthOnly:
    """A drive pair seen only through ``health()``: what the loop's heartbeat check reads."""

    def __init__(self, hb_age_ns: int, fb_age_ns: int | None) -> None:
        from spray_hil.drivers.base import DriveHealth, NodeHealth
        from spray_hil.protocol import DriveState, FaultFlags, Heartbeat

        hb = Heartbeat(1, DriveState.ENABLED, FaultFlags.NONE)
        fresh = NodeHealth(1, hb, 1_000_000, True, 1_000_000)
        stale = NodeHealth(2, hb, hb_age_ns, False, fb_age_ns)
        self._health = DriveHealth(True, (fresh, stale))

    def health(self) -> Any:
        return self._health


@pytest.mark.parametrize(("hb_age_ms", "fb_age_ms", "stops"), [
    (200, 2, False),    # one heartbeat lost on the bus, feedback every cycle: not a drive failure
    (260, 2, False),    # two in a row: a lost frame twice (once a day at 0.1 % loss)
    (440, 2, False),    # three in a row, with the next one late
    (460, 2, True),     # four in a row: its heartbeat producer is gone
    (160, 160, True),   # silent: no feedback either, stopped at 1.5 periods
    (160, None, True),  # never a feedback
])
def test_heartbeat_check_tolerates_lost_heartbeats_only_while_feedback_flows(
        tmp_path: Path, hb_age_ms: int, fb_age_ms: int | None, stops: bool) -> None:
    from spray_hil.drivers.base import WheelFeedback
    from spray_hil.protocol import DriveState

    cfg = load_config_file(config_with_hil("asr", out_dir=tmp_path, hil={"loop": {"time_mode": "realtime"}}))
    pair = _HealthOnly(hb_age_ms * 1_000_000, None if fb_age_ms is None else fb_age_ms * 1_000_000)
    loop = ControlLoop(cfg, cfg.hil, "straight", pair, install_signal_handlers=False)  # type: ignore[arg-type]
    assert cfg.hil.drive_logic.heartbeat_period_ns == 100_000_000
    fb = WheelFeedback(cycle=0, counts=(0, 0), raw_counts=(0, 0), current_a=(0.0, 0.0),
                       drive_state=(DriveState.ENABLED, DriveState.ENABLED), fault_flags=(0, 0),
                       sync_sent_ns=0, received_ns=0, cmd_fresh=(True, True))
    loop._k = 0  # a cycle on which the health is read
    if stops:
        with pytest.raises(SafetyStop, match="right drive heartbeat lost"):
            loop._check_drives(fb, 0)
    else:
        loop._check_drives(fb, 0)


def _realtime_drives(tmp_path: Path) -> tuple[Config, str, VirtualDrives, threading.Thread]:
    """A real-time config without warm-up or OS settings, and virtual drives serving its own ``virtual`` channel."""
    cfg = load_config_file(config_with_hil("asr", out_dir=tmp_path, hil={
        "loop": {"time_mode": "realtime", "warmup_s": 0.0, "feedback_timeout_fraction": 2.0,
                 "max_missed_feedback": 50, "max_stall_s": 0.25},
        "drive_logic": {"watchdog_timeout_ns": 300_000_000}, "realtime": {"enabled": False}}))
    channel = f"late-{uuid.uuid4().hex}"
    sim = VirtualDrives(can.Bus(interface="virtual", channel=channel), cfg, "straight", cfg.hil.protocol,
                        cfg.hil.drive_logic, "realtime")
    thread = threading.Thread(target=sim.serve, daemon=True)
    thread.start()
    return cfg, channel, sim, thread


def _handed(loop: ControlLoop) -> dict[int, tuple[bool, float, float]]:
    """What the loop hands its controller, by cycle: (a sample measured, its ``late_ns``, ``next_late_ns``)."""
    real_step, handed = loop._step, {}

    def step(t_ns: int, counts: Any, applied: Any = None, late_ns: float = 0, next_late_ns: float = 0) -> Any:
        handed[t_ns // loop.period_ns] = (counts is not None, late_ns, next_late_ns)
        return real_step(t_ns, counts, applied, late_ns, next_late_ns)

    loop._step = step  # type: ignore[method-assign]
    return handed


class _Overslept(NamedTuple):
    result: Any
    period_ns: int
    k: int  # the SYNC the late sleep was for
    syncs: list[int]  # the SYNC counters on the bus
    handed: dict[int, tuple[bool, float, float]]  # what the controller was handed (_handed)


def _oversleeping_once(tmp_path: Path, late_periods: float) -> _Overslept:
    """A 0.2 s real-time run whose one wake-up from cycle 30 on comes ``late_periods`` late."""
    from spray_hil.runtime import loop as loop_module

    cfg, channel, sim, thread = _realtime_drives(tmp_path)
    hil = cfg.hil
    sniffer = can.Bus(interface="virtual", channel=channel)
    try:
        with CanDrivePair(can.Bus(interface="virtual", channel=channel), hil.protocol) as pair:
            loop = ControlLoop(cfg, hil, "straight", pair, duration_s=0.2, install_signal_handlers=False)
            real_sleep = loop_module.sleep_until
            woke_late: list[int] = []

            def oversleep_once(deadline_ns: int) -> None:
                # this one wake-up comes late (a loaded machine may have coasted cycle 30 itself)
                if loop._k >= 30 and not woke_late:
                    woke_late.append(loop._k)
                    deadline_ns += int(late_periods * loop.period_ns)
                real_sleep(deadline_ns)

            loop._sleep_until = oversleep_once  # type: ignore[method-assign]
            handed = _handed(loop)
            result = loop.run()
    finally:
        sim.close()
        thread.join(5)
    syncs = [m.counter for m in _decoded(sniffer, hil) if type(m).__name__ == "Sync"]
    sniffer.shutdown()
    assert woke_late
    return _Overslept(result, loop.period_ns, woke_late[0], syncs, handed)


@pytest.mark.parametrize(("late_periods", "skipped"), [(1.2, 1), (3.3, 3)])
def test_a_late_wake_up_coasts_instead_of_sending_what_was_computed_before_it(
        tmp_path: Path, late_periods: float, skipped: int) -> None:
    """After a wake-up a period or more late nothing computed before it is sent: the periods slept
    through are coasted on the model (a command computed before a stall is stale)."""
    run = _oversleeping_once(tmp_path, late_periods)
    timing = run.result.timing
    # (a loaded machine may add to the lateness: 1.2 periods can become two, coasted as a stall)
    assert timing["overruns"] >= skipped
    assert timing["cycles"] + timing["overruns"] == 100  # the skipped periods are coasted, not lost
    for k in range(run.k, run.k + skipped):  # no SYNC (nor the command before it) for the periods slept through
        assert k % 256 not in run.syncs[1:], (k, run.syncs[25:40])


def test_a_wake_up_less_than_a_period_late_sends_its_sync_late_and_says_so(tmp_path: Path) -> None:
    """Woken 0.7 periods late the loop computes and sends SYNC k late, no period lost; the next cycle
    hands the controller that sample with its time (``late_ns`` ≥ 0.7 periods), the command before
    it was computed expecting it that late, and the other samples are on time."""
    run = _oversleeping_once(tmp_path, 0.7)
    period, k, handed = run.period_ns, run.k, run.handed
    if k % 256 not in run.syncs[1:]:
        # (a loaded machine can add the 0.3 periods that make it a stall: coasted, as the test above)
        assert run.result.timing["overruns"] >= 1 and handed[k - 1][2] >= 0.7 * period
        return
    # sent, late
    assert run.result.timing["late_samples"] >= 1
    assert handed[k - 1][2] >= 0.7 * period  # computed after the late wake-up, for a SYNC that late
    measured, late_ns, _ = handed[k]
    # (on a loaded machine its answer may miss the collect: the sample then coasts, with no time to say)
    if measured:
        assert 0.7 * period <= late_ns < period
    assert sum(1 for m, late, _ in handed.values() if m and late < period // 2) >= 10  # the others on time


def test_a_sync_sent_half_a_period_late_is_measured_at_its_time(tmp_path: Path) -> None:
    """Preempted after the loop's lateness check, before the SYNC's write: the drives sampled 0.7 periods
    off the grid, and the controller is handed that sample with its time (the observer's interval)."""
    import time

    cfg, channel, sim, thread = _realtime_drives(tmp_path)
    hil = cfg.hil
    try:
        with CanDrivePair(can.Bus(interface="virtual", channel=channel), hil.protocol) as pair:
            loop = ControlLoop(cfg, hil, "straight", pair, duration_s=0.2, install_signal_handlers=False)
            real_send = pair.send_cycle
            preempted: list[int] = []

            def preempted_once(command: Any, k: int) -> Any:
                if k >= 30 and not preempted:  # (a loaded machine may have coasted cycle 30 itself)
                    preempted.append(k)
                    time.sleep(0.7 * loop.period_ns / 1e9)
                return real_send(command, k)

            pair.send_cycle = preempted_once  # type: ignore[method-assign]
            handed = _handed(loop)
            result = loop.run()
    finally:
        sim.close()
        thread.join(5)
    # (on a loaded machine the answer to a SYNC sent that late may not be in by the collect: it is then
    # a missed feedback, and the sample coasts all the same)
    assert preempted and result.timing["late_samples"] + result.timing["missed_feedback"] >= 1
    measured, late_ns, _ = handed[preempted[0]]
    if measured:  # (its answer may miss the collect on a loaded machine: a missed feedback, coasted)
        assert late_ns >= 0.7 * loop.period_ns
        assert result.timing["late_samples"] >= 1
    assert sum(m for m, _, _ in handed.values()) >= 10  # the other cycles' samples were used


def test_real_time_wakes_once_a_period_and_never_waits_on_the_bus_in_one(tmp_path: Path) -> None:
    """Real time: one sleep per period, then the answers already received (collect), the command and
    the next SYNC (send_cycle); the blocking cycle() only at startup and at the safe stop."""
    cfg, channel, sim, thread = _realtime_drives(tmp_path)
    calls = {"sleep": 0, "cycle": 0, "send": 0, "collect": 0}
    try:
        with CanDrivePair(can.Bus(interface="virtual", channel=channel), cfg.hil.protocol) as pair:
            loop = ControlLoop(cfg, cfg.hil, "straight", pair, duration_s=0.2, install_signal_handlers=False)
            real = {"sleep": loop._sleep_until, "cycle": pair.cycle, "send": pair.send_cycle, "collect": pair.collect}

            def counted(name: str) -> Any:
                def call(*args: Any) -> Any:
                    calls[name] += 1
                    return real[name](*args)
                return call

            loop._sleep_until = counted("sleep")  # type: ignore[method-assign]
            pair.cycle, pair.send_cycle, pair.collect = counted("cycle"), counted("send"), counted("collect")  # type: ignore[method-assign]
            result = loop.run()
    finally:
        sim.close()
        thread.join(5)
    timing = result.timing
    periods = timing["cycles"] + timing["overruns"]
    assert periods == 100
    assert calls["cycle"] == 2  # startup's SYNC, the safe stop's
    # the stall's coasted periods are slept through at once
    assert calls["sleep"] == timing["cycles"]
    # (cycle() is send_cycle() then collect(): its two calls count there too)
    sent = calls["send"] - calls["cycle"]
    assert sent == 99 - timing["overruns"] and calls["collect"] == calls["send"]
