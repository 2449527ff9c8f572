"""HIL end to end across real processes through the socketcand hub."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest

from spray_hil.bench.soak import BusSniffer
from spray_hil.config import load_config_file
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import TransportConfig
from spray_hil.protocol import DriveState, FaultFlags, Heartbeat, ProtocolConfig, decode
from spray_hil.protocol import FrameRejected
from spray_hil.runtime.loop import ControlLoop
from spray_hil.runtime.rig import (
    RELAXED_HIL,
    Child,
    config_with_hil,
    last_json,
    start_attached,
    start_controller,
    start_drives,
    start_hub,
    wait_until,
)
from spray_hil.simulator import simulate

PROTO = ProtocolConfig(voltage_limit_v=24.0)


@pytest.fixture
def hub():
    proc, port = start_hub()
    yield port
    proc.kill()


def test_lockstep_hil_matches_the_offline_simulator(hub: int, tmp_path: Path) -> None:
    """Three processes (hub, drives, this controller): same voltages as simulate(), bit for bit."""
    # a generous SYNC timeout: on a loaded machine a coasted cycle would (rightly) change the voltages
    cfg_path = config_with_hil("asr", {"loop": {"time_mode": "lockstep", "lockstep_feedback_timeout_s": 10.0}}, tmp_path)
    drives = start_drives(hub, "lockstep", config=cfg_path, scenario="curve")
    try:
        cfg = load_config_file(cfg_path)
        hil = cfg.hil
        transport = TransportConfig(interface="socketcand", host="127.0.0.1", port=hub, channel="can0")
        with CanDrivePair.open(transport=transport, protocol=hil.protocol) as pair:
            res = ControlLoop(cfg, hil, "curve", pair, duration_s=1.5, keep_history=True, install_signal_handlers=False).run()
    finally:
        drives.stop()
    sim = simulate(cfg, "curve", 1.5)
    u_hil = np.array(res.commands)
    assert u_hil.shape == sim.trace.voltage_v.shape
    assert np.array_equal(u_hil, sim.trace.voltage_v)
    assert np.abs(u_hil).max() > 1.0  # the robot really moved


def test_lockstep_hil_with_the_drives_on_the_hubs_bus_matches_offline(tmp_path: Path) -> None:
    """``drive-sim --host-bus`` (drives attached to the hub in one process): the same bits as simulate()."""
    cfg_path = config_with_hil("asr", {"loop": {"time_mode": "lockstep", "lockstep_feedback_timeout_s": 10.0}}, tmp_path)
    both, port = start_attached("lockstep", config=cfg_path, scenario="curve")
    try:
        cfg = load_config_file(cfg_path)
        hil = cfg.hil
        transport = TransportConfig(interface="sprayhub", host="127.0.0.1", port=port, channel="can0")
        with BusSniffer(port) as sniffer:  # a stock socketcand client sees the whole bus
            with CanDrivePair.open(transport=transport, protocol=hil.protocol) as pair:
                res = ControlLoop(cfg, hil, "curve", pair, duration_s=1.5, keep_history=True,
                                  install_signal_handlers=False).run()
    finally:
        done = both.stop()
    sim = simulate(cfg, "curve", 1.5)
    assert np.array_equal(np.array(res.commands), sim.trace.voltage_v)
    summary = last_json(done.stdout)
    assert summary["syncs"] == res.cycles + 1 and summary["hub"]["channels"]["can0"]["frames_routed"] > 4 * res.cycles
    ids = {f.arbitration_id for f in sniffer.frames}
    assert {PROTO.sync_id, PROTO.command_id(1), PROTO.feedback_id(2), PROTO.heartbeat_id(1)} <= ids


def _heartbeats(sniffer: BusSniffer, since_ns: int = 0) -> list[tuple[int, Heartbeat]]:
    out = []
    for frame in list(sniffer.frames):
        if frame.timestamp_ns < since_ns:
            continue
        try:
            msg = decode(frame, PROTO)
        except FrameRejected:
            continue
        if isinstance(msg, Heartbeat):
            out.append((frame.timestamp_ns, msg))
    return out


def _both(sniffer: BusSniffer, state: DriveState, since_ns: int = 0, flag: FaultFlags | None = None) -> bool:
    """Each drive's latest heartbeat since ``since_ns`` says ``state`` (with ``flag`` set)."""
    latest: dict[int, Heartbeat] = {}
    for _, hb in _heartbeats(sniffer, since_ns):
        latest[hb.node_id] = hb
    return set(latest) == set(PROTO.node_ids) and all(
        hb.state is state and (flag is None or hb.faults & flag) for hb in latest.values())


def _controller(cfg_path: Path, port: int, duration_s: float = 60) -> Child:
    """A real-time `spray-hil run` in its own process."""
    return start_controller(port, "realtime", "--duration", str(duration_s), "--no-telemetry", "--no-log", config=cfg_path)


def _running(sniffer: BusSniffer, ctrl: Child) -> None:
    """Until the controller drives both drives (ENABLED in their heartbeats); it must not have exited."""
    wait_until(lambda: not ctrl.running() or _both(sniffer, DriveState.ENABLED), 60, "both drives ENABLED")
    assert ctrl.running(), ctrl.stop()


def test_realtime_hil_tracks_the_line(hub: int, tmp_path: Path) -> None:
    cfg_path = config_with_hil("asr", RELAXED_HIL, tmp_path)
    drives = start_drives(hub, "realtime", config=cfg_path)
    try:
        run = _controller(cfg_path, hub, 5).wait(120)
    finally:
        code, out, _ = drives.stop()
    summary = last_json(run.stdout)
    assert run.returncode == 0, (summary.get("fault"), run.stderr[-2000:])
    timing = summary["timing"]
    assert timing["cycles"] + timing["overruns"] == 2500  # stalled periods are coasted, not lost
    # from 1 m off the line to on it, as seen by the controller's odometry: the offline simulator
    # ends 2.9 mm off; drives that sampled at their handling of a late SYNC (not at its time on
    # the bus) ended 0.07–0.68 m off on a loaded machine, their speed estimates spiking
    assert summary["final_position_error_m"] < 0.02
    assert last_json(out)["syncs"] == timing["cycles"] + timing["startup_syncs"]


WATCHDOG_NS = 100_000_000
# a loaded 2-core machine may delay the drive process's own watchdog check by tens of ms
WATCHDOG_MARGIN_NS = 150_000_000


def test_killed_controller_leaves_drives_at_zero_with_a_latched_fault(hub: int, tmp_path: Path) -> None:
    cfg_path = config_with_hil("asr", {"drive_logic": {"watchdog_timeout_ns": WATCHDOG_NS},
                                       "loop": RELAXED_HIL["loop"]}, tmp_path)
    drives = start_drives(hub, "realtime", config=cfg_path)
    with BusSniffer(hub) as sniffer:
        ctrl = _controller(cfg_path, hub)
        try:
            _running(sniffer, ctrl)
            ctrl.send_signal(signal.SIGKILL)
            killed_ns = time.monotonic_ns()
            ctrl.wait(10)
            wait_until(lambda: _both(sniffer, DriveState.FAULT, killed_ns, FaultFlags.WATCHDOG), 10,
                       "WATCHDOG faults in both heartbeats")
            seen_ns = time.monotonic_ns()
        finally:
            ctrl.kill()
            code, out, _ = drives.stop()
    summary = last_json(out)
    assert summary["states"] == ["FAULT", "FAULT"] and summary["output_voltage_v"] == [0.0, 0.0]
    assert any("WATCHDOG" in f for f in summary["faults"])
    for node in summary["nodes"]:
        # on the drive's own clock: latched one watchdog timeout after the last valid command
        after = node["fault_after_feed_ns"]
        print(f"node {node['node']}: watchdog latched {after / 1e6:.1f} ms after the last valid command; "
              f"FAULT seen on the bus {(seen_ns - killed_ns) / 1e6:.0f} ms after the kill")
        assert WATCHDOG_NS <= after <= WATCHDOG_NS + WATCHDOG_MARGIN_NS
    # and seen from outside: the kill's last command plus the watchdog, plus a heartbeat period and
    # the same margin for a loaded machine, bounds when both heartbeats say FAULT
    heartbeat_ns = load_config_file(cfg_path).hil.drive_logic.heartbeat_period_ns
    assert seen_ns - killed_ns <= WATCHDOG_NS + heartbeat_ns + WATCHDOG_MARGIN_NS + 1_000_000_000


def test_stopped_drive_endpoint_stops_the_controller(hub: int, tmp_path: Path) -> None:
    cfg_path = config_with_hil("asr", RELAXED_HIL, tmp_path)
    drives = start_drives(hub, "realtime", config=cfg_path)
    with BusSniffer(hub) as sniffer:
        ctrl = _controller(cfg_path, hub)
        try:
            _running(sniffer, ctrl)
            drives.kill()
            run = ctrl.wait(30)
        finally:
            ctrl.kill()
    assert run.returncode == 3
    summary = last_json(run.stdout)
    assert "feedback missing" in summary["fault"] or "heartbeat lost" in summary["fault"]
    assert "safety stop" in run.stderr


def test_sigterm_zeroes_and_disables_the_drives_before_exit(hub: int, tmp_path: Path) -> None:
    cfg_path = config_with_hil("asr", RELAXED_HIL, tmp_path)
    drives = start_drives(hub, "realtime", config=cfg_path)
    with BusSniffer(hub) as sniffer:
        ctrl = _controller(cfg_path, hub)
        try:
            _running(sniffer, ctrl)
            ctrl.send_signal(signal.SIGTERM)
            stopped_ns = time.monotonic_ns()
            run = ctrl.wait(30)
            # a heartbeat after the stop shows the drives' state as the controller left them
            wait_until(lambda: _both(sniffer, DriveState.DISABLED, stopped_ns), 10, "both drives DISABLED")
        finally:
            ctrl.kill()
            code, drive_out, _ = drives.stop()
    assert run.returncode == 0, run.stderr[-2000:]
    summary = last_json(run.stdout)
    assert summary["stopped_by"] == "SIGTERM" and summary["fault"] == ""
    drive = last_json(drive_out)
    # disabled on purpose, not by the watchdog: no fault latched, and nothing driven
    assert drive["states"] == ["DISABLED", "DISABLED"] and drive["output_voltage_v"] == [0.0, 0.0]
    assert not any("WATCHDOG" in f for f in drive["faults"])


def test_run_without_duration_runs_until_sigint_and_the_mcap_holds_every_cycle(hub: int, tmp_path: Path) -> None:
    """`spray-hil run` with no --duration: until SIGINT; summary with the streamed metrics, full record on disk."""
    from spray_hil.runtime.logread import read_log

    cfg_path = config_with_hil("asr", {"loop": {"time_mode": "lockstep", "lockstep_feedback_timeout_s": 10.0,
                                                "trace_window_s": 1.0}}, tmp_path)
    drives = start_drives(hub, "lockstep", config=cfg_path)
    log = tmp_path / "run.mcap"
    try:
        ctrl = start_controller(hub, "lockstep", "--no-telemetry", "--log", str(log), "--out", str(tmp_path / "fig"),
                                config=cfg_path)
        # more than the 1 s window (500 cycles) recorded: the loop is well under way
        wait_until(lambda: not ctrl.running() or (log.exists() and log.stat().st_size > 600_000), 120, "the log to grow")
        assert ctrl.running(), ctrl.stop()
        ctrl.send_signal(signal.SIGINT)
        run = ctrl.wait(60)
    finally:
        drives.stop()
    summary = last_json(run.stdout)
    assert run.returncode == 0, run.stderr[-2000:]
    assert summary["stopped_by"] == "SIGINT" and summary["fault"] == ""
    cycles = summary["timing"]["cycles"]
    assert cycles > 500
    assert {"rms_position_error_m", "control_total_variation_v_per_s", "peak_current_a"} <= summary.keys()
    assert summary["figures"]  # drawn from the last second
    states = read_log(log).states
    assert len(states) == cycles and [s.cycle for s in states] == list(range(cycles))
