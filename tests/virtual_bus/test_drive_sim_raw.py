"""The drive endpoint's raw-frame fast path (``sprayhub``) against its python-can path (socketcand).

Two endpoints on two channels of one real hub, fed the same traffic by a controller on each
channel: the raw path must answer with the same frames and end in the same firmware state.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import can
import pytest

from spray_hil.config import Config, load_builtin_config
from spray_hil.counters import next_session
from spray_hil.crc import frame_crc
from spray_hil.drivers.transport import supports_raw
from spray_hil.frames import CanFrame
from spray_hil.protocol import (
    NmtCommand,
    NmtCommandCode,
    Sync,
    VoltageCommand,
    encode_command,
    encode_nmt,
    encode_sync,
)
from spray_hil.virtual_bus import drive_sim
from spray_hil.virtual_bus.drive_sim import VirtualDrives
from spray_hil.virtual_bus.fastlink_bus import SprayHubBus
from spray_hil.virtual_bus.hub import SocketcandHub

BOOT_SESSION = 0x2A5
CYCLES = 60


@pytest.fixture
def cfg() -> Config:
    return load_builtin_config("asr")


class _Endpoint:
    def __init__(self, bus: can.BusABC, cfg: Config) -> None:
        self.drives = VirtualDrives(bus, cfg, "straight", cfg.hil.protocol, cfg.hil.drive_logic, "lockstep")
        self.thread = threading.Thread(target=self.drives.serve, daemon=True)
        self.thread.start()

    def close(self) -> dict[str, object]:
        self.drives.stop()
        self.thread.join(10.0)
        self.drives.close()
        return self.drives.summary()


def _controller_traffic(cfg: Config) -> list[list[CanFrame | can.Message]]:
    """Batches a controller sends: enable both nodes, then cycles of two commands and SYNC, with junk."""
    p = cfg.hil.protocol
    session = {n: BOOT_SESSION for n in p.node_ids}
    batches: list[list[CanFrame | can.Message]] = []
    for code in (NmtCommandCode.CLEAR_FAULT, NmtCommandCode.ENABLE):  # CLEAR_FAULT outside FAULT: spends a session
        for node in p.node_ids:
            batches.append([encode_nmt(NmtCommand(code, node, session[node]), p)])
            session[node] = next_session(session[node])
    for k in range(CYCLES):
        batch: list[CanFrame | can.Message] = [
            encode_command(VoltageCommand(n, 3.0 + 0.05 * k * (1 if n == 1 else -1), True, (k + 1) % 4096, session[n]), p)
            for n in p.node_ids]
        if k == 20:  # refused frames on the control path: each node counts them, on either path
            body = b"\x01\x02\x03\x04\x05\x06"
            batch.append(CanFrame(p.command_id(1), body + bytes(((frame_crc(p.command_id(1), body) ^ 1),))))
            batch.append(can.Message(arbitration_id=p.command_id(2), is_extended_id=True, data=bytes(7)))
        batch.append(encode_sync(Sync(k % 256), p))
        batches.append(batch)
    return batches


def _send(bus: SprayHubBus, batch: list[CanFrame | can.Message]) -> None:
    with bus.batch():  # one write: the endpoint gets the whole batch in one wake-up
        for item in batch:
            if isinstance(item, CanFrame):
                bus.send_raw([(item.arbitration_id, item.data)])
            else:
                bus.send(item)


def _drive_frames(bus: SprayHubBus, ids: set[int], want_feedback: int, timeout_s: float) -> list[tuple[int, bytes]]:
    out: list[tuple[int, bytes]] = []
    deadline = time.monotonic() + timeout_s
    while sum(1 for i, _ in out if i in ids) < want_feedback and time.monotonic() < deadline:
        out.extend((w, d[:n]) for w, n, _ts, d in bus.recv_raw(0.05))
    return out


@pytest.fixture
def hub() -> Iterator[SocketcandHub]:
    hub = SocketcandHub(port=0, channels=("raw", "pycan")).start()
    yield hub
    hub.close()


def test_raw_path_answers_with_the_same_frames_as_the_python_can_path(
    hub: SocketcandHub, cfg: Config, monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(drive_sim.secrets, "randbits", lambda bits: BOOT_SESSION)  # both pairs boot alike
    p = cfg.hil.protocol
    fast_bus = can.Bus(interface="sprayhub", channel="raw", host=hub.host, port=hub.port)
    ascii_bus = can.Bus(interface="socketcand", channel="pycan", host=hub.host, port=hub.port)
    assert supports_raw(fast_bus) and not supports_raw(ascii_bus)
    ctl = {name: SprayHubBus(channel=name, host=hub.host, port=hub.port) for name in ("raw", "pycan")}
    endpoints = {"raw": _Endpoint(fast_bus, cfg), "pycan": _Endpoint(ascii_bus, cfg)}
    for name in ("raw", "pycan"):
        hub.wait_for_clients(2, channel=name)
    feedback_ids = {p.feedback_id(n) for n in p.node_ids}
    seen: dict[str, list[tuple[int, bytes]]] = {"raw": [], "pycan": []}
    try:
        for batch in _controller_traffic(cfg):
            syncs = sum(1 for f in batch if isinstance(f, CanFrame) and f.arbitration_id == p.sync_id)
            for name, bus in ctl.items():
                _send(bus, batch)
                seen[name] += _drive_frames(bus, feedback_ids, 2 * syncs, 10.0) if syncs else []
        time.sleep(0.2)  # the last heartbeats of the NMT steps and the junk
        for name, bus in ctl.items():
            seen[name] += _drive_frames(bus, set(), 1, 0.1)
    finally:
        summaries = {name: ep.close() for name, ep in endpoints.items()}
        for bus in ctl.values():
            bus.shutdown()

    feedback = {name: [f for f in frames if f[0] in feedback_ids] for name, frames in seen.items()}
    assert len(feedback["raw"]) == 2 * CYCLES
    assert feedback["raw"] == feedback["pycan"]  # the same answers, byte for byte, in the same order
    # every state and session a node announced, on either path (how many periodic ones: the wall clock's say)
    hb_ids = {p.heartbeat_id(n) for n in p.node_ids}
    # (not the boot heartbeat: python-can's socketcand client may send its first frame before the hub
    # has taken its rawmode, a start-up race of that client that the drive code cannot see)
    boot = BOOT_SESSION.to_bytes(2, "little")
    announced = {name: {(i, d[0] & 0x3, d[5:7]) for i, d in frames if i in hb_ids and d[5:7] != boot}
                 for name, frames in seen.items()}
    assert len(announced["raw"]) == 2 * 2  # after CLEAR_FAULT, after ENABLE
    assert announced["raw"] == announced["pycan"]
    for key in ("frames_rx", "syncs", "physics_steps", "states", "output_voltage_v", "undecodable"):
        assert summaries["raw"][key] == summaries["pycan"][key], key
    for a, b in zip(summaries["raw"]["nodes"], summaries["pycan"]["nodes"]):  # type: ignore[arg-type]
        for key in ("state", "session", "accepted_commands", "rejected", "ignored_frames"):
            assert a[key] == b[key], key
    assert summaries["raw"]["states"] == ["ENABLED", "ENABLED"]
    assert all(n["rejected"] for n in summaries["raw"]["nodes"])  # type: ignore[index, union-attr]
