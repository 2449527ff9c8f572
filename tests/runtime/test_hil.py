"""HIL end to end across real processes through the socketcand hub."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import TransportConfig, open_bus, message_to_frame
from spray_hil.config import load_config_file
from spray_hil.protocol import DriveState, FaultFlags, Heartbeat, ProtocolConfig, decode
from spray_hil.runtime.loop import ControlLoop
from spray_hil.simulator import simulate

from hil_procs import ROOT, bus_args, last_json, start_drives, start_hub, write_config


@pytest.fixture
def hub():
    proc, port = start_hub()
    yield port
    proc.kill()


def test_lockstep_hil_matches_the_offline_simulator(hub: int, tmp_path: Path) -> None:
    """Three processes (hub, drives, this controller): same voltages as simulate(), bit for bit."""
    # a generous SYNC timeout: on a loaded machine a coasted cycle would (rightly) change the voltages
    cfg_path = write_config(tmp_path, "asr", hil={"loop": {"time_mode": "lockstep", "lockstep_feedback_timeout_s": 10.0}})
    drives = start_drives(hub, "lockstep", cfg_path, "curve")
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


def _relaxed(tmp_path: Path) -> Path:
    # a shared CI machine may stall a process for tens of ms: give the realtime test room
    return write_config(tmp_path, "asr", hil={
        "drive_logic": {"watchdog_timeout_ns": 300_000_000},
        "loop": {"feedback_timeout_fraction": 2.0, "max_missed_feedback": 50, "max_stall_s": 0.25},
    })


def test_realtime_hil_tracks_the_line(hub: int, tmp_path: Path) -> None:
    cfg_path = _relaxed(tmp_path)
    drives = start_drives(hub, "realtime", cfg_path)
    try:
        run = subprocess.run(
            [sys.executable, "-m", "spray_hil.cli", "run", "--config", str(cfg_path), "--duration", "5", "--json",
             "--no-telemetry", "--no-log", *bus_args(hub, "realtime")],
            capture_output=True, text=True, timeout=120, cwd=ROOT,
        )
    finally:
        code, out, _ = drives.stop()
    summary = last_json(run.stdout)
    assert run.returncode == 0, (summary.get("fault"), run.stderr[-2000:])
    timing = summary["timing"]
    assert timing["cycles"] + timing["overruns"] == 2500  # stalled periods are coasted, not lost
    # from 1 m off the line to (nearly) on it, as seen by the controller's odometry
    assert summary["final_position_error_m"] < 0.1
    assert last_json(out)["syncs"] == timing["cycles"] + 1


def _controller(cfg_path: Path, port: int) -> subprocess.Popen[str]:
    """A long real-time `spray-hil run` in its own process."""
    return subprocess.Popen(
        [sys.executable, "-m", "spray_hil.cli", "run", "--config", str(cfg_path), "--duration", "60", "--json",
         "--no-telemetry", "--no-log", *bus_args(port, "realtime")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )


def _heartbeats(port: int, seconds: float) -> list[tuple[float, Heartbeat]]:
    proto = ProtocolConfig(voltage_limit_v=24.0)
    bus = open_bus(TransportConfig(interface="socketcand", host="127.0.0.1", port=port, channel="can0"))
    out = []
    try:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = bus.recv(timeout=0.05)
            if msg is None:
                continue
            try:
                decoded = decode(message_to_frame(msg), proto)
            except Exception:  # noqa: BLE001 - other traffic
                continue
            if isinstance(decoded, Heartbeat):
                out.append((time.monotonic(), decoded))
    finally:
        bus.shutdown()
    return out


def test_killed_controller_leaves_drives_at_zero_with_a_latched_fault(hub: int, tmp_path: Path) -> None:
    cfg_path = write_config(tmp_path, "asr", hil={
        "drive_logic": {"watchdog_timeout_ns": 100_000_000},
        "loop": {"feedback_timeout_fraction": 2.0, "max_missed_feedback": 50, "max_stall_s": 0.25},
    })
    drives = start_drives(hub, "realtime", cfg_path)
    ctrl = _controller(cfg_path, hub)
    try:
        time.sleep(3.0)
        assert ctrl.poll() is None, ctrl.communicate()
        ctrl.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        ctrl.communicate(timeout=10)
        beats = _heartbeats(hub, 1.0)
    finally:
        code, out, _ = drives.stop()
    faulted = [(t, hb) for t, hb in beats if hb.state == DriveState.FAULT and hb.faults & FaultFlags.WATCHDOG]
    assert {hb.node_id for _, hb in faulted} == {1, 2}
    summary = last_json(out)
    assert summary["states"] == ["FAULT", "FAULT"] and summary["output_voltage_v"] == [0.0, 0.0]
    assert any("WATCHDOG" in f for f in summary["faults"])
    del killed_at


def test_stopped_drive_endpoint_stops_the_controller(hub: int, tmp_path: Path) -> None:
    cfg_path = _relaxed(tmp_path)
    drives = start_drives(hub, "realtime", cfg_path)
    ctrl = _controller(cfg_path, hub)
    try:
        time.sleep(2.0)
        drives.kill()
        out, err = ctrl.communicate(timeout=30)
    finally:
        if ctrl.poll() is None:
            ctrl.kill()
    assert ctrl.returncode == 3
    summary = last_json(out)
    assert "feedback missing" in summary["fault"] or "heartbeat lost" in summary["fault"]
    assert "safety stop" in err


def test_sigterm_zeroes_and_disables_the_drives_before_exit(hub: int, tmp_path: Path) -> None:
    cfg_path = _relaxed(tmp_path)
    drives = start_drives(hub, "realtime", cfg_path)
    ctrl = _controller(cfg_path, hub)
    try:
        time.sleep(2.5)
        assert ctrl.poll() is None, ctrl.communicate()
        ctrl.send_signal(signal.SIGTERM)
        out, err = ctrl.communicate(timeout=30)
        time.sleep(0.3)  # let a heartbeat or two pass
    finally:
        if ctrl.poll() is None:
            ctrl.kill()
        code, drive_out, _ = drives.stop()
    assert ctrl.returncode == 0, err[-2000:]
    summary = last_json(out)
    assert summary["stopped_by"] == "SIGTERM" and summary["fault"] == ""
    drive = last_json(drive_out)
    # disabled on purpose, not by the watchdog: no fault latched, and nothing driven
    assert drive["states"] == ["DISABLED", "DISABLED"] and drive["output_voltage_v"] == [0.0, 0.0]
    assert not any("WATCHDOG" in f for f in drive["faults"])
