"""The CiA 402 family across real processes over the hub: hub, virtual CiA 402 drives, controller."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest

from spray_hil.config import load_config_file
from spray_hil.drivers.cia402 import Cia402DrivePair
from spray_hil.drivers.transport import TransportConfig
from spray_hil.runtime import rig
from spray_hil.runtime.loop import ControlLoop
from spray_hil.simulator import simulate

pytestmark = pytest.mark.processes
CONFIG = "asr-cia402"


def _drives(port: int, *extra: str) -> rig.Child:
    return rig.start_drives(port, "lockstep", *extra, config=CONFIG, scenario="straight")


def test_controller_brings_the_drives_up_tracks_the_line_and_returns_to_a_safe_state() -> None:
    hub, port = rig.start_hub()
    try:
        drives = _drives(port)
        try:
            ctl = rig.start_controller(port, "lockstep", "--duration", "6", "--no-telemetry", config=CONFIG,
                                       scenario="straight")
            done = ctl.wait(300)
            summary = rig.last_json(done.stdout)
            assert done.returncode == 0, done.stderr
            assert summary["fault"] == "" and summary["timing"]["cycles"] >= 3000
            # from P(0) = [0, 0, π/3], 1 m off the line y = 1, onto it within the 6 s (odometry's view):
            # the controller commands current in the drive's units (docs/cia402.md)
            assert summary["final_position_error_m"] < 0.02
            assert summary["path_settling_time_s"] < 5.0
        finally:
            sim = rig.last_json(drives.stop().stdout)
        # once the controller stops its heartbeat (its shutdown, which may take longer than the drives'
        # 300 ms consumer time on a loaded machine) a drive rightly reports the lost master (0x8130); a
        # loss during the run would have stopped it (fault, cycles above). Every other EMCY is an error.
        others = [e for e in sim["emcy"] if e["code"] != 0x8130]
        assert sim["family"] == "cia402" and sim["syncs"] >= 3000 and others == []
        events = [e["state"] for e in sim["nodes"][0]["events"]]
        assert events[:3] == ["READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"]
        assert sim["states"] == ["SWITCH ON DISABLED", "SWITCH ON DISABLED"]  # quick stop, disable voltage
    finally:
        hub.stop()


def test_a_killed_controller_gets_the_drives_communication_loss_reaction() -> None:
    hub, port = rig.start_hub()
    try:
        drives = _drives(port)
        try:
            ctl = rig.start_controller(port, "lockstep", "--duration", "60", "--no-telemetry", config=CONFIG,
                                       scenario="straight")
            time.sleep(8)  # bring-up and a few hundred cycles on a loaded machine
            ctl.stop(signal.SIGKILL)
            time.sleep(1.0)  # > hil.cia402.consumer_timeout_ms
        finally:
            sim = rig.last_json(drives.stop().stdout)
        codes = {(e["node"], e["code"]) for e in sim["emcy"]}
        assert codes == {(1, 0x8130), (2, 0x8130)}  # heartbeat consumer: the controller is gone
        assert all(n["comm_lost"] for n in sim["nodes"])
        # 0x6007 = 3: quick stop (a lockstep plant without SYNC stays frozen, so it is still braking)
        assert all("QUICK STOP ACTIVE" in [e["state"] for e in n["events"]] for n in sim["nodes"])
    finally:
        hub.stop()


def test_a_drive_without_cst_is_refused_with_one_line_before_any_motion() -> None:
    hub, port = rig.start_hub()
    try:
        drives = _drives(port, "--cia402-modes", "0x100")
        try:
            ctl = rig.start_controller(port, "lockstep", "--duration", "2", "--no-telemetry", config=CONFIG,
                                       scenario="straight")
            done = ctl.wait(120)
        finally:
            sim = rig.last_json(drives.stop().stdout)
        assert done.returncode != 0
        assert "does not support CST" in done.stderr and "Traceback" not in done.stderr
        assert sim["syncs"] == 0 and sim["states"] == ["SWITCH ON DISABLED", "SWITCH ON DISABLED"]
    finally:
        hub.stop()


def test_emcy_in_a_run_is_a_safe_stop_with_the_code() -> None:
    hub, port = rig.start_hub()
    try:
        drives = _drives(port, "--cia402-fault", "2:6:0x2310")
        try:
            ctl = rig.start_controller(port, "lockstep", "--duration", "60", "--no-telemetry", config=CONFIG,
                                       scenario="straight")
            done = ctl.wait(240)
        finally:
            sim = rig.last_json(drives.stop().stdout)
        summary = rig.last_json(done.stdout)
        assert done.returncode == 3, done.stderr
        assert "right drive reports FAULT" in summary["fault"] and "flags 0x231008" in summary["fault"]  # OVERCURRENT, EMCY 0x2310
        assert (sim["emcy"][0]["node"], sim["emcy"][0]["code"]) == (2, 0x2310)  # later: 0x8130, the controller gone
        assert sim["nodes"][0]["state"] == "SWITCH ON DISABLED"
    finally:
        hub.stop()


def test_lockstep_hil_over_the_hub_equals_the_offline_simulation_of_the_cst_drive(tmp_path: Path) -> None:
    """Three processes' worth of path (hub, virtual CiA 402 drives, this controller over socketcand):
    the controller's current targets equal simulate()'s for the same drive type, bit for bit."""
    cfg_path = rig.config_with_hil(CONFIG, {"loop": {"time_mode": "lockstep", "lockstep_feedback_timeout_s": 10.0}},
                                   tmp_path)
    hub, port = rig.start_hub()
    try:
        drives = rig.start_drives(port, "lockstep", config=cfg_path, scenario="curve")
        try:
            cfg = load_config_file(cfg_path)
            transport = TransportConfig(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
            with Cia402DrivePair.open(transport=transport, protocol=cfg.hil.protocol, config=cfg) as pair:
                res = ControlLoop(cfg, cfg.hil, "curve", pair, duration_s=1.5, keep_history=True,
                                  install_signal_handlers=False).run()
        finally:
            sim_out = rig.last_json(drives.stop().stdout)
    finally:
        hub.stop()
    sim = simulate(cfg, "curve", 1.5)
    u_hil = np.array(res.commands)
    assert u_hil.shape == sim.trace.voltage_v.shape
    assert np.array_equal(u_hil, sim.trace.voltage_v)
    assert np.abs(u_hil).max() > 0.5  # amps: the robot really moved
    assert sim_out["syncs"] == res.cycles + 1


def test_a_silent_drive_in_real_time_is_a_safe_stop_that_names_it(tmp_path: Path) -> None:
    """The right drive goes silent (no TPDO, no heartbeat; fault script): within 1.5 heartbeat periods the
    controller stops safely, naming that node, and the other drive is brought back to a safe state."""
    script = tmp_path / "silent.yaml"
    script.write_text("drive_silent:\n  - {node: 2, start_s: 5.0, duration_s: 60.0}\n")
    cfg_path = rig.config_with_hil(CONFIG, rig.relaxed_hil(), tmp_path)
    hub, port = rig.start_hub()
    try:
        drives = rig.start_drives(port, "realtime", "--faults", str(script), config=cfg_path, scenario="straight")
        try:
            ctl = rig.start_controller(port, "realtime", "--duration", "30", "--no-telemetry", "--no-log",
                                       config=cfg_path, scenario="straight")
            done = ctl.wait(120)
        finally:
            sim = rig.last_json(drives.stop().stdout)
    finally:
        hub.stop()
    summary = rig.last_json(done.stdout)
    assert done.returncode == 3, done.stderr
    fault = summary["fault"]
    assert "feedback missing" in fault and "node 2 TPDO1" in fault and "node 1" not in fault, fault
    assert summary["timing"]["cycles"] > 1000  # it ran until the silence (5 s after the drives' first frame)
    assert sim["muted_frames"] > 0
    # the safe stop reached the drive that still listens: quick stop, then disable voltage
    assert sim["nodes"][0]["state"] == "SWITCH ON DISABLED"
