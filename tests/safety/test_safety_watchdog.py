"""The drives' watchdog across real processes: a frozen controller, and traffic that must not feed it.

Rig: the socketcand hub, ``spray-hil drive-sim`` (real time) and ``spray-hil
run`` as separate processes; this test process listens on the hub (and sends
replays / garbage / recovery commands through it). Times are compared on the
drive's own clock (its summary records when the watchdog was last fed and when
the fault latched), never against the test's wall clock.
"""

from __future__ import annotations

import os
import random
import re
import signal
import time
from pathlib import Path

import pytest

from spray_hil.crc import frame_crc
from spray_hil.drivers.base import WheelCommand
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import TransportConfig
from spray_hil.frames import CanFrame
from spray_hil.protocol import DriveState, FaultFlags, Sync, encode_sync

from spray_hil.runtime.rig import Child, config_with_hil, last_json, relaxed_hil, start_drives, start_hub, wait_until

from safety_rig import PROTO, Sniffer, start_controller

WATCHDOG_NS = 300_000_000


@pytest.fixture
def rig():
    hub, port = start_hub()
    children: list[Child] = [hub]
    yield port, children
    for child in reversed(children):
        child.kill()


def _enabled_both(sniffer: Sniffer, since_ns: int = 0) -> bool:
    return all(DriveState.ENABLED in sniffer.states_seen(since_ns).get(n, set()) for n in PROTO.node_ids)


def _faulted_both(sniffer: Sniffer, flag: FaultFlags, since_ns: int = 0) -> bool:
    latest = [sniffer.latest_state(n, since_ns) for n in PROTO.node_ids]
    return all(hb is not None and hb.state is DriveState.FAULT and hb.faults & flag for hb in latest)


def _check_watchdog_record(node: dict) -> None:
    # the drive's own record: 0 V (FAULT) within 1.5 × the watchdog timeout of its last valid feed
    after = node["fault_after_feed_ns"]
    print(f"node {node['node']}: watchdog fault {after / 1e6:.1f} ms after the last valid command "
          f"(timeout {WATCHDOG_NS / 1e6:.0f} ms)")
    assert node["state"] == "FAULT" and node["output_voltage_v"] == 0.0
    assert WATCHDOG_NS <= after <= 1.5 * WATCHDOG_NS


def test_frozen_controller_leaves_drives_faulted_until_an_explicit_reenable(rig, tmp_path: Path) -> None:
    port, children = rig
    cfg = config_with_hil("asr", out_dir=tmp_path, hil=relaxed_hil())
    drives = start_drives(port, "realtime", config=cfg)
    children.append(drives)
    sniffer = Sniffer(port)
    ctrl = start_controller(cfg, port)
    try:
        wait_until(lambda: _enabled_both(sniffer), 30, "both drives ENABLED")
        time.sleep(0.5)
        os.kill(ctrl.pid, signal.SIGSTOP)
        frozen_ns = time.monotonic_ns()
        wait_until(lambda: _faulted_both(sniffer, FaultFlags.WATCHDOG, frozen_ns), 10, "WATCHDOG faults in the heartbeats")
        time.sleep(max(0.0, 1.0 - (time.monotonic_ns() - frozen_ns) / 1e9))  # frozen ≥ 3 watchdog timeouts
        os.kill(ctrl.pid, signal.SIGCONT)
        resumed_ns = time.monotonic_ns()
        out = ctrl.wait(30).stdout
    finally:
        if ctrl.poll() is None:
            os.kill(ctrl.pid, signal.SIGCONT)
            ctrl.kill()
    summary = last_json(out)
    # on resume the controller stops safely — by its own stall check, or on the drives' FAULT in the
    # feedback if the freeze hit while that feedback was already being read — and records the drives'
    # latched WATCHDOG fault from their answer to the stop; it neither cleared it nor re-enabled
    assert ctrl.proc.returncode == 3, ctrl.stderr()[-2000:]
    detail = summary["fault_detail"]
    # the message names the flags (WATCHDOG) once the loop uses describe_faults; the value is there either way
    assert detail["code"] == "overrun" or re.match(r"left drive reports FAULT.*\(flags 0x01\)", summary["fault"]), summary["fault"]
    # the heartbeats it read on the way out say FAULT + WATCHDOG; so does the answer to the stop,
    # unless a loaded machine delayed that answer beyond the stop's 50 ms wait
    assert [(n["state"], n["faults"]) for n in summary["drive_health"]["nodes"]] == [("FAULT", 1), ("FAULT", 1)]
    assert detail["drive_states_at_stop"] in (["FAULT", "FAULT"], None)
    time.sleep(0.3)
    assert _faulted_both(sniffer, FaultFlags.WATCHDOG, resumed_ns)
    assert not any(hb.state is DriveState.ENABLED for _, hb in sniffer.heartbeats(resumed_ns))

    # only CLEAR_FAULT, then ENABLE, then fresh commands move the wheels again
    transport = TransportConfig(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
    with CanDrivePair.open(transport=transport, protocol=PROTO) as pair:
        k = iter(range(1, 10_000))
        go = WheelCommand(4.0, 4.0)
        timeout = 500_000_000
        assert pair.cycle(go, next(k), timeout).drive_state == (DriveState.FAULT, DriveState.FAULT)
        pair.enable()  # ENABLE is ignored while faulted
        assert pair.cycle(go, next(k), timeout).drive_state == (DriveState.FAULT, DriveState.FAULT)
        pair.clear_fault()
        fb = pair.cycle(go, next(k), timeout)
        assert fb.drive_state == (DriveState.DISABLED, DriveState.DISABLED)
        before = fb.counts
        pair.enable()
        for _ in range(100):
            fb = pair.cycle(go, next(k), timeout)
            time.sleep(0.002)
        assert fb.drive_state == (DriveState.ENABLED, DriveState.ENABLED) and fb.cmd_fresh == (True, True)
        assert fb.counts[0] - before[0] > 100 and fb.counts[1] - before[1] > 100  # the wheels turn again
        pair.disable()
    _, drive_out, _ = drives.stop()
    nodes = last_json(drive_out)["nodes"]
    for node in nodes:
        states = [e["state"] for e in node["events"]]
        # ENABLED (controller) → FAULT (watchdog) → DISABLED (clear) → ENABLED (enable) [→ DISABLED]
        assert states[:4] == ["ENABLED", "FAULT", "DISABLED", "ENABLED"], node["events"]
        assert node["events"][1]["faults"] == "WATCHDOG"
        assert node["events"][1]["t_ns"] < resumed_ns
        assert node["ignored_frames"] >= 2  # the commands and the ENABLE sent into FAULT
        print(f"node {node['node']}: faulted {(node['events'][1]['t_ns'] - frozen_ns) / 1e6:.1f} ms after SIGSTOP")
        assert WATCHDOG_NS <= node["fault_after_feed_ns"] <= 1.5 * WATCHDOG_NS  # on the drive's clock
    sniffer.close()


def _last_commands(frames: list[CanFrame], node: int) -> list[CanFrame]:
    """The controller's last 10 command frames for ``node``: alive counters 0..9 steps behind the last.

    Old counters of the current session: the 12-bit counter refuses anything but 1..3 steps
    ahead. 10 leaves a margin should the last in-flight frames not have reached the sniffer.
    """
    return [f for f in frames if f.arbitration_id == PROTO.command_id(node)][-10:]


def test_traffic_that_is_not_a_valid_command_does_not_feed_the_watchdog(rig, tmp_path: Path) -> None:
    """After a SIGKILL, replays with old alive counters, bad CRCs, garbage, SYNCs and heartbeats keep coming:
    the watchdog still trips on time, and not one of those frames was accepted as a command."""
    port, children = rig
    # a bad-frame trip would mask the watchdog: only the watchdog may end this run
    cfg = config_with_hil("asr", out_dir=tmp_path, hil=relaxed_hil(bad_frame_trip_count=10_000_000))
    drives = start_drives(port, "realtime", config=cfg)
    children.append(drives)
    sniffer = Sniffer(port)  # listening before the controller sends anything: it sees every command
    ctrl = start_controller(cfg, port)
    try:
        wait_until(lambda: _enabled_both(sniffer), 30, "both drives ENABLED")
        time.sleep(1.0)
        ctrl.send_signal(signal.SIGKILL)
        ctrl.wait(10)
        killed_ns = time.monotonic_ns()
    finally:
        if ctrl.poll() is None:
            ctrl.kill()
    time.sleep(0.1)  # the last in-flight frames of the dead controller reach the sniffer
    controller_frames = sniffer.frames()
    sent_by_controller = {n: sum(1 for f in controller_frames if f.arbitration_id == PROTO.command_id(n)) for n in PROTO.node_ids}
    replays = {n: _last_commands(controller_frames, n) for n in PROTO.node_ids}
    heartbeats = [f for f in controller_frames if f.arbitration_id in (PROTO.heartbeat_id(1), PROTO.heartbeat_id(2))][-4:]
    rng = random.Random(5)
    others = ("bad_crc", "garbage", "wrong_dlc", "sync", "heartbeat")
    sent = dict.fromkeys(("replay", *others), 0)
    end = time.monotonic_ns() + 3 * WATCHDOG_NS
    i = 0
    while time.monotonic_ns() < end:
        node = rng.choice(PROTO.node_ids)
        cid = PROTO.command_id(node)
        kind = "replay" if i % 2 == 0 else others[(i // 2) % len(others)]
        i += 1
        if kind == "replay":
            frame = rng.choice(replays[node])
        elif kind == "bad_crc":
            good = rng.choice(replays[node])
            frame = CanFrame(cid, good.data[:-1] + bytes(((good.data[-1] + rng.randrange(1, 256)) % 256,)))
        elif kind == "garbage":
            body = bytes(rng.randrange(256) for _ in range(6))
            frame = CanFrame(cid, body + bytes(((frame_crc(cid, body) + 1) % 256,)))
        elif kind == "wrong_dlc":
            frame = CanFrame(cid, rng.choice(replays[node]).data + b"\x00")
        elif kind == "sync":
            frame = encode_sync(Sync(rng.randrange(256)), PROTO)
        else:
            frame = rng.choice(heartbeats)
        sniffer.send(frame)
        sent[kind] += 1
        time.sleep(0.001)
    wait_until(lambda: _faulted_both(sniffer, FaultFlags.WATCHDOG, killed_ns), 10, "WATCHDOG faults in the heartbeats")
    _, drive_out, _ = drives.stop()
    sniffer.close()
    summary = last_json(drive_out)
    print(f"sent after the kill: {sent}")
    for node in summary["nodes"]:
        _check_watchdog_record(node)
        assert node["faults"] == "WATCHDOG"
        # every command the drive accepted came from the controller; no replay got through
        assert node["accepted_commands"] == sent_by_controller[node["node"]]
        rejected = node["rejected"]
        # replayed commands are refused for their counter: the last one itself as repeated, older
        # ones as stale (which of the two depends on whether the very last in-flight command
        # reached the sniffer before the kill)
        assert rejected.get("repeated_counter", 0) + rejected.get("stale_counter", 0) > 0, rejected
        for reason in ("bad_crc", "wrong_dlc"):
            assert rejected.get(reason, 0) > 0, (reason, rejected)
    assert summary["syncs"] > sent["sync"]  # the SYNC-only "polls" did arrive
