"""The receive loop every virtual drive endpoint runs on its bus.

One place for the rules both drive families follow: receive in short slices so a stop request and
the firmware's timers (watchdog, heartbeat, real-time physics) are served between frames, and tell
a quiet bus from a dead link (python-can's socketcand client returns None for both).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import can

from spray_hil.drivers.transport import link_dead_reason
from spray_hil.errors import BusError

RECV_SLICE_S = 0.005


def serve_bus(bus: can.BusABC, *, who: str, stop: threading.Event, clock: Callable[[], int], end_ns: int | None,
              on_message: Callable[[can.Message, int], bool], housekeeping: Callable[[int], None]) -> None:
    """Receive until ``stop`` is set, ``end_ns`` passes or the link dies (:class:`BusError` naming ``who``).

    ``on_message(msg, now_ns)`` handles one frame and returns False when the frame was refused
    before it reached the firmware (the timers then wait for the next one).
    """
    while not stop.is_set():
        now = clock()
        if end_ns is not None and now >= end_ns:
            return
        try:
            msg = bus.recv(timeout=RECV_SLICE_S)
        except (can.CanError, OSError) as exc:
            raise BusError(f"{who}: receive failed: {exc}") from exc
        now = clock()
        if msg is None:
            dead = link_dead_reason(bus)
            if dead is not None:
                raise BusError(f"{who}: bus link lost: {dead}")
        elif not on_message(msg, now):
            continue
        housekeeping(now)
