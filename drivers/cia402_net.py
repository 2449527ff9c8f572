"""canopen's :class:`~canopen.Network` on one of our python-can buses, shared by the CiA 402 driver
and the virtual CiA 402 drive.

Two changes to the library's network, both about who owns the bus:

- every send goes through one lock (SDO, PDO, SYNC, NMT, EMCY and heartbeat may come from
  different threads; a socketcand socket must not interleave two frames), is shown to a frame
  tap as a :class:`~spray_hil.frames.CanFrame`, and may be muted per COB-ID (a fault script's
  silent drive);
- periodic messages (heartbeat producers) are not python-can's threaded cyclic tasks but entries
  that :meth:`Cia402Network.poll` sends when due, so that the process that owns the bus decides
  when they go out (the virtual drive from its serve loop, the driver from its pump thread).

Received frames reach canopen through :meth:`Cia402Network.feed` (the caller reads the bus).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import can
import canopen

from spray_hil.drivers.transport import message_to_frame
from spray_hil.errors import BusError
from spray_hil.frames import CanFrame

FrameTap = Callable[[str, CanFrame], None]


class PolledPeriodic:
    """A periodic message sent by :meth:`Cia402Network.poll` (canopen's PeriodicMessageTask surface)."""

    def __init__(self, network: Cia402Network, can_id: int, data: bytes, period_s: float) -> None:
        self._network, self.can_id, self.data = network, can_id, bytes(data)
        self.period_ns = max(1, int(period_s * 1e9))
        self.next_ns = network.clock_ns()  # the first one at once, as python-can's tasks do

    def update(self, data: bytes) -> None:
        self.data = bytes(data)

    def stop(self) -> None:
        self._network.periodic.discard(self)


class Cia402Network(canopen.Network):
    """A canopen network whose bus I/O the caller owns (see the module docstring)."""

    def __init__(
        self, bus: can.BusABC, *, clock_ns: Callable[[], int] = time.monotonic_ns, on_frame: FrameTap | None = None,
        muted: Callable[[int], bool] | None = None,
    ) -> None:
        super().__init__(bus)
        self.clock_ns = clock_ns
        self._tap = on_frame
        self._muted = muted
        self._send_lock = threading.Lock()
        self.periodic: set[PolledPeriodic] = set()
        self.muted_frames = 0
        self.send_error: str | None = None

    def send_message(self, can_id: int, data: bytes | bytearray | list[int], remote: bool = False) -> None:
        if self._muted is not None and self._muted(can_id):
            self.muted_frames += 1
            return
        payload = bytes(data)
        msg = can.Message(arbitration_id=can_id, data=payload, is_extended_id=can_id > 0x7FF, is_remote_frame=remote)
        now = self.clock_ns()
        try:
            with self._send_lock:
                self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.send_error = str(exc)
            raise BusError(f"CANopen: sending 0x{can_id:03X} failed: {exc}") from exc
        if self._tap is not None:
            self._tap("tx", CanFrame(can_id, b"" if remote else payload, can_id > 0x7FF, remote, False, now))

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> PolledPeriodic:  # type: ignore[override]
        task = PolledPeriodic(self, can_id, data, period)
        self.periodic.add(task)
        return task

    def poll(self, now_ns: int) -> None:
        """Send the periodic messages that are due (at most one each: a late poll does not burst)."""
        for task in list(self.periodic):
            if now_ns >= task.next_ns:
                task.next_ns = max(task.next_ns + task.period_ns, now_ns)
                self.send_message(task.can_id, task.data)

    def feed(self, msg: can.Message, now_ns: int) -> None:
        """Hand one received frame to canopen's subscribers (timestamps in seconds of ``clock_ns``)."""
        if msg.is_error_frame:
            return
        if self._tap is not None:
            self._tap("rx", message_to_frame(msg, now_ns))
        self.notify(msg.arbitration_id, msg.data, now_ns * 1e-9)


SHIPPED_EDS = "spray_cia402.eds"


def load_object_dictionary(node_id: int, eds: str | None = None) -> canopen.ObjectDictionary:
    """The object dictionary of ``node_id`` from ``eds`` (a file path) or the shipped virtual drive's EDS."""
    from importlib import resources

    from spray_hil.errors import ConfigError

    try:
        if eds is None:
            text = resources.files("spray_hil.configs.cia402").joinpath(SHIPPED_EDS).read_text(encoding="utf-8")
            import io

            stream = io.StringIO(text)
            stream.name = SHIPPED_EDS  # type: ignore[misc]  # import_od picks the format by the name
            return canopen.import_od(stream, node_id)
        return canopen.import_od(eds, node_id)
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(f"hil.cia402.eds: {eds or SHIPPED_EDS}: cannot be read as an EDS/DCF: {exc}") from exc
