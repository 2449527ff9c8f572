"""The socketcand hub with stock python-can clients, raw sockets and child processes."""

from __future__ import annotations

import contextlib

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from spray_hil.bus_load import frame_bits_worst_case
from spray_hil.errors import ConfigError
from spray_hil.virtual_bus.client import READY_PREFIX, parse_ready_line, query_stats
from spray_hil.virtual_bus.hub import STATS_SCHEMA, SocketcandHub

REPO = Path(__file__).resolve().parents[2]
MARKER = 0x7FF


def msg(can_id: int, data: bytes = b"", ext: bool = False) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=ext)


def client_stats(hub: SocketcandHub, state: str = "raw") -> list[dict]:
    return [c for c in hub.stats()["clients"] if c["state"] == state]


# -- routing with stock python-can clients -----------------------------------------------------

def test_frame_reaches_every_other_client_but_not_its_sender(hub, bus_factory, recv_frames, recv_until) -> None:
    a, b, c = bus_factory(hub), bus_factory(hub), bus_factory(hub)
    a.send(msg(0x123, b"\x01\x02"))
    a.send(msg(0x1ABCDEF0, b"", ext=True))
    for bus in (b, c):
        got = recv_frames(bus, 2)
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == [
            (0x123, False, b"\x01\x02"), (0x1ABCDEF0, True, b"")]
    b.send(msg(MARKER))
    # Delivery to a client is FIFO, so had A received its own frames they would precede the marker.
    assert [m.arbitration_id for m in recv_until(a, MARKER)] == [MARKER]


def test_counts_and_bus_load_for_known_traffic(hub_factory, bus_factory, recv_frames) -> None:
    hub = hub_factory(bitrate_bps=500_000)
    a, b, c = bus_factory(hub), bus_factory(hub), bus_factory(hub)
    for i in range(10):
        a.send(msg(0x200 + i, bytes(range(8))))
    for i in range(5):
        a.send(msg(0x1000 + i, b"", ext=True))
    assert len(recv_frames(b, 15)) == 15 and len(recv_frames(c, 15)) == 15
    stats = hub.stats()
    ch = stats["channels"]["can0"]
    assert stats["schema"] == STATS_SCHEMA
    assert (ch["frames_in"], ch["frames_routed"], ch["frames_out"]) == (15, 15, 30)
    assert ch["bus_bits"] == 10 * 135 + 5 * 80 == stats["totals"]["bus_bits"]
    assert ch["bus_load"] * 500_000 * stats["uptime_s"] == pytest.approx(1750, rel=1e-3)
    senders = [cl for cl in stats["clients"] if cl["frames_in"]]
    assert len(senders) == 1 and senders[0]["data_bytes_in"] == 80 and senders[0]["frames_out"] == 0
    receivers = [cl for cl in stats["clients"] if cl["frames_out"]]
    assert [(r["frames_out"], r["data_bytes_out"]) for r in receivers] == [(15, 80), (15, 80)]
    assert stats["totals"]["frames_in"] == 15 and stats["totals"]["frames_out"] == 30
    assert hub.frames_routed() == hub.frames_routed("can0") == 15 and hub.frames_routed("other") == 0


def test_channels_are_separate_buses(hub, bus_factory, recv_frames, recv_until) -> None:
    a, b = bus_factory(hub, "can0"), bus_factory(hub, "can0")
    c, d = bus_factory(hub, "can1"), bus_factory(hub, "can1")
    a.send(msg(0x111, b"\xaa"))
    assert [m.arbitration_id for m in recv_frames(b, 1)] == [0x111]
    c.send(msg(MARKER))
    assert [m.arbitration_id for m in recv_until(d, MARKER)] == [MARKER]
    chans = hub.stats()["channels"]
    assert chans["can0"]["frames_routed"] == 1 and chans["can1"]["frames_routed"] == 1


def test_channel_allow_list_refuses_other_buses(hub_factory, bus_factory) -> None:
    hub = hub_factory(channels=["can0"])
    bus_factory(hub, "can0")
    with pytest.raises(can.CanError, match="could not open bus"):
        bus_factory(hub, "vcan9")


def test_max_clients_refuses_extra_connections(hub_factory, bus_factory) -> None:
    hub = hub_factory(max_clients=2)
    bus_factory(hub), bus_factory(hub)
    with pytest.raises(can.CanError, match="too many clients"):
        bus_factory(hub)
    assert hub.stats()["totals"]["clients_rejected"] == 1


ECHO_CHILD = r"""
import sys, can
port, count = int(sys.argv[1]), int(sys.argv[2])
bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
for _ in range(count):
    m = bus.recv(timeout=20)
    while m is not None and m.is_error_frame:
        m = bus.recv(timeout=20)
    if m is None:
        sys.exit("echo child: timed out")
    bus.send(can.Message(arbitration_id=m.arbitration_id + 1, data=m.data, is_extended_id=m.is_extended_id))
bus.shutdown()
"""

SENDER_CHILD = r"""
import sys, can
port, count = int(sys.argv[1]), int(sys.argv[2])
bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
sent = {0x1ABC0000 + 2 * i for i in range(count)}  # even ids; the echo child answers on odd ones
for can_id in sorted(sent):
    bus.send(can.Message(arbitration_id=can_id, data=can_id.to_bytes(4, "big"), is_extended_id=True))
echoes = own = 0
while echoes < count:
    m = bus.recv(timeout=20)
    if m is None:
        sys.exit("sender child: timed out")
    own += m.arbitration_id in sent
    echoes += (m.arbitration_id - 1) in sent
print(f"own={own} echoes={echoes}")
bus.shutdown()
"""


def test_child_processes_exchange_frames_through_the_hub(hub, bus_factory, recv_frames) -> None:
    b = bus_factory(hub)
    echo = subprocess.Popen([sys.executable, "-c", ECHO_CHILD, str(hub.port), "80"])
    try:
        hub.wait_for_clients(2)
        for i in range(50):
            b.send(msg(0x100, i.to_bytes(2, "big")))
        echoed = recv_frames(b, 50)
        expected = [(0x101, i.to_bytes(2, "big")) for i in range(50)]
        assert [(m.arbitration_id, bytes(m.data)) for m in echoed] == expected
        sender = subprocess.run([sys.executable, "-c", SENDER_CHILD, str(hub.port), "30"],
                                capture_output=True, text=True, timeout=60)
        assert sender.returncode == 0, sender.stderr
        assert sender.stdout.split() == ["own=0", "echoes=30"]  # nothing of its own came back
        seen = recv_frames(b, 60)
        originals = [0x1ABC0000 + 2 * i for i in range(30)]
        assert [m.arbitration_id for m in seen if m.arbitration_id % 2 == 0] == originals
        assert [m.arbitration_id for m in seen if m.arbitration_id % 2 == 1] == [i + 1 for i in originals]
        assert all(m.is_extended_id and bytes(m.data) == (m.arbitration_id & ~1).to_bytes(4, "big") for m in seen)
        assert echo.wait(timeout=30) == 0
    finally:
        echo.kill()
        echo.wait()


# -- broken traffic ----------------------------------------------------------------------------

def test_lines_split_across_tcp_segments_are_reassembled(hub, bus_factory, raw_factory, recv_frames) -> None:
    b = bus_factory(hub)
    raw = raw_factory(hub).handshake()
    for piece in (b"< se", b"nd 12", b"3 2 0", b"1 ", b"f", b"e >", b"< send 1ABCD", b"EF0 0 >"):
        raw.sock.sendall(piece)
        time.sleep(0.01)  # separate segments (TCP_NODELAY is on)
    got = recv_frames(b, 2)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x123, b"\x01\xfe"), (0x1ABCDEF0, b"")]


def test_garbage_and_malformed_lines_are_counted_and_ignored(hub, bus_factory, raw_factory, recv_until) -> None:
    a, b = bus_factory(hub), bus_factory(hub)
    raw = raw_factory(hub).handshake()
    bad = [b"< >", b"< send >", b"< send zz 1 00 >", b"< send 123 9 1 2 3 4 5 6 7 8 9 >", b"< send 800 0 >",
           b"< send 123 2 01 >", b"< send 123 1 \xc3\xa9 >", b"< fdsend 123 0 1 11 >",
           b"<<>",  # two: a "<" restarted by "<", then an empty "<>"
           b"< send " + b"0" * 400 + b" >", b"\x00\xff\x80 noise"]
    raw.sock.sendall(b"".join(bad) + b"< send 321 1 42 >")
    raw.expect(b"< error unknown command >")  # the fdsend
    got = recv_until(b, 0x321)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x321, b"\x42")]
    a.send(msg(0x10))  # the stock clients are unaffected
    assert [m.arbitration_id for m in recv_until(b, 0x10)] == [0x10]
    (stats,) = [c for c in client_stats(hub) if c["bad_lines"]]
    assert stats["bad_lines"] == 11 and stats["garbage_bytes"] == len(b"\x00\xff\x80noise")
    assert stats["frames_in"] == 1


def test_overlong_unterminated_line_is_discarded(hub, bus_factory, raw_factory, recv_until) -> None:
    b = bus_factory(hub)
    raw = raw_factory(hub).handshake()
    raw.sock.sendall(b"< send 123 8 " + b"11 " * 2000)
    raw.sock.sendall(b"< send 124 0 >")
    assert [m.arbitration_id for m in recv_until(b, 0x124)] == [0x124]
    assert hub.stats()["totals"]["bad_lines"] >= 1


def test_silent_client_neither_blocks_others_nor_stays_forever(hub_factory, bus_factory, raw_factory,
                                                               recv_frames) -> None:
    hub = hub_factory(handshake_timeout_s=0.5)
    silent = raw_factory(hub)
    silent.expect(b"< hi >")
    a, b = bus_factory(hub), bus_factory(hub)
    a.send(msg(0x55, b"\x01"))
    assert len(recv_frames(b, 1)) == 1
    assert silent.closed_by_peer()
    assert hub.stats()["totals"]["handshake_timeouts"] == 1


def test_client_disconnecting_mid_frame_is_harmless(hub, bus_factory, raw_factory, recv_until) -> None:
    a, b = bus_factory(hub), bus_factory(hub)
    raw = raw_factory(hub).handshake()
    raw.sock.sendall(b"< send 123 8 11 22 33")
    raw.close()
    a.send(msg(0x77))
    assert [m.arbitration_id for m in recv_until(b, 0x77)] == [0x77]
    assert hub.stats()["channels"]["can0"]["frames_in"] == 1


def test_flooding_client_does_not_starve_the_bus(hub, bus_factory, raw_factory, recv_until, wait_until) -> None:
    a, b = bus_factory(hub), bus_factory(hub)
    received: list[can.Message] = []
    reader = threading.Thread(target=lambda: received.extend(recv_until(b, MARKER, timeout_s=60.0)))
    reader.start()
    flooder = raw_factory(hub).handshake()
    flooder.sock.sendall(b"garbage without brackets " * 40_000)
    flooder.sock.sendall(b"< send 700 1 ee >" * 20_000)
    wait_until(lambda: hub.stats()["totals"]["frames_in"] == 20_000, "the flood to be read")
    wait_until(lambda: all(c["queue_depth"] == 0 for c in client_stats(hub)), "queues to drain")
    a.send(msg(MARKER))
    reader.join(timeout=60.0)
    assert received and received[-1].arbitration_id == MARKER
    (b_stats,) = [c for c in client_stats(hub) if c["frames_out"] and c["frames_in"] == 0]
    flood_seen = sum(m.arbitration_id == 0x700 for m in received)
    # A reader slower than the flood may lose frames, but every one is accounted for.
    assert flood_seen + b_stats["queue_drops"] == 20_000 and b_stats["frames_out"] == flood_seen + 1
    (f_stats,) = [c for c in client_stats(hub) if c["frames_in"] == 20_000]
    assert f_stats["garbage_bytes"] == 40_000 * len("garbagewithoutbrackets")


def test_slow_reader_loses_frames_but_does_not_stall_others(hub_factory, bus_factory, raw_factory,
                                                            wait_until) -> None:
    hub = hub_factory(client_queue_frames=256)
    a, b = bus_factory(hub), bus_factory(hub)
    slow = raw_factory(hub, rcvbuf=4096).handshake()  # never reads again
    received: list[can.Message] = []

    def read_b() -> None:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and not (received and received[-1].arbitration_id == MARKER):
            m = b.recv(timeout=1.0)
            if m is not None:
                received.append(m)

    reader = threading.Thread(target=read_b)
    reader.start()

    def slow_drops() -> int:
        return max(c["queue_drops"] for c in client_stats(hub))

    sent = 0
    while slow_drops() == 0 and sent < 100_000:
        for _ in range(250):  # paced so that B keeps up: only the slow reader may fall behind
            a.send(msg(0x300, sent.to_bytes(4, "big") + b"\x00" * 4))
            sent += 1
        wait_until(lambda: len(received) == sent, f"B to receive {sent} frames")
    a.send(msg(MARKER))
    reader.join(timeout=60.0)
    assert slow_drops() > 0
    got = [int.from_bytes(m.data[:4], "big") for m in received if m.arbitration_id == 0x300]
    assert got == list(range(sent)) and received[-1].arbitration_id == MARKER
    (b_stats,) = [c for c in client_stats(hub) if c["frames_out"] == sent + 1]
    assert b_stats["queue_drops"] == 0
    (slow_stats,) = [c for c in client_stats(hub) if c["queue_drops"]]
    assert slow_stats["frames_out"] + slow_stats["queue_drops"] == sent + 1
    slow.close()


def test_wire_emulation_never_exceeds_the_bit_rate(hub_factory, bus_factory, recv_frames) -> None:
    hub = hub_factory(bitrate_bps=10_000, emulate_bitrate=True, tx_queue_frames=4)
    a, b, c = bus_factory(hub), bus_factory(hub), bus_factory(hub)
    for i in range(25):
        a.send(msg(0x300, bytes([i] * 8)))
        c.send(msg(0x100, bytes([i] * 8)))
    got: list[can.Message] = []
    while len(got) < 50:
        chunk = recv_frames(b, 1, timeout_s=30.0)
        assert chunk, f"only {len(got)} of 50 frames"
        got += chunk
        snap = hub.stats()
        assert snap["channels"]["can0"]["bus_bits"] <= 10_000 * snap["uptime_s"]
    for can_id in (0x100, 0x300):
        assert [m.data[0] for m in got if m.arbitration_id == can_id] == list(range(25))  # per-sender FIFO
    assert hub.stats()["channels"]["can0"]["bus_bits"] == 50 * 135


# -- lifecycle, stats and the command line -------------------------------------------------------

def test_close_is_idempotent_and_stats_survive_it(hub_factory, bus_factory, recv_frames) -> None:
    hub = hub_factory()
    a, b = bus_factory(hub), bus_factory(hub)
    a.send(msg(1))
    recv_frames(b, 1)
    hub.close()
    hub.close()
    assert hub.frames_routed() == 1
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection((hub.host, hub.port), timeout=5.0).close()


def _start_hub_process(*args: str, module: str = "spray_hil.virtual_bus") -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen([sys.executable, "-m", module, "--port", "0", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    ready = parse_ready_line(line)
    if ready is None:
        proc.kill()
        raise AssertionError(f"no ready line, got {line!r}; stderr: {proc.communicate()[1]}")
    return proc, ready[1]


def test_hub_process_ready_line_live_query_stats_file_and_clean_sigterm(tmp_path, recv_frames) -> None:
    stats_file = tmp_path / "hub.json"
    proc, port = _start_hub_process("--stats-file", str(stats_file), "--stats-interval", "0.1",
                                    "--stats-json", "--faults", str(REPO / "configs/faults/realistic.yaml"))
    try:
        a = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
        b = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
        for i in range(200):
            a.send(msg(0x180, i.to_bytes(2, "big")))
        a.send(msg(MARKER))
        got = [m for m in recv_frames(b, 201, timeout_s=5.0) if m.arbitration_id in (0x180, MARKER)]
        live = query_stats("127.0.0.1", port)
        assert live["fault_seed"] == 20240601 and live["channels"]["can0"]["frames_in"] == 201
        assert live["channels"]["can0"]["frames_routed"] == len(got)  # routed == what the only receiver logged
        deadline = time.monotonic() + 10
        while not (stats_file.exists() and json.loads(stats_file.read_text())["totals"]["frames_in"] == 201):
            assert time.monotonic() < deadline, "stats file not updated"
            time.sleep(0.02)
        a.shutdown()
        b.shutdown()
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    final = json.loads(out.strip().splitlines()[-1])
    assert final["channels"]["can0"]["frames_routed"] == len(got)
    assert json.loads(stats_file.read_text())["totals"]["frames_routed"] == len(got)


@pytest.mark.parametrize("module", ["spray_hil.virtual_bus", "spray_hil.virtual_bus.cli"])
def test_hub_process_rejects_a_bad_fault_script(tmp_path, module: str) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("drop:\n  - probability: 1.5\n")
    proc = subprocess.run([sys.executable, "-m", module, "--faults", str(bad)], cwd=REPO,
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and READY_PREFIX not in proc.stdout
    assert str(bad) in proc.stderr and "drop.0.probability" in proc.stderr


def test_hub_process_reports_a_busy_port() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run([sys.executable, "-m", "spray_hil.virtual_bus", "--port", str(port)], cwd=REPO,
                              capture_output=True, text=True, timeout=30, env={**os.environ})
    assert proc.returncode == 1 and f"127.0.0.1:{port}" in proc.stderr


def test_raw_protocol_rtr_echo_stats_and_bcm_mode(hub, raw_factory) -> None:
    sender, receiver = raw_factory(hub).handshake(), raw_factory(hub).handshake()
    sender.sock.sendall(b"< sendrtr 1ABCDEF0 3 >< echo >")
    sender.expect(b"< echo >")
    receiver.expect(b"< rtr 1ABCDEF0 ")
    receiver.expect(b" 3 >")
    receiver.sock.sendall(b"< bcmmode >")  # leaves raw mode: receives nothing more
    receiver.expect(b"< ok >")
    sender.sock.sendall(b"< send 001 0 >< stats >")
    sender.expect(b"< stats ")
    sender.expect(b"} >")
    stats = hub.stats()
    assert stats["channels"]["can0"]["frames_routed"] == 2 and stats["channels"]["can0"]["frames_out"] == 1
    assert stats["channels"]["can0"]["bus_bits"] == frame_bits_worst_case(0, True) + frame_bits_worst_case(0, False)


def test_out_of_range_hub_settings_are_config_errors() -> None:
    with pytest.raises(ConfigError, match=r"bitrate_bps=0, client_queue_frames=0"):
        SocketcandHub(bitrate_bps=0, client_queue_frames=0)
    with pytest.raises(ConfigError, match="invalid channel name"):
        SocketcandHub(channels=["can 0"])


def test_emulated_wire_lets_control_ids_past_a_high_id_flood(hub_factory, bus_factory, raw_factory,
                                                             recv_until, wait_until) -> None:
    # 2 kbit/s: an 8-byte frame holds the wire for 67.5 ms, so a 64-frame backlog is seconds long
    # and arrival-order routing would put every control frame behind it.
    hub = hub_factory(bitrate_bps=2_000, emulate_bitrate=True)
    control, rx = bus_factory(hub), bus_factory(hub)
    flooder = raw_factory(hub).handshake()
    flooder.sock.sendall(b"< send 7F0 8 ee ee ee ee ee ee ee ee >" * 400)  # the rest waits in TCP buffers

    def backlog() -> int:
        return int(hub.stats()["channels"]["can0"]["wire_backlog"])

    wait_until(lambda: backlog() >= 32, "the flood to queue on the wire")
    flood_seen = 0
    for cycle in range(3):
        flood_routed = hub.frames_routed() - 3 * cycle  # flood frames on the bus before this cycle
        assert backlog() >= 16
        for can_id in (0x080, 0x201, 0x202):  # SYNC and the two commands
            control.send(msg(can_id, bytes([cycle])))
        got = recv_until(rx, 0x202, timeout_s=30.0)
        assert [(m.arbitration_id, m.data[0]) for m in got if m.arbitration_id != 0x7F0] == [
            (0x080, cycle), (0x201, cycle), (0x202, cycle)]
        flood_seen += sum(m.arbitration_id == 0x7F0 for m in got)
        # Only the frame on the wire (and any that ended while the sends were in flight) went first.
        assert flood_seen <= flood_routed + 3, (cycle, flood_seen, flood_routed)




# -- the binary fast path (direct bus) against the checked path ---------------------------------

def _mixed_records() -> bytes:
    """Good and bad records in one write: padding garbage, RTR, extended, dlc 9, an error flag, a 12-bit id."""
    from spray_hil.virtual_bus.fastlink import RECORD
    recs = [RECORD.pack(0x080, 2, 0, b"\x01\x02" + b"\xff" * 6),      # non-zero padding: zeroed on the bus
            RECORD.pack(0x1234567 | 0x8000_0000, 8, 99, bytes(range(8))),
            RECORD.pack(0x300 | 0x4000_0000, 4, 0, b"\xee" * 8),       # remote: its data is not carried
            RECORD.pack(0x181, 9, 0, bytes(8)),                       # dlc 9: bad
            RECORD.pack(0x0F0 | 0x2000_0000, 1, 0, b"\x05"),          # error flag: the checked conversion
            RECORD.pack(0x800, 1, 0, b"\x01"),                        # 12-bit standard id: bad
            RECORD.pack(0x7FE, 0, 0, b"")]
    return b"".join(recs)


def _run_mixed(hub: SocketcandHub) -> tuple[list[tuple[int, int, bytes]], list[str], dict[str, int]]:
    from spray_hil.virtual_bus.fastlink_bus import SprayHubBus
    a = SprayHubBus(channel="can0", host=hub.host, port=hub.port)
    b = SprayHubBus(channel="can0", host=hub.host, port=hub.port)
    c = can.Bus(interface="socketcand", host=hub.host, port=hub.port, channel="can0")
    try:
        hub.wait_for_clients(3)
        time.sleep(hub.handshake_grace_s + 0.1)  # the stock client's hold is over
        a._write(_mixed_records())
        a.send_raw([(MARKER, b"")])
        got: list[tuple[int, int, bytes]] = []
        while not got or got[-1][0] != MARKER:
            batch = b.recv_raw(5.0)
            assert batch, f"only {got} arrived"
            got += [(w, dlc, data) for w, dlc, _ts, data in batch]
        seen: list[str] = []  # the stock client's view (it drops the remote frame: test_remote_frames.py)
        while not seen or not seen[-1].endswith(f":{MARKER:X}"):
            m = c.recv(5.0)
            assert m is not None, f"only {seen} arrived"
            seen.append(f"{m.is_remote_frame}:{m.is_extended_id}:{bytes(m.data).hex()}:{m.arbitration_id:X}")
        snap = hub.stats()
        counts = {f"{k}{i}": c_[k] for i, c_ in enumerate(snap["clients"]) for k in CLIENT_COUNTS}
        counts.update({k: snap["channels"]["can0"][k] for k in ("frames_in", "frames_routed", "frames_out", "bus_bits")})
        return got, seen, counts
    finally:
        for bus in (a, b, c):
            bus.shutdown()


CLIENT_COUNTS = ("frames_in", "frames_out", "data_bytes_in", "data_bytes_out", "bad_lines")


def test_binary_fast_path_routes_and_counts_exactly_as_the_checked_path(hub_factory) -> None:
    direct = hub_factory()
    checked = hub_factory(bitrate_bps=1_000_000_000, emulate_bitrate=True)  # emulation: no fast path
    assert direct._bus == {} and checked.emulate_bitrate
    fast = _run_mixed(direct)
    slow = _run_mixed(checked)
    assert direct._bus["can0"].direct and not checked._bus["can0"].direct
    assert fast == slow
    got = fast[0]
    assert [w for w, _, _ in got] == [0x080, 0x1234567 | 0x8000_0000, 0x300 | 0x4000_0000, 0x0F0, 0x7FE, MARKER]
    assert got[0][2] == b"\x01\x02" + bytes(6) and got[2][1:] == (4, bytes(8))
    assert fast[2]["bad_lines0"] == 2


def test_control_exchange_keeps_running_while_a_client_floods_a_high_id_on_the_emulated_wire(hub_factory,
                                                                                          wait_until) -> None:
    from spray_hil.virtual_bus.fastlink import RECORD
    from spray_hil.virtual_bus.fastlink_bus import SprayHubBus
    hub = hub_factory(emulate_bitrate=True)  # 1 Mbit/s: the flood alone fills the wire
    opts = {"channel": "can0", "host": hub.host, "port": hub.port}
    ctl, drv, flooder = SprayHubBus(**opts), SprayHubBus(**opts), SprayHubBus(**opts)
    stop = threading.Event()
    flood = RECORD.pack(0x7F0, 8, 0, b"\xee" * 8) * 256

    def flood_forever() -> None:
        while not stop.is_set():
            try:
                flooder._write(flood)  # blocks while the hub holds the flooder back (its full tx queue)
            except can.CanError:
                return

    thread = threading.Thread(target=flood_forever, daemon=True)
    try:
        hub.wait_for_clients(3)
        thread.start()
        wait_until(lambda: hub.stats()["channels"]["can0"]["wire_backlog"] >= 32, "the flood to queue")
        flood_at_drives = 0
        for cycle in range(100):
            ctl.send_raw([(0x201, bytes([cycle])), (0x202, bytes([cycle])), (0x080, bytes([cycle]))])
            order: list[int] = []
            while 0x080 not in order:
                batch = drv.recv_raw(5.0)
                assert batch, f"cycle {cycle}: the SYNC never reached the drives"
                flood_at_drives += sum(w == 0x7F0 for w, *_ in batch)
                order += [w for w, _dlc, _ts, data in batch if w != 0x7F0 and data[0] == cycle]
            assert order == [0x201, 0x202, 0x080]  # the controller's own order on the wire
            drv.send_raw([(0x181, bytes([cycle])), (0x182, bytes([cycle]))])
            answers: set[int] = set()
            while answers != {0x181, 0x182}:
                batch = ctl.recv_raw(5.0)
                assert batch, f"cycle {cycle}: feedback never came back past the flood"
                answers |= {w for w, _dlc, _ts, data in batch if w in (0x181, 0x182) and data[0] == cycle}
        assert flood_at_drives > 0 and hub.stats()["channels"]["can0"]["wire_backlog"] >= 16  # it flooded throughout
    finally:
        stop.set()
        for bus in (ctl, drv, flooder):
            bus.shutdown()
        thread.join(5.0)


@pytest.mark.parametrize("emulate", [False, True])
def test_acceptance_filters_keep_a_flood_from_the_clients_that_do_not_want_it(hub_factory, raw_factory,
                                                                             emulate) -> None:
    from spray_hil.virtual_bus.fastlink_bus import SprayHubBus
    hub = hub_factory(bitrate_bps=1_000_000_000, emulate_bitrate=emulate)
    filtered = raw_factory(hub)  # the binary link, with filters set before the switch
    filtered.expect(b"< hi >")
    filtered.sock.sendall(b"< open can0 >")
    filtered.expect(b"< ok >")
    filtered.sock.sendall(b"< sprayhub-filter 180:7FFFFFF0 80000000:80000000 >")  # 0x180..0x18F, every extended
    filtered.expect(b"< ok >")
    filtered.sock.sendall(b"< sprayhub-filter 180 >")  # malformed: refused, the filters stay
    filtered.expect(b"< error unknown command >")
    filtered.sock.sendall(b"< sprayhub-binary >")
    filtered.expect(b"< ok >")
    sender = SprayHubBus(channel="can0", host=hub.host, port=hub.port)
    everything = SprayHubBus(channel="can0", host=hub.host, port=hub.port)
    try:
        hub.wait_for_clients(3)
        sender.send_raw([(0x7F0, b"\xee")] * 50 + [(0x181, b"\x01"), (0x080, b"\x02"), (0x18F, b"")])
        sender.send(can.Message(arbitration_id=0x7F0 << 18, data=b"\x03", is_extended_id=True))
        sender.send(can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=2, is_extended_id=False))
        from spray_hil.virtual_bus.fastlink import RECORD, RECORD_SIZE
        want = 3
        buf = b""
        while len(buf) < want * RECORD_SIZE:
            buf += filtered.sock.recv(4096)
        words = [w for w, *_ in RECORD.iter_unpack(buf)]
        # not 0x7F0, not the SYNC, and not the remote 0x181: the mask includes the RTR bit, as in SocketCAN
        assert words == [0x181, 0x18F, (0x7F0 << 18) | 0x8000_0000]
        got = 0
        while got < 55:
            batch = everything.recv_raw(5.0)
            assert batch, f"{got} of 55 frames reached the client without filters"
            got += len(batch)
        clients = {c["id"]: c for c in hub.stats()["clients"]}
        assert sorted(c["frames_out"] for c in clients.values()) == [0, 3, 55]
        assert sum(c["bad_lines"] for c in clients.values()) == 1
    finally:
        sender.shutdown()
        everything.shutdown()


def test_a_flood_written_at_once_enters_the_emulated_wire_no_faster_than_its_transmit_queue(hub_factory,
                                                                                           wait_until) -> None:
    """A CAN controller queues a few dozen frames; a sender's backlog stays in its socket, not in the hub.

    Read whole (256 KiB at a time), a flood's backlog would enter the wire's queue in one
    callback of the hub's loop, holding every other client's frames and the wire's timers.
    """
    from spray_hil.virtual_bus.fastlink import RECORD
    from spray_hil.virtual_bus.fastlink_bus import SprayHubBus
    hub = hub_factory(emulate_bitrate=True, tx_queue_frames=64)
    opts = {"channel": "can0", "host": hub.host, "port": hub.port}
    flooder, ctl = SprayHubBus(**opts), SprayHubBus(**opts)
    flood = RECORD.pack(0x7F0, 8, 0, b"\xee" * 8) * 12_000  # ≈ 1.6 s of a 1 Mbit/s wire, in one write

    def write_all() -> None:
        with contextlib.suppress(can.CanError):  # cut short by the shutdown below
            flooder._write(flood)

    writer = threading.Thread(target=write_all, daemon=True)
    try:
        hub.wait_for_clients(2)
        writer.start()
        wait_until(lambda: hub.stats()["channels"]["can0"]["wire_backlog"] >= 32, "the flood to queue")
        backlogs = []
        for cycle in range(20):
            backlogs.append(hub.stats()["channels"]["can0"]["wire_backlog"])
            ctl.send_raw([(0x080, bytes([cycle]))])
            time.sleep(0.01)
        assert writer.is_alive()  # still flooding: most of it waits in the socket
        assert max(backlogs) <= 2 * 64, backlogs  # the queue and at most one read beyond it
    finally:
        for bus in (flooder, ctl):
            bus.shutdown()
        writer.join(5.0)
