"""Drives attached to an in-process hub's bus (virtual_bus/attached.py): real hub, real python-can clients."""

from __future__ import annotations

import time
from collections.abc import Iterator

import can
import pytest

from spray_hil.config import load_builtin_config
from spray_hil.drivers.base import WheelCommand
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import TransportConfig, message_to_frame
from spray_hil.errors import BusError
from spray_hil.frames import CanFrame, RawFrame
from spray_hil.protocol import DriveState, ProtocolConfig
from spray_hil.runtime.rig import wait_until
from spray_hil.virtual_bus.attached import LocalPort
from spray_hil.virtual_bus.drive_sim import VirtualDrives
from spray_hil.virtual_bus.hub import SocketcandHub

from typing import Any as BusFactory, Any as HubFactory  # the fixtures of conftest.py

CFG = load_builtin_config("asr")
PROTO: ProtocolConfig = CFG.hil.protocol


_PORTS: list[LocalPort] = []


@pytest.fixture(autouse=True)
def _shut_ports() -> Iterator[None]:
    yield
    while _PORTS:
        _PORTS.pop().shutdown()


def _attached_drives(hub: SocketcandHub) -> tuple[LocalPort, VirtualDrives]:
    port = LocalPort("can0")
    _PORTS.append(port)
    drives = VirtualDrives(port, CFG, "straight", PROTO, CFG.hil.drive_logic, "lockstep")
    hub.attach(port, drives)
    return port, drives


def _pair(hub: SocketcandHub) -> CanDrivePair:
    transport = TransportConfig(interface="sprayhub", host=hub.host, port=hub.port, channel="can0")
    return CanDrivePair.open(transport=transport, protocol=PROTO)


def test_attached_drives_answer_a_client_and_a_sniffer_sees_sync_before_feedback(
        hub_factory: HubFactory, bus_factory: BusFactory) -> None:
    hub = hub_factory()
    port, drives = _attached_drives(hub)
    sniffer = bus_factory(hub)
    hub.wait_for_clients(2)  # the attached port and the sniffer
    time.sleep(0.3)  # the hub holds a stock client's first frames for its handshake grace
    with _pair(hub) as pair:
        pair.clear_fault()
        pair.enable()
        fb = None
        for k in range(1, 40):
            fb = pair.cycle(WheelCommand(6.0, 6.0), k, 2_000_000_000)
        assert fb is not None and fb.drive_state == (DriveState.ENABLED, DriveState.ENABLED)
        assert fb.counts[0] > 0 and fb.counts[1] > 0  # the plant moved under the commands
    assert drives.stats.syncs >= 39 and port.errors == 0
    seen: list[CanFrame] = []
    end = time.monotonic() + 5.0  # heartbeats go on: read what the sniffer holds, boundedly
    while time.monotonic() < end and len(seen) < 39 * 5:
        msg = sniffer.recv(1.0)
        if msg is not None:
            seen.append(message_to_frame(msg, 0))
    kinds = [f.arbitration_id for f in seen if f.arbitration_id in (PROTO.sync_id, PROTO.feedback_id(1))]
    first_sync = kinds.index(PROTO.sync_id)
    # every feedback the sniffer saw follows the SYNC it answers: the node runs after the SYNC was routed
    assert kinds[first_sync:first_sync + 2] == [PROTO.sync_id, PROTO.feedback_id(1)]
    # and never two feedbacks of node 1 without a SYNC between them (each answers its own SYNC)
    assert all(not (a == b == PROTO.feedback_id(1)) for a, b in zip(kinds, kinds[1:]))
    routed = hub.stats()["channels"]["can0"]["frames_routed"]
    assert routed >= 39 * 5  # commands, SYNC and both feedbacks of each cycle went over the channel


def test_a_failing_node_is_counted_and_the_bus_keeps_routing(hub_factory: HubFactory, bus_factory: BusFactory) -> None:
    class Broken:
        calls = 0

        def serve_raw_batch(self, frames: list[RawFrame], now_ns: int) -> None:
            Broken.calls += 1
            raise RuntimeError("firmware bug")

        def housekeeping_if_due(self, now_ns: int) -> None:
            """No timers: only the frames matter here."""

    hub = hub_factory()
    port = LocalPort("can0")
    _PORTS.append(port)
    hub.attach(port, Broken())
    a, b = bus_factory(hub), bus_factory(hub)
    hub.wait_for_clients(3)
    a.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
    msg = b.recv(5.0)
    assert msg is not None and msg.arbitration_id == 0x123
    wait_until(lambda: port.errors >= 1, 5.0, "the node's failure counted")
    assert Broken.calls >= 1


def test_port_refuses_misuse(hub_factory: HubFactory) -> None:
    port = LocalPort("can0")
    with pytest.raises(can.CanOperationError, match="not attached"):
        port.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
    with pytest.raises(can.CanOperationError, match="pushed"):
        port.recv(0.01)
    hub = hub_factory(channels=["can1"])
    other = LocalPort("can0")
    _PORTS.append(other)
    with pytest.raises(BusError, match="not allowed"):
        hub.attach(other, _Quiet())
    port.shutdown()
    port.shutdown()  # safe twice
    assert port.link_dead_reason() is not None


def test_the_node_is_ticked_between_frames(hub_factory: HubFactory) -> None:
    """Heartbeats need no traffic: the loop's timer serves the node's housekeeping."""
    hub = hub_factory()
    _, drives = _attached_drives(hub)
    t0 = time.monotonic()
    wait_until(lambda: drives.stats.frames_tx >= 4, 5.0, "heartbeats from a quiet bus")
    assert time.monotonic() - t0 < 5.0


class _Quiet:
    """A node that takes frames and ticks and does nothing with them (only its attachment is tested)."""

    def serve_raw_batch(self, frames: list[RawFrame], now_ns: int) -> None:
        """Takes the frames, keeps none."""

    def housekeeping_if_due(self, now_ns: int) -> None:
        """No timers."""


def test_a_flood_on_another_id_never_reaches_the_filtered_controller(hub_factory: HubFactory) -> None:
    import threading

    from spray_hil.virtual_bus.fastlink_bus import SprayHubBus

    hub = hub_factory()
    _attached_drives(hub)
    flooder = SprayHubBus(channel="can0", host=hub.host, port=hub.port)
    stop = threading.Event()
    sent = [0]

    def flood() -> None:
        while not stop.is_set():
            flooder.send_raw([(0x7F0, b"\xff" * 8)] * 32)
            sent[0] += 32
            time.sleep(0.0005)

    thread = threading.Thread(target=flood, daemon=True)
    try:
        with _pair(hub) as pair:
            thread.start()
            pair.clear_fault()
            pair.enable()
            for k in range(1, 60):
                pair.cycle(WheelCommand(3.0, 3.0), k, 2_000_000_000)
            # a flood of a known size while the controller listens (how much of it the flooding thread
            # gets out during the 59 cycles is the GIL's say: the hub, the pair and the flooder share it)
            deadline = time.monotonic() + 20.0
            while sent[0] < 4000 and time.monotonic() < deadline:
                time.sleep(0.01)
            health = pair.health()
        stats = hub.stats()
    finally:
        stop.set()
        thread.join(5)
        flooder.shutdown()
    assert health.timeouts == 0 and "unknown_id" not in health.rejected
    flood_in = next(c for c in stats["clients"] if c["frames_in"] > 1000)["frames_in"]
    controller = min((c for c in stats["clients"] if 0 < c["frames_in"] < 1000), key=lambda c: c["frames_out"])
    assert flood_in > 10 * controller["frames_out"]  # the hub kept the flood from the controller
    assert controller["frames_out"] >= 2 * 59  # and still delivered every feedback


def test_frames_already_here_are_taken_before_the_timers_run() -> None:
    """A tick that comes first after a stall must not judge frames waiting for their turn as missing."""
    import asyncio

    from spray_hil.virtual_bus.fastlink import RECORD

    calls: list[str] = []

    class Node:
        def serve_raw_batch(self, frames: list[RawFrame], now_ns: int) -> None:
            calls.append(f"frames:{len(frames)}")

        def housekeeping_if_due(self, now_ns: int) -> None:
            calls.append("timers")

    class Channel:
        deferred = None  # not inside a client's read: the port takes its turn on the loop

        def join(self, _port: object) -> None: ...

        def leave(self, _port: object) -> None: ...

    async def scenario() -> None:
        port = LocalPort("can0", tick_s=10.0)
        _PORTS.append(port)
        port.attach(Channel(), Node())  # type: ignore[arg-type]
        port.enqueue(RECORD.pack(0x201, 7, 0, bytes(7)), 7)  # arrived; its delivery is queued behind
        port._on_tick()  # the timer that was already due
        await asyncio.sleep(0)
        port.detach()

    asyncio.run(scenario())
    assert calls[0] == "frames:1" and "timers" in calls


def test_the_drives_acceptance_filter_keeps_other_ids_out_and_lets_malformed_frames_on_their_ids_in(
        hub_factory: HubFactory, bus_factory: BusFactory) -> None:
    from spray_hil.drivers.can_drive import drive_acceptance_filters
    from spray_hil.virtual_bus.fastlink_bus import filter_words

    hub = hub_factory()
    port = LocalPort("can0", filters=filter_words(drive_acceptance_filters(PROTO)))
    _PORTS.append(port)
    drives = VirtualDrives(port, CFG, "straight", PROTO, CFG.hil.drive_logic, "lockstep")
    hub.attach(port, drives)
    other = bus_factory(hub)
    hub.wait_for_clients(2)
    time.sleep(0.3)  # the hub holds a stock client's first frames for its handshake grace
    for _ in range(200):  # another device's traffic: never reaches the drives' firmware
        other.send(can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False))
    # a 29-bit frame carrying node 1's command id: the firmware's to reject and count
    other.send(can.Message(arbitration_id=PROTO.command_id(1), data=bytes(7), is_extended_id=True))

    def left_rejected() -> dict[str, int]:
        return {str(reason): n for reason, n in drives.nodes[0].rejected.items()}

    wait_until(lambda: left_rejected().get("extended_id", 0) == 1, 5.0, "the 29-bit frame on the command id")
    with _pair(hub) as pair:  # and the drives still take their own traffic
        pair.clear_fault()
        pair.enable()
        fb = pair.cycle(WheelCommand(3.0, 3.0), 1, 2_000_000_000)
        fb = pair.cycle(WheelCommand(3.0, 3.0), 2, 2_000_000_000)
        assert fb.drive_state == (DriveState.ENABLED, DriveState.ENABLED)
    assert hub.stats()["channels"]["can0"]["frames_routed"] >= 201  # the bus carried the other traffic
    assert "unknown_id" not in left_rejected() and drives.stats.rejected.get("undecodable", 0) == 0
