"""Silent / restarted drives and a killed hub: detected, safe, reconnected, resumed only on request.

The cross-process tests run ``spray-hil run --supervise`` against the hub and
``spray-hil drive-sim``; the operator's re-enable is SIGUSR1. Detection
latencies are measured (cross-process CLOCK_MONOTONIC) and printed, not
asserted; what is asserted is which mechanism detected the fault and what the
processes did afterwards.
"""

from __future__ import annotations

import signal
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can
import pytest

from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.config import load_config_file
from spray_hil.errors import BusError
from spray_hil.protocol import DriveState
from spray_hil.runtime.supervisor import Backoff, Supervisor
from spray_hil.virtual_bus.drive_sim import VirtualDrives

from spray_hil.runtime.rig import Child, config_with_hil, last_json, relaxed_hil, start_drives, start_hub, wait_until

from safety_rig import PROTO, Sniffer, cpu_seconds, start_controller


def _enabled_since(sniffer: Sniffer, since_ns: int) -> bool:
    seen = sniffer.states_seen(since_ns)
    return all(DriveState.ENABLED in seen.get(n, set()) for n in PROTO.node_ids)


def _assert_no_motion_commanded(sniffer: Sniffer, since_ns: int) -> None:
    """Since ``since_ns``: no drive reported ENABLED, and every command frame was enable=0 at 0 V."""
    assert not any(hb.state is DriveState.ENABLED for _, hb in sniffer.heartbeats(since_ns))
    for _, cmd in sniffer.commands(since_ns):
        assert not cmd.enable and cmd.voltage_v == 0.0, cmd


# --------------------------------------------------------------- in process


def test_supervisor_reconnects_and_resumes_only_on_a_fresh_request(tmp_path: Path) -> None:
    """The state machine on python-can's virtual bus: link cut, stale request dropped, resume on request."""
    cfg = load_config_file(config_with_hil("asr", out_dir=tmp_path, hil=relaxed_hil()))
    hil = cfg.hil
    channel = f"sup-{uuid.uuid4().hex}"
    drives = VirtualDrives(can.Bus(interface="virtual", channel=channel), cfg, "straight", hil.protocol,
                           hil.drive_logic, "realtime")
    serve = threading.Thread(target=drives.serve, daemon=True)
    serve.start()
    link_up = threading.Event()
    link_up.set()
    buses: list[can.BusABC] = []

    def open_drives() -> CanDrivePair:
        if not link_up.is_set():
            raise BusError("test: the link is cut")
        buses.append(can.Bus(interface="virtual", channel=channel))
        return CanDrivePair(buses[-1], hil.protocol)

    events: list[dict[str, Any]] = []
    sup = Supervisor(cfg, hil, "straight", open_drives, duration_s=600, install_signal_handlers=False,
                     on_event=events.append, echo_events=False, backoff=Backoff(0.02, 2.0, 0.1))
    result: dict[str, Any] = {}
    runner = threading.Thread(target=lambda: result.update(sup.run()), daemon=True)
    runner.start()

    def seen(name: str, n: int = 1) -> bool:
        return sum(1 for e in events if e["event"] == name) >= n

    try:
        wait_until(lambda: seen("running") and all(n.state is DriveState.ENABLED for n in drives.nodes), 20, "first run")
        time.sleep(0.3)
        link_up.clear()
        buses[-1].shutdown()  # the link dies under the running loop
        wait_until(lambda: seen("link_lost"), 10, "link_lost")
        sup.request_enable()  # made while disconnected: must not count after the reconnect
        wait_until(lambda: seen("connect_failed"), 10, "a failed reconnect attempt")
        link_up.set()
        wait_until(lambda: seen("reconnected"), 10, "reconnected")
        wait_until(lambda: seen("drives"), 10, "the first poll of the drives")
        time.sleep(0.5)
        assert not seen("running", 2)
        assert all(n.state is not DriveState.ENABLED and n.output_voltage_v == 0.0 for n in drives.nodes)
        sup.request_enable()
        wait_until(lambda: seen("running", 2), 10, "the resumed run")
        wait_until(lambda: all(n.state is DriveState.ENABLED for n in drives.nodes), 10, "drives re-enabled")
    finally:
        sup.request_stop("test")
        runner.join(timeout=20)
        drives.close()
        serve.join(timeout=5)
    assert not runner.is_alive()
    first, second = result["segments"]
    assert first["fault_detail"]["code"] == "bus_lost"
    assert second["start_cycle"] == first["end_cycle"] > 0  # the reference resumes where it stopped
    assert second["stopped_by"] == "test" and second["fault"] == ""
    assert result["fault"] == "" and result["reconnects"] == 1 and result["link_losses"] == 1
    order = [e["event"] for e in events]
    assert order.index("link_lost") < order.index("reconnected") < order.index("enable_requested")


# ------------------------------------------------------------ across processes


@pytest.fixture
def children():
    procs: list[Child] = []
    yield procs
    for child in reversed(procs):
        child.kill()


def _finish(ctrl: Child) -> dict[str, Any]:
    return last_json(ctrl.stop(signal.SIGTERM, 30).stdout)


@pytest.mark.parametrize("how", ["silent", "restarted"])
def test_silent_or_restarted_drive_endpoint_is_detected_and_motion_resumes_only_on_request(
    how: str, children: list[Child], tmp_path: Path,
) -> None:
    hub, port = start_hub()
    children.append(hub)
    cfg = config_with_hil("asr", out_dir=tmp_path, hil=relaxed_hil())
    extra: list[str] = []
    if how == "silent":
        script = tmp_path / "silent.yaml"
        script.write_text("drive_silent:\n  - {node: 1, start_s: 3.0, duration_s: 1.0}\n")
        extra = ["--faults", str(script)]
    drives = start_drives(port, "realtime", *extra, config=cfg)
    children.append(drives)
    sniffer = Sniffer(port)
    ctrl = start_controller(cfg, port, "--supervise")
    try:
        running_ns = ctrl.wait_line("supervise: running", 30)
        wait_until(lambda: _enabled_since(sniffer, running_ns), 20, "drives ENABLED")
        gone_ns = None
        if how == "restarted":
            time.sleep(1.5)
            gone_ns = time.monotonic_ns()  # SIGKILL is sent right after: latencies below are upper bounds
            drives.kill()
            drives = start_drives(port, "realtime", config=cfg)
            children.append(drives)
        stop_ns = ctrl.wait_line("supervise: safety_stop", 30)
        back_ns = ctrl.wait_line("supervise: drives DISABLED/DISABLED", 30)
        assert ctrl.poll() is None  # the supervisor outlives the fault
        time.sleep(1.0)
        _assert_no_motion_commanded(sniffer, stop_ns)
        assert ctrl.count("supervise: running") == 1
        ctrl.send_signal(signal.SIGUSR1)
        resumed_ns = ctrl.wait_line("supervise: running", 20, occurrence=2)
        wait_until(lambda: _enabled_since(sniffer, resumed_ns), 20, "drives ENABLED again")
        # the heartbeat saying ENABLED may reach the sniffer before the first command that moves
        assert wait_until(lambda: any(cmd.enable and cmd.voltage_v != 0.0 for _, cmd in sniffer.commands(resumed_ns)),
                          10, "motion commanded again after the resume")
        summary = _finish(ctrl)
    finally:
        if ctrl.poll() is None:
            ctrl.kill()
        sniffer.close()
    _, drive_out, _ = drives.stop()
    assert ctrl.proc.returncode == 0, ctrl.stderr()[-2000:]
    first, second = summary["segments"]
    detail = first["fault_detail"]
    assert detail["code"] == "feedback_timeout"
    assert "1.5 heartbeat periods" in detail["reason"]  # the time bound fired, not the cycle count
    assert second["start_cycle"] == first["end_cycle"] and second["stopped_by"] == "SIGTERM"
    assert summary["fault"] == "" and summary["safety_stops"] == 1
    if how == "silent":
        silent_from = last_json(drive_out)["nodes"][0]["silent_ns"][0][0]
    else:
        silent_from = gone_ns
    print(f"{how}: detected {(detail['detected_ns'] - silent_from) / 1e6:.1f} ms after the drive fell silent, "
          f"{(detail['detected_ns'] - detail['last_feedback_ns']) / 1e6:.1f} ms after the last complete feedback; "
          f"drives back {(back_ns - stop_ns) / 1e6:.0f} ms after the stop")


def test_killed_and_restarted_hub_reconnects_without_motion_until_reenabled(children: list[Child], tmp_path: Path) -> None:
    hub, port = start_hub()
    children.append(hub)
    cfg = config_with_hil("asr", out_dir=tmp_path, hil=relaxed_hil())
    drives = start_drives(port, "realtime", "--reconnect", config=cfg)
    children.append(drives)
    sniffer = Sniffer(port)
    ctrl = start_controller(cfg, port, "--supervise")
    try:
        running_ns = ctrl.wait_line("supervise: running", 30)
        wait_until(lambda: _enabled_since(sniffer, running_ns), 20, "drives ENABLED")
        time.sleep(1.0)
        killed_ns = time.monotonic_ns()
        hub.kill()
        sniffer.close()
        lost_ns = ctrl.wait_line("supervise: link_lost", 10)
        assert ctrl.poll() is None
        cpu0, t0 = cpu_seconds(ctrl.pid), time.monotonic()
        time.sleep(1.5)  # the hub stays down: the controller must back off, not spin
        cpu_share = (cpu_seconds(ctrl.pid) - cpu0) / (time.monotonic() - t0)
        hub, _ = start_hub(port=port)
        children.append(hub)
        sniffer = Sniffer(port)
        back_ns = ctrl.wait_line("supervise: reconnected", 20)
        wait_until(lambda: len(sniffer.heartbeats(back_ns)) >= 4, 20, "the drives back on the new hub")
        time.sleep(1.0)
        _assert_no_motion_commanded(sniffer, back_ns)
        assert {hb.state for _, hb in sniffer.heartbeats(back_ns)} <= {DriveState.FAULT, DriveState.DISABLED}
        ctrl.send_signal(signal.SIGUSR1)
        resumed_ns = ctrl.wait_line("supervise: running", 20, occurrence=2)
        wait_until(lambda: _enabled_since(sniffer, resumed_ns), 20, "drives ENABLED after SIGUSR1")
        summary = _finish(ctrl)
    finally:
        if ctrl.poll() is None:
            ctrl.kill()
        sniffer.close()
    _, drive_out, _ = drives.stop()
    assert ctrl.proc.returncode == 0, ctrl.stderr()[-2000:]
    first = summary["segments"][0]
    assert first["fault_detail"]["code"] == "bus_lost"
    assert summary["link_losses"] == 1 and summary["reconnects"] == 1 and len(summary["segments"]) == 2
    assert cpu_share < 0.5, f"the disconnected controller used {cpu_share:.0%} of a core"
    link = last_json(drive_out)["link"]
    assert link["disconnects"] == 1 and link["reconnects"] == 1
    print(f"hub killed: controller detected the lost link {(first['fault_detail']['detected_ns'] - killed_ns) / 1e6:.1f} ms "
          f"later (event on stderr after {(lost_ns - killed_ns) / 1e6:.1f} ms); CPU while disconnected {cpu_share:.1%}; "
          f"reconnected {(back_ns - killed_ns) / 1e9:.2f} s after the kill")
