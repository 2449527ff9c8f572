"""Pure firmware logic of one drive node (no I/O, no clock reads).

The virtual drive endpoint embeds one :class:`DriveNode` per simulated drive
and feeds it every received frame plus the time; the node answers with the
voltage to apply, feedback to send on SYNC and periodic heartbeats.

State machine::

    DISABLED --ENABLE--> ENABLED --DISABLE--> DISABLED
        any state --ESTOP / watchdog / bad-frame trip / raise_fault--> FAULT (latched, 0 V)
    FAULT --CLEAR_FAULT--> DISABLED   (then ENABLE and fresh commands are needed)

Safety rules implemented here:

* the output is 0 V unless ENABLED and a valid command was accepted since the
  last ENABLE; it is finite and clamped to ±supply;
* a command accepted before SYNC(k) becomes the output for [t_k, t_k+1); with no
  new command the last one is held until the watchdog trips;
* only valid commands for this node feed the watchdog: every other frame on the
  node's command or NMT id that fails decoding or the alive-counter check is a
  *bad command frame*; ``bad_frame_trip_count`` of them in a row latch
  ``BAD_FRAMES``; every rejection is counted by reason;
* the first command after ENABLE sets the alive-counter reference, each later
  one must step it forward by 1..``alive_window`` (mod 4096);
* freshness across sessions (docs/protocol.md, "Freshness"): the node holds a
  16-bit session, chosen by the caller at power-up (random on a real drive) and
  advanced by one with every addressed NMT frame it accepts. Commands and
  ENABLE/DISABLE/CLEAR_FAULT must carry the current session, anything else is
  rejected as ``STALE_SESSION`` and has no effect; ESTOP is accepted with any
  session. A stale-session frame is intact, so it does not count towards the
  bad-frame trip (a replay must not be able to fault a drive; a sender stuck on
  an old session is caught by the watchdog);
* a heartbeat is due at once whenever state, fault flags or session change, so
  the controller learns a new session (and why a drive faulted) before the
  drive's next feedback.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from types import MappingProxyType

from pydantic import BaseModel, ConfigDict, Field

from spray_hil.counters import alive_step, next_session
from spray_hil.frames import CanFrame
from spray_hil.protocol import (
    CURRENT_SCALE_A,
    SESSION_MODULUS,
    SYNC_MODULUS,
    DriveState,
    FaultFlags,
    Feedback,
    FrameRejected,
    Heartbeat,
    Message,
    NmtCommand,
    NmtCommandCode,
    ProtocolConfig,
    RejectReason,
    Sync,
    VoltageCommand,
    current_to_raw,
    decode,
)


class DriveLogicConfig(BaseModel):
    """Firmware parameters of one drive."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    watchdog_timeout_ns: int = Field(50_000_000, gt=0, description="max gap between valid commands while ENABLED")
    supply_voltage_v: float = Field(24.0, gt=0.0, le=60.0, description="output is clamped to ±this")
    bad_frame_trip_count: int = Field(5, ge=1, description="consecutive bad command frames that latch BAD_FRAMES")
    heartbeat_period_ns: int = Field(100_000_000, gt=0, description="period the endpoint sends heartbeats at")


#: what :meth:`DriveNode.next_due_ns` returns when something is due whatever the time
DUE_NOW = -(1 << 63)


def _check_ns(now_ns: int) -> int:
    if type(now_ns) is not int and (isinstance(now_ns, bool) or not isinstance(now_ns, int)):  # a plain int first: cheap
        raise TypeError(f"now_ns must be an int of nanoseconds, got {type(now_ns).__name__}")
    return now_ns


class DriveNode:
    """State of one drive's firmware; every method takes the current time in ns."""

    def __init__(
        self, node_id: int, protocol: ProtocolConfig, config: DriveLogicConfig | None = None, *, boot_session: int = 0,
    ) -> None:
        if node_id not in protocol.node_ids:
            raise ValueError(f"node id {node_id} is not one of the protocol's nodes {protocol.node_ids}")
        if isinstance(boot_session, bool) or not isinstance(boot_session, int) or not 0 <= boot_session < SESSION_MODULUS:
            raise ValueError(f"boot_session must be an int in 0..{SESSION_MODULUS - 1}, got {boot_session!r}")
        self._session = boot_session
        self._node_id = node_id
        self._protocol = protocol
        self._config = config or DriveLogicConfig()
        # read on every frame (the config is frozen): attribute lookups a node woken per frame need not repeat
        self._watchdog_timeout_ns = self._config.watchdog_timeout_ns
        self._heartbeat_period_ns = self._config.heartbeat_period_ns
        self._state = DriveState.DISABLED
        self._faults = FaultFlags.NONE
        self._last_alive: int | None = None
        self._pending: VoltageCommand | None = None
        self._new_since_sync = False
        self._cmd_fresh = False
        self._active_v = 0.0
        self._watchdog_ref_ns = 0
        self._rejected: Counter[RejectReason] = Counter()
        self._last_reject: RejectReason | None = None
        self._consecutive_bad = 0
        self._accepted = 0
        self._ignored = 0
        self._hb_counter = 0
        self._last_hb_ns: int | None = None
        self._announced: tuple[DriveState, FaultFlags, int] | None = None  # what the last heartbeat said
        # frames on these id numbers (whatever their flags) count as aimed at this node's control path
        self._control_ids = {protocol.command_id(node_id), protocol.nmt_id}

    # ------------------------------------------------------------ read-only
    @property
    def node_id(self) -> int:
        return self._node_id

    @property
    def state(self) -> DriveState:
        return self._state

    @property
    def faults(self) -> FaultFlags:
        return self._faults

    @property
    def session(self) -> int:
        """The session commands and addressed NMT frames must carry now."""
        return self._session

    @property
    def output_voltage_v(self) -> float:
        """Voltage the power stage applies right now (0 outside ENABLED)."""
        return self._active_v if self._state is DriveState.ENABLED else 0.0

    @property
    def rejected(self) -> Mapping[RejectReason, int]:
        return MappingProxyType(dict(self._rejected))

    @property
    def rejected_total(self) -> int:
        return sum(self._rejected.values())

    @property
    def consecutive_bad(self) -> int:
        return self._consecutive_bad

    @property
    def accepted_commands(self) -> int:
        return self._accepted

    @property
    def ignored_frames(self) -> int:
        """Valid frames for this node that had no effect (commands in FAULT, ENABLE in FAULT)."""
        return self._ignored

    # --------------------------------------------------------------- inputs
    def on_frame(self, frame: CanFrame, now_ns: int, decoded: Message | FrameRejected | None = None) -> Message | None:
        """Process one received frame; returns the message if it concerns this node.

        A returned :class:`Sync` tells the endpoint to call :meth:`on_sync` and
        send :meth:`feedback`. Other nodes' traffic returns None silently.
        ``decoded``: the frame already decoded (or its rejection) by an endpoint that serves
        several nodes from one bus, so that it is decoded once, not once per node.
        """
        if decoded is None:
            try:
                decoded = decode(frame, self._protocol)
            except FrameRejected as exc:
                decoded = exc
        if isinstance(decoded, FrameRejected):
            self.tick(now_ns)
            self._reject(decoded.reason, aimed_at_control=frame.arbitration_id in self._control_ids)
            return None
        return self.on_message(decoded, now_ns)

    def on_message(self, msg: Message, now_ns: int) -> Message | None:
        """:meth:`on_frame` for a frame that decoded to ``msg`` (an endpoint with its own raw-frame decoder)."""
        self.tick(now_ns)
        if isinstance(msg, VoltageCommand) and msg.node_id == self._node_id:
            return msg if self._on_command(msg, now_ns) else None
        if isinstance(msg, NmtCommand) and msg.targets(self._node_id):
            return msg if self._on_nmt(msg, now_ns) else None
        if isinstance(msg, Sync):
            return msg
        return None

    def on_sync(self, cycle: int, now_ns: int) -> float:
        """SYNC(cycle) received: latch the newest valid command as the output for the next period."""
        self.tick(now_ns)
        if self._state is DriveState.ENABLED and self._pending is not None:
            volts = self._pending.voltage_v if self._pending.enable else 0.0
            limit = self._config.supply_voltage_v
            self._active_v = min(max(volts, -limit), limit)
        else:
            self._active_v = 0.0
        self._cmd_fresh = self._new_since_sync and self._state is DriveState.ENABLED
        self._new_since_sync = False
        return self.output_voltage_v

    def tick(self, now_ns: int) -> None:
        """Advance the watchdog to ``now_ns`` (also done by every other time-taking method)."""
        _check_ns(now_ns)
        if (
            self._state is DriveState.ENABLED
            and now_ns - self._watchdog_ref_ns > self._watchdog_timeout_ns
        ):
            self._fault(FaultFlags.WATCHDOG)

    def raise_fault(self, flags: FaultFlags, now_ns: int) -> None:
        """Latch a fault detected by the power stage (overcurrent, supply, ...)."""
        self.tick(now_ns)
        if not flags:
            raise ValueError("raise_fault needs at least one fault flag")
        self._fault(FaultFlags(flags))

    # -------------------------------------------------------------- outputs
    def feedback(self, cycle: int, counts_raw: int, current_a: float) -> Feedback:
        """Feedback for SYNC(cycle): counts reduced to the encoder register width, current saturated."""
        node, echo, counts, raw_i, state, fresh, clipped = self.feedback_fields(cycle, counts_raw, current_a)
        return Feedback(node_id=node, cycle_echo=echo, counts_raw=counts, current_a=raw_i * CURRENT_SCALE_A,
                        state=state, cmd_fresh=fresh, current_clipped=clipped)

    def feedback_fields(self, cycle: int, counts_raw: int, current_a: float
                        ) -> tuple[int, int, int, int, DriveState, bool, bool]:
        """:meth:`feedback`'s fields, the current in raw units of 10 mA:
        ``(node, cycle_echo, counts_raw, current_raw, state, cmd_fresh, current_clipped)``.

        For an endpoint that encodes them without the :class:`Feedback` object
        (:meth:`spray_hil.raw_codec.RawDriveCodec.feedback`).
        """
        raw_i, clipped = current_to_raw(current_a)
        state = self._state
        return (self._node_id, cycle % SYNC_MODULUS, counts_raw % (1 << self._protocol.counts_width_bits), raw_i,
                state, self._cmd_fresh and state is DriveState.ENABLED, clipped)

    def heartbeat(self, now_ns: int) -> Heartbeat:
        """The next heartbeat (advances its sequence counter and the heartbeat timer)."""
        self.tick(now_ns)
        hb = Heartbeat(
            node_id=self._node_id,
            state=self._state,
            faults=self._faults,
            rejected_total=min(self.rejected_total, 0xFFFF),
            last_reject=self._last_reject,
            counter=self._hb_counter,
            session=self._session,
        )
        self._hb_counter = (self._hb_counter + 1) % 256
        self._last_hb_ns = now_ns
        self._announced = (self._state, self._faults, self._session)
        return hb

    def next_due_ns(self) -> int:
        """The earliest time at which :meth:`tick` or :meth:`heartbeat_due` can act without an input.

        Before it, ``tick`` changes nothing and no heartbeat is due, so an endpoint serving
        many frames per period can skip its timers until then; :data:`DUE_NOW` (below any
        time) while a change of state, fault flags or session has not been announced yet.
        Valid until the next input or heartbeat.
        """
        last = self._last_hb_ns
        if last is None or self._announced != (self._state, self._faults, self._session):
            return DUE_NOW
        due = last + self._heartbeat_period_ns
        if self._state is DriveState.ENABLED:  # tick trips once now − ref > timeout, i.e. at ref + timeout + 1
            trip = self._watchdog_ref_ns + self._watchdog_timeout_ns + 1
            if trip < due:
                due = trip
        return due

    def heartbeat_due(self, now_ns: int) -> bool:
        """Periodic, or at once after a change of state, fault flags or session."""
        _check_ns(now_ns)
        return (
            self._last_hb_ns is None
            or now_ns - self._last_hb_ns >= self._heartbeat_period_ns
            or self._announced != (self._state, self._faults, self._session)
        )

    # ------------------------------------------------------------ internals
    def _reject(self, reason: RejectReason, *, aimed_at_control: bool) -> None:
        self._rejected[reason] += 1
        self._last_reject = reason
        if not aimed_at_control:
            return
        self._consecutive_bad += 1
        if self._consecutive_bad >= self._config.bad_frame_trip_count and self._state is not DriveState.FAULT:
            self._fault(FaultFlags.BAD_FRAMES)

    def _on_command(self, cmd: VoltageCommand, now_ns: int) -> bool:
        if cmd.session != self._session:
            self._reject(RejectReason.STALE_SESSION, aimed_at_control=False)
            return False
        if self._state is DriveState.FAULT:
            self._ignored += 1
            return False
        reason = alive_step(self._last_alive, cmd.alive, self._protocol.alive_window)
        if reason is not None:
            self._reject(reason, aimed_at_control=True)
            return False
        self._last_alive = cmd.alive
        self._consecutive_bad = 0
        self._accepted += 1
        if self._state is DriveState.ENABLED:
            self._pending = cmd
            self._new_since_sync = True
            self._watchdog_ref_ns = now_ns
        return True

    def _on_nmt(self, msg: NmtCommand, now_ns: int) -> bool:
        """Act on an NMT frame for this node; False if it was refused (stale session)."""
        code = msg.command
        if code is NmtCommandCode.ESTOP:
            # any session: stopping must work for a controller that knows none
            self._fault(FaultFlags.ESTOP)
            return True
        if msg.session != self._session:
            self._reject(RejectReason.STALE_SESSION, aimed_at_control=False)
            return False
        # every accepted frame spends its session, so a copy of it (or of anything before it) is refused
        self._session = next_session(self._session)
        if code is NmtCommandCode.CLEAR_FAULT:
            if self._state is DriveState.FAULT:
                self._state = DriveState.DISABLED
                self._faults = FaultFlags.NONE
                self._consecutive_bad = 0
                self._forget_commands()
        elif code is NmtCommandCode.DISABLE:
            if self._state is DriveState.ENABLED:
                self._state = DriveState.DISABLED
                self._forget_commands()
        elif code is NmtCommandCode.ENABLE:
            if self._state is DriveState.FAULT:
                self._ignored += 1
            elif self._state is DriveState.DISABLED:
                self._state = DriveState.ENABLED
                self._forget_commands()
                self._watchdog_ref_ns = now_ns
        return True

    def _forget_commands(self) -> None:
        # fresh commands (and a fresh alive reference) are required after every transition
        self._pending = None
        self._last_alive = None
        self._new_since_sync = False
        self._cmd_fresh = False
        self._active_v = 0.0

    def _fault(self, flags: FaultFlags) -> None:
        if not flags:
            raise ValueError("a fault latches with at least one flag (it says why)")
        self._state = DriveState.FAULT
        self._faults |= flags
        self._forget_commands()
