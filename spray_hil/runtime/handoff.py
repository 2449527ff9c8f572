"""The background side of a non-blocking hand-off from the control loop (telemetry, Foxglove).

The loop only appends to a bounded deque and sets an event; a background thread drains it. One
loop for every such sink: wake on the event (or every ``poll_s``, so a missed wake costs at most
that), drain, and on close drain once more so nothing queued before the close is lost.
"""

from __future__ import annotations

import threading
from collections.abc import Callable


def drain_until_closed(wake: threading.Event, drain: Callable[[], None], closing: Callable[[], bool],
                       poll_s: float = 0.5) -> None:
    while True:
        wake.wait(poll_s)
        wake.clear()
        drain()
        if closing():
            drain()
            return
