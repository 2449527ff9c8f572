"""A client that floods one high CAN id through the hub, in a thread: the benchmarks' disturbance.

On a real bus a device babbling on a high id only delays the control frames by the frame on
the wire (they win arbitration); through the hub it also costs the machine's CPU (this client,
the hub's emulated wire). ``spray-hil bench hil --flood`` and ``bench hub --flood`` run one beside
the control traffic; ``tools/flood_rig.py`` with its knobs (id, frames per write, pacing).
"""

from __future__ import annotations

import threading
import time
from types import TracebackType
from typing import Self

import can

from spray_hil.runtime import rig

FLOOD_ID = 0x7F0  # above every id of the protocol's defaults (SYNC 0x080, feedback 0x18x, commands 0x20x)


class Flooder:
    """Writes ``batch`` frames of ``can_id`` per write to the hub on ``port``, every ``pace_s`` (0: at once).

    Unpaced, it sends as fast as the hub takes the frames: under bit-rate emulation the hub's
    transmit queue for this client holds it back, as a CAN controller's full queue would.
    ``frames_sent`` counts what was written; ``error`` says why the flood ended early (the hub
    went away), else None. :meth:`close` stops it and is safe twice.
    """

    def __init__(self, port: int, can_id: int = FLOOD_ID, batch: int = 64, pace_s: float = 0.0) -> None:
        if not 0 <= can_id <= 0x7FF or not 1 <= batch <= 1024 or not 0 <= pace_s <= 1.0:
            raise ValueError(f"Flooder: can_id 0x{can_id:X} (11-bit), batch {batch} (1..1024), pace_s {pace_s} (0..1)")
        self.port, self.can_id, self.batch, self.pace_s = port, can_id, batch, pace_s
        self.frames_sent = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="flooder", daemon=True)

    def start(self) -> Self:
        self._thread.start()
        return self

    def _run(self) -> None:
        frames = [(self.can_id, b"\xff" * 8)] * self.batch
        try:
            bus = can.Bus(interface="sprayhub", channel=rig.CHANNEL, host=rig.LOOPBACK, port=self.port)
        except (can.CanError, OSError) as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            return
        try:
            while not self._stop.is_set():
                bus.send_raw(frames)  # type: ignore[attr-defined]
                self.frames_sent += self.batch
                if self.pace_s:
                    time.sleep(self.pace_s)
        except (can.CanError, OSError) as exc:  # the hub went away: the run's own result says the rest
            if not self._stop.is_set():
                self.error = f"{type(exc).__name__}: {exc}"
        finally:
            bus.shutdown()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)

    def summary(self) -> dict[str, object]:
        return {"id": f"0x{self.can_id:X}", "frames_sent": self.frames_sent, "batch": self.batch,
                "pace_ms": self.pace_s * 1e3, "ended_by": self.error}

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
