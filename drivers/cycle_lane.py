"""The plain real-time cycle of a :class:`~spray_hil.drivers.can_drive.CanDrivePair` in one compiled call.

:func:`spray_hil.cycle_kernel.lane_cycle` reads SYNC k's two answers from the link's records,
steps the compiled controller and writes both commands and SYNC k+1; this module binds it to a
drive pair on a record link (``SupportsRecords``: the hub's ``sprayhub`` interface, SocketCAN's
raw path) and keeps the driver's books as its own cycles would: the commands' alive counters, the
encoder unwrapping, the cycle and feedback-age bookkeeping its health reports, the SYNC's send
time, the taps.

While the lane runs cycles it holds the counters and the unwrapping in its arrays
(:meth:`CycleLane.acquire`); any cycle it does not take — a heartbeat in the batch, an answer
missing or stale, a drive in FAULT — it gives back, bytes and state (:meth:`CycleLane.release`),
and the driver's Python path runs that cycle as it always does: the lane is a shortcut for the
plain cycle, never a second set of rules.
"""

from __future__ import annotations

import time
from typing import Any

import can
import numpy as np

from spray_hil.controller_kernel import CompiledController
from spray_hil.crc import _CRC8H2F
from spray_hil.cycle_kernel import (
    FO_APPLIED_L,
    FO_APPLIED_R,
    LANE_FALLBACK,
    LANE_REFUSED,
    LS_ALIVE_L,
    LS_ALIVE_R,
    N_FO,
    carried,
    carry,
    compiled_lane_cycle,
    lane_state,
)
from spray_hil.controller import DriveOutput
from spray_hil.drivers.base import WheelFeedback
from spray_hil.drivers.can_drive import _STAMP_TOLERANCE_NS, CanDrivePair
from spray_hil.drivers.transport import clock_pair, supports_records
from spray_hil.errors import BusError
from spray_hil.frames import MAX_STAMP_AGE_NS
from spray_hil.protocol import ALIVE_MODULUS, CURRENT_SCALE_A, DriveState, voltage_raw_limit

__all__ = ["CycleLane"]

_STATES = tuple(DriveState)
_HELD = int(DriveOutput.HELD)
#: records a read takes at most (a cycle's are 2; a backlog is the Python path's)
_RX_RECORDS = 64


class CycleLane:
    """One run's compiled plain cycles on ``pair`` with ``controller`` (build it with :meth:`for_pair`).

    Per cycle: :meth:`step` (read, decode, control, encode; False: not taken, the cycle is the
    driver's), then :meth:`output`, :meth:`feedback` and :meth:`send` — or :meth:`discard` when what
    was encoded is not to be sent (a stall since the wake-up; ``refused``: a voltage the codec
    refuses, whose error the driver's own path then raises). ``taken``/``given_back`` count the cycles.
    """

    def __init__(self, pair: CanDrivePair, controller: CompiledController, kernel: Any) -> None:
        bus = pair._bus
        size, _data_at, stamp_at = bus.record_layout
        proto = pair.protocol
        self._pair, self._bus, self._kernel = pair, bus, kernel
        self._unpack = bus.record_struct.iter_unpack
        node_l, node_r = self._nodes = proto.node_ids
        self._ls = lane_state(bus.record_layout, (proto.feedback_id(node_l), proto.feedback_id(node_r)),
                              (proto.command_id(node_l), proto.command_id(node_r)), proto.sync_id,
                              proto.counts_width_bits, voltage_raw_limit(proto), MAX_STAMP_AGE_NS)
        self._table = np.array(_CRC8H2F, np.int64)
        self._fo = np.zeros(N_FO, np.int64)
        self._rx = np.zeros(_RX_RECORDS * size, np.uint8)
        self._tx = np.zeros(3 * size, np.uint8)
        self._rxv, self._txv = memoryview(self._rx), memoryview(self._tx)
        # the commands' and SYNC's wall-clock stamps, written as they are sent (int64 words of the records)
        self._stamps = tuple(range(stamp_at // 8, 3 * size // 8, size // 8)) if stamp_at >= 0 else ()
        self._stamp_words = self._tx.view(np.int64)
        self._controller = controller.kernel_arrays()
        self._owned = False
        self._flags = (0, 0)
        self.refused = False
        self.taken = 0
        self.given_back = 0

    @classmethod
    def for_pair(cls, drives: object, controller: object) -> CycleLane | None:
        """The lane where it applies — a :class:`CanDrivePair` on a record link with bus stamps on the
        machine's clock, its frames tapped in batches or not at all, a compiled controller and numba —
        else None (every cycle then runs in Python)."""
        if not (type(drives) is CanDrivePair and isinstance(controller, CompiledController)):
            return None
        if not (supports_records(drives._bus) and drives._bus_stamps) or (drives._tap is not None and drives._raw_tap is None):
            return None
        kernel = compiled_lane_cycle()  # compiled, or loaded from numba's cache, here: not in a period
        return None if kernel is None else cls(drives, controller, kernel)

    # ------------------------------------------------------------- state
    def acquire(self) -> bool:
        """Take the driver's per-cycle state into the lane's arrays; False when the driver is not in
        a state the lane's plain cycle covers (a session unknown, counts not yet seen, frames queued)."""
        if self._owned:
            return True
        pair = self._pair
        node_l, node_r = self._nodes
        sessions, unwrap = pair._sessions, pair._unwrap
        if (node_l not in sessions or node_r not in sessions or unwrap[0]._raw is None or unwrap[1]._raw is None
                or pair._rx or pair._link_error is not None):
            return False
        carry(self._ls, (pair._alive[node_l], pair._alive[node_r]), (sessions[node_l], sessions[node_r]),
              (unwrap[0]._raw, unwrap[1]._raw), (unwrap[0]._total, unwrap[1]._total))
        # heartbeats change only on the driver's path, which runs only after release()
        heartbeats = pair._heartbeats
        hb_l, hb_r = heartbeats.get(node_l), heartbeats.get(node_r)
        self._flags = (0 if hb_l is None else int(hb_l[0].faults), 0 if hb_r is None else int(hb_r[0].faults))
        self._owned = True
        return True

    def release(self) -> None:
        """Hand the counters and the unwrapping back to the driver (its Python path runs next)."""
        if not self._owned:
            return
        pair = self._pair
        node_l, node_r = self._nodes
        alive, raw, counts = carried(self._ls)
        pair._alive = {node_l: alive[0], node_r: alive[1]}
        for i, unwrap in enumerate(pair._unwrap):
            unwrap._raw, unwrap._total = raw[i], counts[i]
        self._owned = False

    # ------------------------------------------------------------- cycle
    def step(self, k: int, t_ns: int, late_ns: float, next_late_ns: float) -> bool:
        """SYNC k's answers in, the controller's cycle on them, commands and SYNC k+1 encoded; False when
        the cycle is not the lane's (bytes and state given back: run it on the driver's path).

        Raises :class:`~spray_hil.errors.BusError` when the link failed, and the codec's own error for
        a voltage it refuses (the controller's step has run).
        """
        pair = self._pair
        sent_k, sent_ns = pair._sync_sent
        if sent_k != k or not self.acquire():
            return self._give_back(0)
        try:
            n = self._bus.recv_records_into(self._rxv)
        except can.CanError as exc:
            pair._mark_down(f"receive failed: {exc}")
            raise BusError(f"receiving on {self._bus.channel_info}: {exc}") from exc
        if n < 0:
            return self._give_back(0)
        mono, wall = clock_pair()
        c = self._controller
        status = self._kernel(self._rx, n, self._ls, self._table, self._fo, c[0], c[1], c[2], c[3], c[4], self._tx,
                              float(t_ns), k % 256, (k + 1) % 256, mono, wall, sent_ns - _STAMP_TOLERANCE_NS,
                              float(late_ns), float(next_late_ns))
        if status == LANE_FALLBACK:
            return self._give_back(n)
        node_l, node_r = self._nodes
        with pair._lock:
            pair._cycles += 1
            pair._feedback_rx_ns[node_l] = pair._feedback_rx_ns[node_r] = mono
        pair._read_ns[node_l] = pair._read_ns[node_r] = mono
        raw_tap = pair._raw_tap
        if raw_tap is not None:
            raw_tap("rx", mono, list(self._unpack(self._rxv[:n])))
        self.taken += 1
        # a voltage the codec refuses: the step has run, nothing is encoded to send (see discard)
        self.refused = status == LANE_REFUSED
        return True

    def _give_back(self, n: int) -> bool:
        if n:
            self._bus.unread_records(self._rxv[:n])
        self.release()
        self.given_back += 1
        return False

    def feedback(self, k: int) -> WheelFeedback:
        """SYNC k's feedback as the driver's :meth:`~spray_hil.drivers.base.DrivePair.collect` returns it."""
        raw_l, raw_r, c_l, c_r, i_l, i_r, s_l, s_r, f_l, f_r, _, _, received = self._fo.tolist()
        sent_ns = self._pair._sync_sent[1]
        return WheelFeedback(k, (c_l, c_r), (raw_l, raw_r), (i_l * CURRENT_SCALE_A, i_r * CURRENT_SCALE_A),
                             (_STATES[s_l], _STATES[s_r]), self._flags, sent_ns, max(received, sent_ns),
                             (f_l == 1, f_r == 1))

    @property
    def held(self) -> bool:
        """Whether a drive kept its previous output at this cycle's SYNC (its command came late or not at all)."""
        fo = self._fo
        return bool(fo[FO_APPLIED_L] == _HELD or fo[FO_APPLIED_R] == _HELD)

    def send(self, k: int) -> None:
        """The commands and SYNC k encoded by :meth:`step`, in one write, stamped now; the driver's
        books as its ``send_cycle`` keeps them. Raises :class:`~spray_hil.errors.BusError` when the link failed."""
        pair = self._pair
        sent_ns = pair._clock()
        words = self._stamp_words
        if self._stamps:
            wall = time.time_ns()  # the frames' time on the bus (the hub keeps a sender's stamp)
            for i in self._stamps:
                words[i] = wall
        try:
            with pair._send_lock:
                self._bus.send_records(self._txv)
        except (can.CanError, OSError) as exc:
            pair._mark_down(f"send failed: {exc}")
            raise BusError(f"sending a cycle's frames on {self._bus.channel_info}: {exc}") from exc
        pair._sync_sent = (k, sent_ns)
        raw_tap = pair._raw_tap
        if raw_tap is not None:
            raw_tap("tx", sent_ns, list(self._unpack(self._txv)))

    def discard(self) -> None:
        """Not sending what :meth:`step` encoded: the commands' counters back (a refused cycle took
        none), the state to the driver, whose path sends instead."""
        if not self.refused:
            ls = self._ls
            ls[LS_ALIVE_L] = (ls[LS_ALIVE_L] - 1) % ALIVE_MODULUS
            ls[LS_ALIVE_R] = (ls[LS_ALIVE_R] - 1) % ALIVE_MODULUS
        self.refused = False
        self.release()

    def output(self) -> list[float]:
        """The controller's output of the cycle :meth:`step` ran (``controller_kernel.FLAT_*``)."""
        return self._controller[4].tolist()  # type: ignore[no-any-return]

    @property
    def sync_sent_ns(self) -> int:
        """When the SYNC sent last left (the driver's clock), by the lane or the driver's path."""
        return self._pair._sync_sent[1]
