"""Flight record and telemetry: MCAP round trip of a real HIL run (hub, drive-sim and controller processes).

Every frame the controller sent and received is in its flight log, in order. The reference is
the hub itself: its per-connection counts, and a sniffer (a third raw client connected before
anyone else) that is delivered every frame put on the bus, in the hub's emit order -- the same
order in which the hub queues frames to the controller.

The counting rule is ``tools/soak.py``'s :func:`account_frames` (its docstring defines it); here,
without fault injection, the sent frames are also compared frame for frame with the bus.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

from spray_hil.runtime.rig import Child, config_with_hil, last_json, start_drives
from spray_hil.bench.soak import BusSniffer as Sniffer, account_frames, controller_client, controller_ids, frame_key

from e2e_rig import ROOT, run_argv
from spray_hil.config import load_config_file
from spray_hil.protocol import SYNC_MODULUS, Feedback, Sync, decode
from spray_hil.runtime.logread import read_log
from spray_hil.virtual_bus.client import query_stats

DURATION_S = 2.0


def test_every_frame_sent_and_received_is_in_the_log_in_order(
    hub: tuple[Child, int], children: list[Child], tmp_path: Path,
) -> None:
    _, port = hub
    cfg_path = config_with_hil("asr", out_dir=tmp_path, hil={"loop": {"time_mode": "lockstep"}})
    protocol = load_config_file(cfg_path).hil.protocol
    log_path = tmp_path / "run.mcap"
    with Sniffer(port) as sniffer:
        drives = start_drives(port, "lockstep", config=cfg_path)
        children.append(drives)
        ids_before = {c["id"] for c in query_stats("127.0.0.1", port)["clients"]}
        run = subprocess.run(run_argv(cfg_path, port, "lockstep", DURATION_S, "--log", str(log_path),
                                      "--no-telemetry"),
                             capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert run.returncode == 0, run.stderr[-2000:]
        summary = last_json(run.stdout)
        ctrl = controller_client(query_stats("127.0.0.1", port), ids_before)
        assert not ctrl["connected"]
        drives.stop()
        stats = query_stats("127.0.0.1", port)
        assert sniffer.settle(stats["channels"]["can0"]["frames_routed"])
        sniffed = list(sniffer.frames)
    clients = [c for c in stats["clients"] if c["channel"] == "can0"]
    assert all(c["queue_drops"] == 0 for c in clients)
    drive_client = next(c for c in clients if c["id"] in ids_before and c["frames_in"] > 0)

    log = read_log(log_path)
    assert not log.truncated and log.stats is not None
    assert log.stats["dropped"]["frames"] == 0 and summary["recorder_failed"] is None
    account = account_frames([(f.direction, f.frame) for f in log.frames], sniffed, ctrl, protocol)
    assert account.ok, account.problems
    assert account.log_tx == ctrl["frames_in"] and account.log_rx + len(account.tail) == ctrl["frames_out"]
    heartbeats = {f"0x{protocol.heartbeat_id(n):03X}" for n in protocol.node_ids}
    assert set(account.tail) <= heartbeats  # only heartbeats arrive after the last receive, never a feedback
    # without faults the sent frames are on the bus exactly as logged, in order
    ours = controller_ids(protocol)
    tx = [frame_key(f.frame) for f in log.frames if f.direction == "tx"]
    assert tx == [frame_key(f) for f in sniffed if f.arbitration_id in ours]
    assert len([f for f in sniffed if f.arbitration_id not in ours]) == drive_client["frames_in"]
    print(f"tx={account.log_tx} rx={account.log_rx} tail={account.tail} joined_at={account.joined_at}")

    # time: one monotonic clock, in logging order; feedback after the SYNC it answers
    stamps = [f.frame.timestamp_ns for f in log.frames]
    assert all(a <= b for a, b in zip(stamps, stamps[1:]))
    syncs: dict[int, int] = {}
    counters = []
    feedback = 0
    for logged in log.frames:
        msg = decode(logged.frame, protocol)
        if isinstance(msg, Sync) and logged.direction == "tx":
            counters.append(msg.counter)
            syncs[msg.counter] = logged.frame.timestamp_ns
        elif isinstance(msg, Feedback):
            assert msg.cycle_echo == counters[-1]  # lockstep: every answer is to the latest SYNC
            assert logged.frame.timestamp_ns >= syncs[msg.cycle_echo]
            feedback += 1
    cycles = summary["timing"]["cycles"]
    assert cycles == round(DURATION_S * 500)
    # one SYNC per cycle, counters consecutive (mod 256); then the safe stop's SYNC, a fresh counter
    assert counters[:cycles] == [k % SYNC_MODULUS for k in range(cycles)]
    assert len(counters) == cycles + 1 and counters[-1] != counters[-2]
    assert feedback == 2 * len(counters)  # both drives answered every SYNC, none lost
    # the decoded state: one per cycle, consecutive
    assert [s.cycle for s in log.states] == list(range(cycles))
