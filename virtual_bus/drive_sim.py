"""The virtual drive endpoint: two emulated 70 W / 33:1 servo drives on a CAN bus.

Each drive runs the same firmware logic a real one would
(:class:`spray_hil.drive_logic.DriveNode`: state machine, alive/CRC checks,
command watchdog, heartbeats) in front of the ONE physics implementation that
the offline simulator uses (:class:`spray_hil.plant.RobotPlant`: motors,
gearboxes, body, tank, soil and the paper's disturbances).

Time modes
----------
lockstep  physics advances exactly one control period per SYNC: SYNC(k) first
          integrates [t_(k−1), t_k) with the voltages latched at SYNC(k−1), then
          samples the encoders and latches the newest valid commands. The run
          is then identical to the offline simulator whatever the machine's load.
realtime  physics follows the wall clock in steps of one control period, timed
          by the SYNCs as a real drive's sampling is: SYNC(k) advances the
          plant by the whole periods since the previous SYNC (at least one;
          two after a lost SYNC) and samples it; a controller that falls silent
          no longer times anything, so from 1.5 periods after the last SYNC the
          plant free-runs on the wall clock with the voltages it has. A SYNC's
          time is its time on the bus (the frame's stamp: the sender's, where
          it gave one), not when this process got round to it: a real drive
          latches at the SYNC on its wire, and the hub's and this process's
          scheduling delays are not physics (docs/protocol.md, "Time stamps").

The firmware's watchdog and heartbeats always use the wall clock (a dead
controller stops sending SYNCs too, and the drives must still fall to 0 V). In
lockstep the plant is frozen between SYNCs, so a late command moves nothing:
the watchdog timeout is stretched to ``lockstep_watchdog_ns`` there, so that a
loaded machine cannot turn a reproducible run into a watchdog trip.

Safety record: for each node the summary keeps when its watchdog was last fed
(a valid command while ENABLED, or the ENABLE itself), when it faulted and how
long after that feed, every state transition, and its rejections by reason, so
a test can check "0 V within 1.5 × the watchdog timeout" on the drive's own
clock. :meth:`VirtualDrives.serve_reconnecting` keeps the firmware and the
physics running while the bus is gone (as a real drive behind a dead gateway:
the watchdog trips, the plant coasts) and re-attaches when it comes back.
"""

from __future__ import annotations

import contextlib
import copy
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from spray_hil.drivers.transport import batched, frame_to_message, message_to_frame, supports_raw
from spray_hil.config import Config, ScenarioName
from spray_hil.drive_logic import DriveLogicConfig, DriveNode
from spray_hil.errors import BusError, FrameError
from spray_hil.frames import STD_ID_MAX, CanFrame, RawFrame
from spray_hil.plant import RobotPlant
from spray_hil.raw_codec import RawDriveCodec
from spray_hil.protocol import (
    DriveState,
    FaultFlags,
    FrameRejected,
    SYNC_MODULUS,
    Message,
    NmtCommand,
    ProtocolConfig,
    Sync,
    VoltageCommand,
    decode,
    encode_heartbeat,
)
from spray_hil.trajectories import make_trajectory
from spray_hil.virtual_bus.fastlink import frame_of
from spray_hil.virtual_bus.faults import FaultScript
from spray_hil.virtual_bus.serving import RECV_SLICE_S as _RECV_SLICE_S
from spray_hil.virtual_bus.serving import OffGridPlant, SyncClock, bus_time_ns, serve_bus
from spray_hil.virtual_bus.stall_watch import StallWatch

_RECONNECT_INTERVAL_S = 0.1
_EVENTS_KEPT = 1000


@dataclass
class DriveSimStats:
    frames_rx: int = 0
    frames_tx: int = 0
    syncs: int = 0
    physics_steps: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    faults: list[str] = field(default_factory=list)
    tx_offline: int = 0  # frames the firmware produced while the bus was gone
    late_syncs: int = 0  # real time: SYNCs handled half a period or more after they were on the bus
    disconnects: int = 0
    reconnects: int = 0


@dataclass
class NodeRecord:
    """Safety bookkeeping of one node, on the endpoint's clock (ns)."""

    watchdog_fed_ns: int | None = None  # last valid command while ENABLED, or the ENABLE
    fault_ns: int | None = None  # when the current fault latched
    fault_after_feed_ns: int | None = None  # fault_ns − watchdog_fed_ns
    events: deque[dict[str, object]] = field(default_factory=lambda: deque(maxlen=_EVENTS_KEPT))  # newest kept


class VirtualDrives:
    """Both drives on one python-can bus; call :meth:`serve` (blocking) or :meth:`step_frame`."""

    def __init__(
        self, bus: can.BusABC, cfg: Config, scenario: ScenarioName, protocol: ProtocolConfig,
        logic: DriveLogicConfig, time_mode: str = "lockstep", clock_ns: "callable[[], int]" = time.monotonic_ns,  # type: ignore[valid-type]
        lockstep_watchdog_ns: int = 2_000_000_000, faults: "FaultScript | None" = None,
    ) -> None:
        if time_mode == "lockstep" and logic.watchdog_timeout_ns < lockstep_watchdog_ns:
            logic = logic.model_copy(update={"watchdog_timeout_ns": lockstep_watchdog_ns})
        self._bus: can.BusABC | None = bus
        self.logic = logic
        self._cfg = cfg
        self._protocol = protocol
        self._time_mode = time_mode
        self._clock = clock_ns
        traj = make_trajectory(scenario, cfg.scenario)
        self.period_ns = cfg.controller.period_ns
        self.plant = RobotPlant(cfg, cfg.disturbance_for(scenario), traj.initial_pose, self.period_ns * 1e-9)
        # the plant's first step may JIT-compile (hundreds of ms): a drive is ready before it talks
        copy.deepcopy(self.plant).step(0.0, 0.0)
        # a fresh random session at every power-up (docs/protocol.md, "Freshness"): nothing recorded
        # before this start matches, except by a 1-in-65536 chance
        self.nodes = tuple(
            DriveNode(node, protocol, logic, boot_session=secrets.randbits(16)) for node in protocol.node_ids
        )
        self.stats = DriveSimStats()
        self._first_sync = True
        # real time: sampled where the SYNCs were, which the SyncClock places on the plant's grid
        self._off_grid = OffGridPlant(self.plant, self.period_ns, cfg.physics.substeps, self._voltages)
        self._sync_clock = SyncClock(self.period_ns, self._physics_step,  # real time only
                                     save=self._off_grid.save, restore=self._off_grid.restore, counter_modulus=SYNC_MODULUS)
        self._stop = threading.Event()
        self._last_fault = [FaultFlags.NONE, FaultFlags.NONE]
        self._last_state = [n.state for n in self.nodes]
        self.records = (NodeRecord(), NodeRecord())
        # drive-level faults of the fault script; their times count from the first frame
        self._faults = faults
        self._start_ns: int | None = None
        self._glitches = [list(faults.encoder_glitches_for(n.node_id)) if faults else [] for n in self.nodes]
        self._glitch_offset = [0, 0]
        self._all, self._none = (True,) * len(self.nodes), (False,) * len(self.nodes)
        self._only = {n.node_id: tuple(j == i for j in range(len(self.nodes))) for i, n in enumerate(self.nodes)}
        # frames for a raw-capable bus (sprayhub) wait here and leave in one send_raw
        self._outbox: list[tuple[int, bytes]] = []
        self._raw = supports_raw(bus)
        # the cycle's frames (commands, SYNC, feedback) without CanFrame objects; anything else: protocol.py
        self._codec = RawDriveCodec(protocol)
        # real time: where the latest SYNC's lateness went (busy, collecting, not running)
        self._stall = StallWatch() if time_mode != "lockstep" else None

    # ----------------------------------------------------------------- time

    def _voltages(self) -> tuple[float, float]:
        return self.nodes[0].output_voltage_v, self.nodes[1].output_voltage_v

    def _physics_step(self) -> None:
        self._off_grid.step()
        self.stats.physics_steps += 1

    # ------------------------------------------------------------------- io

    def _silent(self, i: int, now_ns: int) -> bool:
        if self._faults is None or self._start_ns is None:
            return False
        return self._faults.is_drive_silent(self.nodes[i].node_id, now_ns - self._start_ns)

    def _apply_glitches(self, now_ns: int) -> None:
        if self._start_ns is None:
            return
        for i, pending in enumerate(self._glitches):
            while pending and pending[0].at_ns <= now_ns - self._start_ns:
                self._glitch_offset[i] += pending.pop(0).jump_counts

    def _send(self, frame: CanFrame) -> None:
        if self._bus is None:
            self.stats.tx_offline += 1
            return
        if self._raw:  # our codec made it: a standard data frame, as send_raw takes them
            self._outbox.append((frame.arbitration_id, frame.data))
            return
        try:
            self._bus.send(frame_to_message(frame))
        except (can.CanError, OSError) as exc:
            raise BusError(f"virtual drives: send failed: {exc}") from exc
        self.stats.frames_tx += 1

    def _send_payload(self, ident: int, data: bytes, now_ns: int) -> None:
        """An 11-bit data frame our codec made, as :meth:`_send` sends a frame."""
        if self._raw and self._bus is not None:
            self._outbox.append((ident, data))
            return
        self._send(CanFrame(ident, data, timestamp_ns=now_ns))

    def _flush(self) -> None:
        """Everything :meth:`_send` queued for the raw path, in order, in one write."""
        out = self._outbox
        if not out:
            return
        self._outbox = []
        if self._bus is None:  # detached meanwhile
            self.stats.tx_offline += len(out)
            return
        try:
            self._bus.send_raw(out)  # type: ignore[attr-defined]
        except (can.CanError, OSError) as exc:
            raise BusError(f"virtual drives: send failed: {exc}") from exc
        self.stats.frames_tx += len(out)

    def _note(self, i: int, msg: object, now_ns: int) -> None:
        """Book the node's watchdog feeds and state transitions after an input."""
        node, rec = self.nodes[i], self.records[i]
        state = node.state
        if state is DriveState.ENABLED and (
            isinstance(msg, VoltageCommand) or (isinstance(msg, NmtCommand) and self._last_state[i] is not state)
        ):
            rec.watchdog_fed_ns = now_ns
        if state is not self._last_state[i] or node.faults != self._last_fault[i]:
            if state is DriveState.FAULT and self._last_state[i] is not DriveState.FAULT:
                rec.fault_ns = now_ns
                fed = rec.watchdog_fed_ns
                rec.fault_after_feed_ns = None if fed is None else now_ns - fed
            rec.events.append({"t_ns": now_ns, "state": state.name, "faults": _flag_names(node.faults)})
            self._last_state[i] = state
        if node.faults != self._last_fault[i]:
            self._last_fault[i] = node.faults
            self.stats.faults.append(f"node {node.node_id}: {node.state.name} {node.faults!r}")

    def _on_sync(self, msg: Sync, now_ns: int, stamp_ns: int = 0) -> None:
        """``stamp_ns``: the bus's CLOCK_REALTIME stamp of the SYNC (0: none), mapped by
        :func:`~spray_hil.virtual_bus.serving.bus_time_ns`."""
        self.stats.syncs += 1
        if self._time_mode == "lockstep":
            if not self._first_sync:
                self._physics_step()
        else:
            # the encoders latch at the SYNC's time on the wire: taken at our handling time, a SYNC
            # we got to half a period late sampled the plant a period ahead of the controller's
            # clock (its speed estimate then spikes, and the next sample's dips)
            at_ns = bus_time_ns(stamp_ns, now_ns, self._clock)
            if now_ns - at_ns >= self.period_ns // 2:
                self.stats.late_syncs += 1
            if self._stall is not None:
                self._stall.on_sync(now_ns, at_ns)
            self._sync_clock.on_sync(at_ns, msg.counter)
        self._first_sync = False
        # off the plant's grid (a SYNC sent late; never in lockstep) the encoders latch there, and the
        # voltages before this SYNC's command hold that far into the next period
        counts = self._off_grid.sample(self._sync_clock.offset_ns)
        currents = self.plant.currents_a()
        self._apply_glitches(now_ns)
        if self._raw:  # the outbox is the batch; it leaves below, before anything else is done
            self._answer_sync(msg.counter, counts, currents, now_ns)
            self._flush()
            return
        with batched(self._bus):  # both feedbacks in one write where the bus allows it
            self._answer_sync(msg.counter, counts, currents, now_ns)

    def _answer_sync(self, counter: int, counts: tuple[int, int], currents: tuple[float, float], now_ns: int) -> None:
        for i, node in enumerate(self.nodes):
            node.on_sync(counter, now_ns)
            if self._faults is not None and self._silent(i, now_ns):
                continue
            if now_ns >= node.next_due_ns():  # a change is announced before the feedback that shows it
                self._heartbeat_if_due(i, now_ns)
            ident, data = self._codec.feedback(*node.feedback_fields(counter, counts[i] + self._glitch_offset[i],
                                                                     currents[i]))
            self._send_payload(ident, data, now_ns)

    def step_frame(self, frame: CanFrame, now_ns: int, stamp_ns: int = 0) -> None:
        """Feed one received frame to both drives (SYNC: physics, feedback); ``stamp_ns`` as for :meth:`_on_sync`."""
        self._step_frame(frame, now_ns, stamp_ns)
        self._flush()

    def serve_raw_batch(self, frames: list[RawFrame], now_ns: int) -> None:
        """Every frame of one wake-up of the raw-frame fast path, in order; what they cause leaves in one write.

        The same firmware steps as :meth:`step_frame` per frame; a frame CAN cannot carry is
        counted as undecodable, as the python-can path counts it. A valid command or SYNC is
        decoded straight from the record (:class:`~spray_hil.raw_codec.RawDriveCodec`, the same
        message as :func:`~spray_hil.protocol.decode`); every other frame takes the reference
        decoder, which also says why it refuses one.
        """
        fast = self._codec.decode
        for id_word, dlc, ts, data in frames:
            if id_word <= STD_ID_MAX and dlc <= 8:  # a standard data frame: no flag to interpret
                msg = fast(id_word, dlc, data)
                if msg is not None:
                    self._step_decoded(None, msg, now_ns, ts)
                    continue
                frame = CanFrame(id_word, data[:dlc], timestamp_ns=now_ns)
            else:
                try:
                    frame = frame_of(id_word, dlc, now_ns, data)
                except FrameError:
                    self.stats.rejected["undecodable"] = self.stats.rejected.get("undecodable", 0) + 1
                    continue
            self._step_frame(frame, now_ns, ts)
        self._flush()

    def _concerned(self, decoded: Message | FrameRejected) -> tuple[bool, ...]:
        """Per node, whether it must see this frame; for any other its on_frame would only tick."""
        kind = type(decoded)
        if kind is VoltageCommand:
            return self._only.get(decoded.node_id, self._none)  # type: ignore[union-attr]
        if kind is Sync or isinstance(decoded, FrameRejected):  # a rejection is counted by every node
            return self._all
        if kind is NmtCommand:
            return tuple(decoded.targets(n.node_id) for n in self.nodes)  # type: ignore[union-attr]
        return self._none  # feedback and heartbeats of drives: nothing for a drive to do

    def _step_frame(self, frame: CanFrame, now_ns: int, stamp_ns: int = 0) -> None:
        try:
            decoded: Message | FrameRejected = decode(frame, self._protocol)
        except FrameRejected as exc:
            decoded = exc
        self._step_decoded(frame, decoded, now_ns, stamp_ns)

    def _step_decoded(self, frame: CanFrame | None, decoded: Message | FrameRejected, now_ns: int,
                      stamp_ns: int = 0) -> None:
        """One received frame, decoded; ``frame`` may be None only where ``decoded`` is a message (not refused).

        ``stamp_ns``: the bus's stamp of the frame (0: none), a SYNC's sample time once mapped onto
        our clock (real time only); the firmware's timers run on ``now_ns``, the handling time.
        """
        if self._start_ns is None:
            self._start_ns = now_ns
        self.stats.frames_rx += 1
        sync: Sync | None = None
        concerned = self._concerned(decoded)
        for i, node in enumerate(self.nodes):
            if not concerned[i] and now_ns < node.next_due_ns():
                continue  # its watchdog and heartbeat are not due: the frame would change nothing
            if frame is None:
                msg = node.on_message(decoded, now_ns)  # type: ignore[arg-type]
            else:
                msg = node.on_frame(frame, now_ns, decoded)
            self._note(i, msg, now_ns)
            if isinstance(msg, Sync):
                sync = msg
            elif not self._silent(i, now_ns):
                self._heartbeat_if_due(i, now_ns)  # e.g. the new session after an NMT frame, at once
        if sync is not None:
            self._on_sync(sync, now_ns, stamp_ns)

    def _heartbeat_if_due(self, i: int, now_ns: int) -> None:
        node = self.nodes[i]
        if node.heartbeat_due(now_ns):
            self._send(encode_heartbeat(node.heartbeat(now_ns), self._protocol, now_ns))

    def housekeeping(self, now_ns: int) -> None:
        """Watchdogs, heartbeats, real-time physics."""
        for i, node in enumerate(self.nodes):
            node.tick(now_ns)
            self._note(i, None, now_ns)
            if not self._silent(i, now_ns):
                self._heartbeat_if_due(i, now_ns)
        if self._time_mode == "realtime":
            self._sync_clock.free_run(now_ns)
        self._flush()

    def next_due_ns(self) -> int:
        """The first time :meth:`housekeeping` can do anything (a watchdog, a heartbeat, free-run physics)."""
        due = min(node.next_due_ns() for node in self.nodes)
        if self._time_mode == "realtime":
            free = self._sync_clock.next_due_ns()
            if free is not None and free < due:
                due = free
        return due

    def housekeeping_if_due(self, now_ns: int) -> None:
        """:meth:`housekeeping` where it can act: the serving loops call it after every wake-up."""
        if now_ns >= self.next_due_ns():
            self.housekeeping(now_ns)
        if self._time_mode == "realtime":
            self.plant.prefetch()  # between SYNCs, not on the path of an answer

    def stop(self) -> None:
        self._stop.set()

    def serve(self, duration_s: float | None = None) -> None:
        """Receive and answer until :meth:`stop`, the duration ends, or the bus dies."""
        end = None if duration_s is None else self._clock() + int(duration_s * 1e9)
        self._serve_until(end)

    def _serve_until(self, end: int | None) -> None:
        if self._bus is None:
            raise BusError("virtual drives: no bus attached")
        self._raw = supports_raw(self._bus)
        serve_bus(self._bus, who="virtual drives", stop=self._stop, clock=self._clock, end_ns=end,
                  on_message=self._on_message, housekeeping=self.housekeeping_if_due, on_raw=self.serve_raw_batch)

    def _on_message(self, msg: can.Message, now_ns: int) -> bool:
        try:
            frame = message_to_frame(msg, now_ns)
        except FrameError:
            self.stats.rejected["undecodable"] = self.stats.rejected.get("undecodable", 0) + 1
            return False
        self.step_frame(frame, now_ns, round(msg.timestamp * 1e9))
        return True

    def serve_reconnecting(
        self, open_bus: Callable[[], can.BusABC], duration_s: float | None = None,
    ) -> None:
        """Like :meth:`serve`, but a lost bus is re-opened (every 0.1 s) instead of ending the run.

        While detached the firmware keeps ticking (its watchdog trips on the
        missing commands) and real-time physics keeps free-running; heartbeats
        and feedback due meanwhile are counted in ``tx_offline``, not queued.
        """
        end = None if duration_s is None else self._clock() + int(duration_s * 1e9)
        while not self._stop.is_set():
            if self._bus is None:
                try:
                    self._bus = open_bus()
                except BusError:
                    self._idle_until(self._clock() + int(_RECONNECT_INTERVAL_S * 1e9), end)
                    continue
                self.stats.reconnects += 1
            try:
                self._serve_until(end)
                return
            except BusError:
                self.detach()
                self.stats.disconnects += 1

    def _idle_until(self, until_ns: int, end: int | None) -> None:
        while not self._stop.is_set():
            now = self._clock()
            if now >= until_ns or (end is not None and now >= end):
                return
            self.housekeeping(now)
            self._stop.wait(_RECV_SLICE_S)

    def detach(self) -> None:
        """Drop the bus (shut down, errors ignored: it is already broken)."""
        bus, self._bus = self._bus, None
        self.stats.tx_offline += len(self._outbox)
        self._outbox = []
        if bus is not None:
            with contextlib.suppress(can.CanError, OSError):  # a broken link fails to close too: nothing to keep
                bus.shutdown()

    def close(self) -> None:
        """Stop and shut the bus down; safe to call twice."""
        self.stop()
        self.detach()
        if self._stall is not None:
            self._stall.close()

    def __enter__(self) -> "VirtualDrives":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def summary(self) -> dict[str, object]:
        nodes = []
        for node, rec in zip(self.nodes, self.records):
            nodes.append({
                "node": node.node_id,
                "state": node.state.name,
                "faults": _flag_names(node.faults),
                "output_voltage_v": node.output_voltage_v,
                "session": node.session,
                "accepted_commands": node.accepted_commands,
                "ignored_frames": node.ignored_frames,
                "rejected": {str(k): v for k, v in sorted(node.rejected.items())},
                "watchdog_fed_ns": rec.watchdog_fed_ns,
                "fault_ns": rec.fault_ns,
                "fault_after_feed_ns": rec.fault_after_feed_ns,
                "events": list(rec.events),
                "silent_ns": [
                    [self._start_ns + e.start_ns, self._start_ns + e.stop_ns]
                    for e in (self._faults.drive_silent_for(node.node_id) if self._faults else ())
                ] if self._start_ns is not None else [],
            })
        return {
            "frames_rx": self.stats.frames_rx,
            "frames_tx": self.stats.frames_tx,
            "syncs": self.stats.syncs,
            "physics_steps": self.stats.physics_steps,
            "late_syncs": self.stats.late_syncs,
            "free_run_undone": self._sync_clock.undone,
            "stall": self._stall.summary(self.period_ns) if self._stall is not None else None,
            "undecodable": self.stats.rejected.get("undecodable", 0),
            "states": [n.state.name for n in self.nodes],
            "faults": self.stats.faults,
            "output_voltage_v": list(self._voltages()),
            "start_ns": self._start_ns,
            "watchdog_timeout_ns": self.logic.watchdog_timeout_ns,
            "link": {"disconnects": self.stats.disconnects, "reconnects": self.stats.reconnects,
                     "tx_offline": self.stats.tx_offline},
            "nodes": nodes,
        }


def _flag_names(flags: FaultFlags) -> str:
    return "|".join(f.name for f in FaultFlags if f and f in flags and f.name) or "NONE"
