"""Malformed frames at the real VirtualDrives, through a bus: rejected, counted by reason, never a voltage.

In process on python-can's ``virtual`` interface (every frame kind python-can
can carry: RTR, error and FD frames included), and across processes through the
socketcand hub (what that link can carry; RTR via a raw ``< sendrtr >`` line).

The voltage field is fixed point (int16, 1 mV): NaN and ±inf cannot be sent as
such. What arrives instead is their bit patterns: a float32 NaN/±inf's low
three bytes put reserved bits into the flag byte; half-float NaN/+inf read as
int16 are beyond the ±24 V limit. (Half-float −inf, 0xFC00, reads as −1.024 V:
a valid voltage — the codec cannot tell, and the CRC/alive checks decide.)
"""

from __future__ import annotations

import socket
import struct
import threading
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from spray_hil.drivers.base import WheelCommand
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import TransportConfig, frame_to_message, open_bus
from spray_hil.config import load_config_file
from spray_hil.crc import frame_crc
from spray_hil.drive_logic import DriveLogicConfig
from spray_hil.frames import CanFrame
from spray_hil.protocol import (
    ALIVE_MODULUS,
    DriveState,
    FaultFlags,
    ProtocolConfig,
    RejectReason,
    VoltageCommand,
    encode_command,
)
from spray_hil.virtual_bus.drive_sim import VirtualDrives

from spray_hil.runtime.rig import Child, config_with_hil, last_json, start_drives, start_hub

LEFT = 1
CID = 0x201
EVIL_V = 20.0  # what every malformed command "asks" for


def _sealed(arbitration_id: int, body: bytes) -> bytes:
    return body + bytes((frame_crc(arbitration_id, body),))


ENABLE = 0x1000  # command bytes 2-3, above the 12-bit alive counter


def malformed(last_sent: CanFrame, proto: ProtocolConfig, *, socketcand: bool) -> Iterator[tuple[str, can.Message, str]]:
    """``(name, message, expected reason)``; ``last_sent`` is the controller's latest command for LEFT."""
    evil = round(EVIL_V * 1000)
    session = last_sent.data[4:6]  # the drive's current session: these frames fail for other reasons

    def _cmd_body(raw: int, word: int, session: bytes = session) -> bytes:
        return raw.to_bytes(2, "little", signed=True) + word.to_bytes(2, "little") + session

    last_alive = int.from_bytes(last_sent.data[2:4], "little") & (ALIVE_MODULUS - 1)
    nxt = (last_alive + 1) % ALIVE_MODULUS
    good_evil = _sealed(CID, _cmd_body(evil, ENABLE | nxt))

    def msg(data: bytes, aid: int = CID, **kw: object) -> can.Message:
        return can.Message(arbitration_id=aid, data=data, is_extended_id=bool(kw.pop("ext", False)), **kw)  # type: ignore[arg-type]

    yield "short DLC", msg(good_evil[:3]), "wrong_dlc"
    yield "long DLC", msg(good_evil + b"\x00"), "wrong_dlc"
    yield "empty", msg(b""), "wrong_dlc"
    yield "unknown id", msg(good_evil, 0x123), "unknown_id"
    yield "command id as 29-bit", msg(good_evil, CID, ext=True), "extended_id"
    yield "29-bit unknown", msg(good_evil, 0x18FF0201, ext=True), "extended_id"
    yield "bad CRC", msg(good_evil[:-1] + bytes((good_evil[-1] ^ 0x5A,))), "bad_crc"
    yield "CRC of another node", msg(_sealed(0x202, _cmd_body(evil, ENABLE | last_alive))), "bad_crc"
    other = bytes((session[0] ^ 1, session[1]))
    yield "another session", msg(_sealed(CID, _cmd_body(evil, ENABLE | nxt, other))), "stale_session"
    yield "repeated alive", msg(last_sent.data), "repeated_counter"
    stale = encode_command(
        VoltageCommand(LEFT, EVIL_V, True, (last_alive - 5) % ALIVE_MODULUS, int.from_bytes(session, "little")), proto
    )
    yield "stale alive", msg(stale.data), "stale_counter"
    yield "+32.767 V", msg(_sealed(CID, _cmd_body(0x7FFF, ENABLE | nxt))), "out_of_range"
    yield "-32.768 V", msg(_sealed(CID, _cmd_body(-0x8000, ENABLE | nxt))), "out_of_range"
    yield "24.001 V", msg(_sealed(CID, _cmd_body(24_001, ENABLE | nxt))), "out_of_range"
    for name, value in (("NaN", float("nan")), ("+inf", float("inf")), ("-inf", float("-inf"))):
        yield f"float32 {name} bytes", msg(_sealed(CID, struct.pack("<f", value) + session)), "reserved_bits"
    for name, bits in (("NaN", 0x7E00), ("+inf", 0x7C00)):
        yield f"float16 {name} bits", msg(_sealed(CID, _cmd_body(struct.unpack("<h", struct.pack("<H", bits))[0], ENABLE | nxt))), "out_of_range"
    if not socketcand:  # the socketcand ASCII link cannot carry these
        yield "RTR on the command id", can.Message(arbitration_id=CID, is_remote_frame=True, dlc=4, is_extended_id=False), "remote_frame"
        yield "error frame", can.Message(arbitration_id=0x008, is_error_frame=True, data=b"\x00" * 8, is_extended_id=False), "error_frame"
        yield "CAN FD frame", can.Message(arbitration_id=CID, is_fd=True, data=bytes(12), is_extended_id=False), "undecodable"


@pytest.fixture
def virtual_rig(tmp_path: Path) -> Iterator[tuple[VirtualDrives, CanDrivePair, can.BusABC, list[CanFrame]]]:
    cfg = load_config_file(config_with_hil("asr", out_dir=tmp_path, hil={"loop": {"time_mode": "lockstep"}}))
    hil = cfg.hil
    channel = f"malformed-{uuid.uuid4().hex}"
    drives = VirtualDrives(can.Bus(interface="virtual", channel=channel), cfg, "straight", hil.protocol,
                           DriveLogicConfig(bad_frame_trip_count=5), "lockstep")
    serve = threading.Thread(target=drives.serve, daemon=True)
    serve.start()
    sent: list[CanFrame] = []
    pair = CanDrivePair(can.Bus(interface="virtual", channel=channel), hil.protocol,
                        on_frame=lambda d, f: sent.append(f) if d == "tx" and f.arbitration_id == CID else None)
    attacker = can.Bus(interface="virtual", channel=channel)
    try:
        yield drives, pair, attacker, sent
    finally:
        pair.close()
        attacker.shutdown()
        drives.close()
        serve.join(timeout=5)


def test_every_malformed_frame_is_rejected_counted_and_never_a_voltage(virtual_rig) -> None:
    drives, pair, attacker, sent = virtual_rig
    left = drives.nodes[0]
    k = iter(range(10_000))
    second = 1_000_000_000
    pair.clear_fault()
    pair.cycle(None, next(k), second)
    pair.enable()
    volts = 1.0
    pair.cycle(WheelCommand(volts, -volts), next(k), second)
    assert left.output_voltage_v == volts
    expected: Counter[str] = Counter()
    for i in range(len(list(malformed(sent[-1], pair.protocol, socketcand=False)))):
        # rebuilt each time: the alive-counter cases are relative to the latest valid command
        name, message, reason = list(malformed(sent[-1], pair.protocol, socketcand=False))[i]
        attacker.send(message)
        fb = pair.cycle(None, next(k), second)  # SYNC only: latch whatever the drive now holds
        got = dict(left.rejected)
        got_counts = {str(r): n for r, n in got.items()}
        got_counts["undecodable"] = drives.stats.rejected.get("undecodable", 0)
        expected[reason] += 1
        assert got_counts.get(reason, 0) == expected[reason], (name, got_counts)
        assert left.output_voltage_v == volts, name  # held: the garbage did not become a voltage
        assert fb.drive_state[0] is DriveState.ENABLED, name
        volts = round(volts + 0.25, 3)  # a fresh valid command resets the bad-frame run
        pair.cycle(WheelCommand(volts, -volts), next(k), second)
        assert left.output_voltage_v == volts and drives.nodes[1].output_voltage_v == -volts
    assert left.rejected_total == sum(n for r, n in expected.items() if r != "undecodable")


def test_bad_frame_trip_count_consecutive_bad_frames_latch_the_safe_state(virtual_rig) -> None:
    drives, pair, attacker, sent = virtual_rig
    left = drives.nodes[0]
    k = iter(range(10_000))
    second = 1_000_000_000
    pair.clear_fault()
    pair.cycle(None, next(k), second)
    pair.enable()
    pair.cycle(WheelCommand(3.0, 3.0), next(k), second)
    aimed = ("short DLC", "long DLC", "bad CRC", "command id as 29-bit", "RTR on the command id")
    bad = [m for name, m, _ in malformed(sent[-1], pair.protocol, socketcand=False) if name in aimed][:4]
    for message in bad:  # 4 in a row: one short of the trip
        attacker.send(message)
    fb = pair.cycle(WheelCommand(3.5, 3.5), next(k), second)  # valid: the run of bad frames restarts
    assert fb.drive_state == (DriveState.ENABLED, DriveState.ENABLED) and left.output_voltage_v == 3.5
    bad = [m for name, m, _ in malformed(sent[-1], pair.protocol, socketcand=False) if name in aimed]
    for message in bad:  # 5 in a row
        attacker.send(message)
    fb = pair.cycle(WheelCommand(3.5, 3.5), next(k), second)
    assert fb.drive_state[0] is DriveState.FAULT and left.faults & FaultFlags.BAD_FRAMES
    assert left.output_voltage_v == 0.0
    # the right drive saw the same frames, but they were not aimed at its control ids
    assert drives.nodes[1].state is DriveState.ENABLED
    fb = pair.cycle(WheelCommand(3.5, 3.5), next(k), second)
    assert fb.drive_state[0] is DriveState.FAULT and left.output_voltage_v == 0.0  # latched
    pair.clear_fault()
    pair.enable()
    fb = pair.cycle(WheelCommand(2.0, 2.0), next(k), second)
    assert fb.drive_state[0] is DriveState.ENABLED and left.output_voltage_v == 2.0


# ------------------------------------------------------------ across processes


def _raw_rtr(port: int, can_id: int, dlc: int) -> None:
    """An RTR frame through a hand-written socketcand session (the stock client cannot send one)."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        buf = b""
        for line, reply in ((None, b"< hi >"), (b"< open can0 >", b"< ok >")):
            if line:
                sock.sendall(line)
            while reply not in buf:
                buf += sock.recv(256)
        sock.sendall(f"< sendrtr {can_id:03X} {dlc} >".encode())
        time.sleep(0.05)  # let the hub route it before the connection closes


def test_malformed_frames_through_the_hub_to_the_drive_process(tmp_path: Path) -> None:
    hub, port = start_hub()
    children: list[Child] = [hub]
    try:
        cfg = config_with_hil("asr", out_dir=tmp_path, hil={"loop": {"time_mode": "lockstep"}})
        drives = start_drives(port, "lockstep", config=cfg)
        children.append(drives)
        proto = load_config_file(cfg).hil.protocol
        transport = TransportConfig(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
        sent: list[CanFrame] = []
        attacker = open_bus(transport)
        with CanDrivePair.open(transport=transport, protocol=proto,
                               on_frame=lambda d, f: sent.append(f) if d == "tx" and f.arbitration_id == CID else None) as pair:
            k = iter(range(10_000))
            second = 5_000_000_000
            pair.clear_fault()
            pair.cycle(None, next(k), second)
            pair.enable()
            pair.cycle(WheelCommand(1.0, 1.0), next(k), second)
            expected: Counter[str] = Counter()
            for i in range(len(list(malformed(sent[-1], proto, socketcand=True)))):
                _, message, reason = list(malformed(sent[-1], proto, socketcand=True))[i]
                attacker.send(message)
                fb = pair.cycle(WheelCommand(1.0, 1.0), next(k), second)  # fresh and valid: resets the bad run
                assert fb.drive_state == (DriveState.ENABLED, DriveState.ENABLED)
                # the drive process's acceptance filter (drive_acceptance_filters: NMT, SYNC and the
                # command ids, any frame kind) keeps a frame on an id of no drive off its firmware
                if reason != "unknown_id":
                    expected[reason] += 1
            # a remote frame end to end: a raw socketcand client sends it, the hub carries it, and
            # the drive process (on the binary link, which carries RTR frames) rejects it by name.
            # python-can's stock socketcand client would drop it (docs/protocol.md).
            _raw_rtr(port, CID, 4)
            fb = pair.cycle(WheelCommand(1.0, 1.0), next(k), second)
            assert fb.drive_state == (DriveState.ENABLED, DriveState.ENABLED)
            expected["remote_frame"] += 1
            for _ in range(5):  # the trip, across the processes
                body = b"\x00\x00\x00\x10" + pair.session(LEFT).to_bytes(2, "little")  # right DLC, wrong CRC
                attacker.send(frame_to_message(CanFrame(CID, body + bytes(((frame_crc(CID, body) + 1) % 256,)))))
            fb = pair.cycle(WheelCommand(1.0, 1.0), next(k), second)
            assert fb.drive_state[0] is DriveState.FAULT
            expected["bad_crc"] += 5
            time.sleep(0.3)  # a heartbeat carries the count and the last reason
            pair.cycle(None, next(k), second)
            hb = pair.health().nodes[0].last_heartbeat
            assert hb is not None and hb.faults & FaultFlags.BAD_FRAMES and hb.last_reject is RejectReason.BAD_CRC
        attacker.shutdown()
        _, out, _ = drives.stop()
    finally:
        for child in reversed(children):
            child.kill()
    left = last_json(out)["nodes"][0]
    assert left["rejected"] == dict(expected), (left["rejected"], dict(expected))
    assert "unknown_id" not in left["rejected"]  # filtered before the firmware, as in a drive's CAN controller
    assert left["state"] == "FAULT" and left["faults"] == "BAD_FRAMES" and left["output_voltage_v"] == 0.0
