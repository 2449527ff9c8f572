"""Helpers for driver tests (a uniquely named module: several conftest.py files share one name).

A small fake drive pair: two DriveNodes on a real python-can virtual bus.

It runs in a thread with its own bus instance, answers SYNC like the firmware
(sample, then latch the newest command) and can inject failures.
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass, field

import can

from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import frame_to_message, message_to_frame
from spray_hil.drive_logic import DriveLogicConfig, DriveNode
from spray_hil.frames import CanFrame
from spray_hil.protocol import ProtocolConfig, Sync, encode_feedback, encode_heartbeat

_channel_ids = itertools.count()


def unique_channel(prefix: str = "drv") -> str:
    return f"{prefix}-{time.monotonic_ns()}-{next(_channel_ids)}"


@dataclass
class Faults:
    """Failure switches; flip them from the test while the fake runs."""

    silent: set[int] = field(default_factory=set)  # node ids that never answer SYNC
    echo_offset: int = 0  # added to the SYNC counter echoed in feedback
    duplicate: bool = False  # send every feedback twice
    garbage: list[CanFrame] = field(default_factory=list)  # sent before each feedback pair


class FakeDrives:
    def __init__(
        self,
        channel: str,
        protocol: ProtocolConfig,
        logic: DriveLogicConfig,
        start_counts: tuple[int, int] = (0, 0),
        counts_per_cycle: tuple[int, int] = (7, -5),
    ) -> None:
        self.protocol = protocol
        self.faults = Faults()
        self.nodes = {n: DriveNode(n, protocol, logic) for n in protocol.node_ids}
        self.counts = dict(zip(protocol.node_ids, start_counts, strict=True))
        self.step = dict(zip(protocol.node_ids, counts_per_cycle, strict=True))
        self.received: list[CanFrame] = []
        self.latched: list[tuple[int, float, float]] = []  # (sync counter, left V, right V)
        self._lock = threading.Lock()
        self._bus = can.Bus(interface="virtual", channel=channel)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-drives", daemon=True)
        self._thread.start()

    def _send(self, frame: CanFrame) -> None:
        self._bus.send(frame_to_message(frame))

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic_ns()
            for node in self.nodes.values():
                if node.heartbeat_due(now):
                    self._send(encode_heartbeat(node.heartbeat(now), self.protocol, now))
            msg = self._bus.recv(timeout=0.005)
            if msg is None:
                continue
            frame = message_to_frame(msg, time.monotonic_ns())
            with self._lock:
                self.received.append(frame)
            replies: list[CanFrame] = []
            sync: Sync | None = None
            volts: dict[int, float] = {}
            for node_id, node in self.nodes.items():
                now = time.monotonic_ns()
                result = node.on_frame(frame, now)
                if node.heartbeat_due(now) and node_id not in self.faults.silent:
                    # a new session or state is announced at once, before any feedback showing it
                    self._send(encode_heartbeat(node.heartbeat(now), self.protocol, now))
                if not isinstance(result, Sync):
                    continue
                sync = result
                sampled_v = node.output_voltage_v  # current reflects the period that just ended
                volts[node_id] = node.on_sync(result.counter, now)
                self.counts[node_id] += self.step[node_id]
                if node_id in self.faults.silent:
                    continue
                fb = node.feedback(result.counter + self.faults.echo_offset, self.counts[node_id], sampled_v / 10.0)
                replies.append(encode_feedback(fb, self.protocol, now))
            if sync is None:
                continue
            with self._lock:
                self.latched.append((sync.counter, *(volts[n] for n in self.protocol.node_ids)))
            for junk in self.faults.garbage:
                self._send(junk)
            for reply in replies:
                self._send(reply)
                if self.faults.duplicate:
                    self._send(reply)

    def received_frames(self) -> list[CanFrame]:
        with self._lock:
            return list(self.received)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._bus.shutdown()


@dataclass
class Rig:
    driver: CanDrivePair
    drives: FakeDrives
    taps: list[tuple[str, CanFrame]]
