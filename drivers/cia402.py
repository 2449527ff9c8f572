"""Two CiA 402 servo drives through the ``canopen`` library: the ``cia402`` drive family.

Bring-up (constructor, docs/cia402.md "Bring-up"): NMT enter PRE-OPERATIONAL, one heartbeat from
each node, then by SDO: supported drive modes 0x6502 (a node without the configured mode is refused
here, before anything can move), communication cycle period 0x1006, heartbeat producer 0x1017 and
consumer 0x1016 (the drives watch this controller's heartbeat), abort connection option 0x6007,
rated current 0x6075 and max torque 0x6072, rated torque 0x6076 and rated current read back, PDO
mapping (RPDO1 controlword + target torque, TPDO1 statusword + position + torque actual, TPDO2
velocity + current actual + mode display, all SYNC-synchronous), mode of operation 0x6060 checked
in 0x6061, NMT start. :meth:`enable` walks the 402 state machine to OPERATION ENABLED with
canopen's :class:`~canopen.profiles.p402.BaseNode402`; :meth:`disable` is the safe state: quick
stop, then disable voltage.

Cyclic (:meth:`cycle`): RPDO1 to both nodes, SYNC, then both nodes' TPDO1 and TPDO2. This family
needs ``drive.command: current``: the controller's output (:class:`~spray_hil.drivers.base.WheelCommand`,
in the drive's units) is the motor current target in A, sent as target torque 0x6071 = Kt·i* in
per mille of the rated torque the drive reported (:func:`spray_hil.cia402.target_torque_per_mille`,
the encoding the offline simulator applies too).

EMCY frames and the error register 0x1001 surface as FAULT with ``fault_flags`` = our fault class in
bits 0–7 and the EMCY error code in bits 8–23 (:func:`spray_hil.cia402.fault_word`); a drive whose
heartbeat stops is reported silent through :meth:`health`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from types import MappingProxyType
from typing import Any

import can
from canopen.emcy import EmcyError
from canopen.profiles.p402 import BaseNode402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from spray_hil.cia402 import (
    ABORT_CONNECTION_OPTION, COMM_CYCLE_PERIOD, CONSUMER_HEARTBEAT, CONTROLWORD, CURRENT_ACTUAL, CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION, CW_FAULT_RESET, CW_QUICK_STOP, CW_SHUTDOWN, CW_SWITCH_ON, ERROR_REGISTER, MAX_TORQUE,
    MODE_NAMES, MODES_OF_OPERATION, MODES_OF_OPERATION_DISPLAY, MOTOR_RATED_CURRENT, MOTOR_RATED_TORQUE,
    POSITION_ACTUAL, PRODUCER_HEARTBEAT, STATUSWORD, SUPPORTED_DRIVE_MODES, TARGET_TORQUE, TORQUE_ACTUAL,
    VELOCITY_ACTUAL, Cia402Config, State402, fault_flags_of_emcy, fault_word, max_torque_per_mille, mode_supported,
    state_of_statusword, target_torque_per_mille,
)
from spray_hil.config import Config, DriveConfig, MotorConfig
from spray_hil.drivers.base import DriveAction, DriveHealth, DrivePair, NodeHealth, RawWheelFeedback, WheelCommand
from spray_hil.drivers.cia402_net import Cia402Network, FrameTap, load_object_dictionary
from spray_hil.drivers.transport import TransportConfig, arrival_ns, link_dead_reason, open_bus
from spray_hil.errors import BusError, ConfigError, DriveFaultError, TimeoutError_
from spray_hil.protocol import DriveState, FaultFlags, Heartbeat, ProtocolConfig

# BaseNode402 warns that 0x6060/0x6061 are not in a PDO: the mode is set once by SDO, on purpose
logging.getLogger("canopen.profiles.p402").setLevel(logging.ERROR)

_PUMP_SLICE_S = 0.005
_NMT_RESET_COMMUNICATION, _NMT_START = 0x82, 0x01
_STATE_POLL_S = 0.005


class Cia402DrivePair(DrivePair):
    """Left and right CiA 402 node on one python-can bus (see the module docstring)."""

    def __init__(
        self, bus: can.BusABC, cia: Cia402Config, *, motor: MotorConfig, drive: DriveConfig, period_ns: int,
        on_frame: FrameTap | None = None, clock_ns: Callable[[], int] = time.monotonic_ns, owns_bus: bool = True,
    ) -> None:
        super().__init__(32)
        self._bus, self._cia, self._motor, self._drive = bus, cia, motor, drive
        self._clock, self._owns_bus, self._period_ns = clock_ns, owns_bus, period_ns
        self._hb_timeout_ns = int(1.5 * cia.heartbeat_period_ms * 1_000_000)
        self.net = Cia402Network(bus, clock_ns=clock_ns, on_frame=on_frame)
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._link_error: str | None = None
        self._heartbeats: dict[int, tuple[str, int]] = {}
        self._emcy: dict[int, EmcyError] = {}
        self._received: set[tuple[int, int]] = set()
        self._sent = (-1, 0, False)  # (cycle, when, with a command) of the SYNC sent last
        # when the frame being fed arrived (its bus stamp on the driver's clock where that is the
        # machine's monotonic one), and when the newest TPDO did: the SYNC→feedback latency
        self._bus_stamps = clock_ns is time.monotonic_ns
        self._rx_ns = self._last_tpdo_ns = 0
        self._timeouts = self._cycles = 0
        self._cw = CW_DISABLE_VOLTAGE
        self.nodes = tuple(BaseNode402(n, load_object_dictionary(n, cia.eds)) for n in cia.node_ids)
        for node in self.nodes:
            self.net.add_node(node)
            self.net.subscribe(0x700 + node.id, self._on_heartbeat)
            node.emcy.add_callback(lambda err, nid=node.id: self._on_emcy(nid, err))
        self._pump = threading.Thread(target=self._pump_loop, name="cia402-pump", daemon=True)
        self._pump.start()
        self.rated_torque_n_m: tuple[float, float] = (0.0, 0.0)
        self.rated_current_a: tuple[float, float] = (0.0, 0.0)
        try:
            self._bring_up()
        except BaseException:
            self._shutdown()
            raise

    @classmethod
    def open(cls, *, transport: TransportConfig, protocol: ProtocolConfig, config: Config | None = None,
             on_frame: FrameTap | None = None, **_: Any) -> Cia402DrivePair:
        if config is None:
            raise ConfigError("hil.loop.driver: cia402 needs the run configuration (hil.cia402, motor, drive)")
        if config.drive.command != "current":  # the config refuses it too; a hand-built one might not
            raise ConfigError("hil.loop.driver: cia402 commands current targets: drive.command must be 'current'")
        bus = open_bus(transport)
        return cls(bus, config.hil.cia402, motor=config.motor, drive=config.drive, period_ns=config.controller.period_ns,
                   on_frame=on_frame)

    # ------------------------------------------------------------ bring-up
    def _sdo(self, node: BaseNode402, what: str, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except SdoAbortedError as exc:
            raise ConfigError(f"{self._name(node)}: {what}: the drive refused it (SDO abort 0x{exc.code:08X}: {exc})") from exc
        except SdoCommunicationError as exc:
            raise TimeoutError_(f"{self._name(node)}: {what}: no SDO answer ({exc})") from exc

    def _name(self, node: BaseNode402) -> str:
        side = "left" if node is self.nodes[0] else "right"
        return f"{side} drive (node {node.id})"

    def _bring_up(self) -> None:
        cia = self._cia
        for node in self.nodes:
            node.sdo.RESPONSE_TIMEOUT = cia.sdo_timeout_s
            # reset communication: the node boots its communication objects to their defaults and
            # announces itself (boot-up), in PRE-OPERATIONAL
            with self._cond:
                self._heartbeats.pop(node.id, None)
            node.nmt.send_command(_NMT_RESET_COMMUNICATION)
        deadline = self._clock() + int(max(3 * cia.heartbeat_period_ms * 1e6, 2e9))
        while any(n.id not in self._heartbeats for n in self.nodes):
            if self._clock() > deadline:
                silent = [self._name(n) for n in self.nodes if n.id not in self._heartbeats]
                raise TimeoutError_(f"no heartbeat or boot-up from {', '.join(silent)}: is it powered and on this bus?")
            time.sleep(_STATE_POLL_S)
        ratings = []
        for node in self.nodes:
            sdo = node.sdo
            modes = self._sdo(node, "reading supported drive modes 0x6502", lambda: sdo[SUPPORTED_DRIVE_MODES].raw)
            if not mode_supported(modes, cia.mode_code):
                raise ConfigError(
                    f"{self._name(node)} does not support {MODE_NAMES[cia.mode_code]} (mode {cia.mode_code}): "
                    f"supported drive modes 0x6502 = 0x{modes:08X}; nothing was enabled")
            writes = (
                (COMM_CYCLE_PERIOD, 0, self._period_ns // 1000, "communication cycle period 0x1006"),
                (PRODUCER_HEARTBEAT, 0, cia.heartbeat_period_ms, "heartbeat producer 0x1017"),
                (CONSUMER_HEARTBEAT, 1, cia.master_node_id << 16 | cia.consumer_timeout_ms, "heartbeat consumer 0x1016"),
                (ABORT_CONNECTION_OPTION, 0, cia.abort_connection_option, "abort connection option 0x6007"),
                (MOTOR_RATED_CURRENT, 0, round(cia.rated_current_a * 1000), "motor rated current 0x6075"),
                (MAX_TORQUE, 0, self._max_torque_per_mille(), "max torque 0x6072"),
                (MODES_OF_OPERATION, 0, cia.mode_code, "mode of operation 0x6060"),
            )
            for index, sub, value, what in writes:
                def write(index: int = index, sub: int = sub, value: int = value) -> None:
                    (sdo[index][sub] if sub else sdo[index]).raw = value
                self._sdo(node, f"writing {what} = {value}", write)
            shown = self._sdo(node, "reading mode display 0x6061", lambda: sdo[MODES_OF_OPERATION_DISPLAY].raw)
            if shown != cia.mode_code:
                raise ConfigError(f"{self._name(node)} shows mode {shown} in 0x6061 after 0x6060 = {cia.mode_code}")
            torque_mnm = self._sdo(node, "reading motor rated torque 0x6076", lambda: sdo[MOTOR_RATED_TORQUE].raw)
            current_ma = self._sdo(node, "reading motor rated current 0x6075", lambda: sdo[MOTOR_RATED_CURRENT].raw)
            if torque_mnm <= 0 or current_ma <= 0:
                raise ConfigError(f"{self._name(node)}: rated torque {torque_mnm} mN·m / current {current_ma} mA must be > 0")
            ratings.append((torque_mnm / 1000.0, current_ma / 1000.0))
            self._map_pdos(node)
        self.rated_torque_n_m = (ratings[0][0], ratings[1][0])
        self.rated_current_a = (ratings[0][1], ratings[1][1])
        for node in self.nodes:
            node.setup_402_state_machine(read_pdos=False)
            node.nmt.send_command(_NMT_START)
        self.net.send_periodic(0x700 + cia.master_node_id, bytes([0x05]), cia.master_heartbeat_ms / 1000.0)

    def _max_torque_per_mille(self) -> int:
        return max_torque_per_mille(self._cia, self._drive.current_limit_a)

    def _map_pdos(self, node: BaseNode402) -> None:
        def configure() -> None:
            node.pdo.read()
            layout = {
                node.rpdo[1]: (CONTROLWORD, TARGET_TORQUE),
                node.tpdo[1]: (STATUSWORD, POSITION_ACTUAL, TORQUE_ACTUAL),
                node.tpdo[2]: (VELOCITY_ACTUAL, CURRENT_ACTUAL, MODES_OF_OPERATION_DISPLAY),
            }
            for pdo, indices in layout.items():
                pdo.clear()
                for index in indices:
                    pdo.add_variable(index)
                pdo.trans_type = 1  # synchronous: every SYNC
                pdo.enabled = True
                pdo.save()
            for number in (1, 2):
                node.tpdo[number].add_callback(lambda pdo, nid=node.id, k=number: self._on_tpdo(nid, k))
        self._sdo(node, "PDO mapping 0x1400/0x1600, 0x1800/0x1A00", configure)

    # ------------------------------------------------------------ callbacks
    def _pump_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(timeout=_PUMP_SLICE_S)
                now = self._clock()
                if msg is not None:
                    self._rx_ns = arrival_ns(round(msg.timestamp * 1e9)) if self._bus_stamps else now
                    self.net.feed(msg, now)
                else:
                    dead = link_dead_reason(self._bus)
                    if dead is not None:
                        raise BusError(dead)
                self.net.poll(now)
            except (can.CanError, OSError, BusError) as exc:
                with self._cond:
                    self._link_error = str(exc)
                    self._cond.notify_all()
                return

    def _on_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) >= 1:
            with self._cond:
                self._heartbeats[can_id - 0x700] = ({0: "BOOTUP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}
                                                    .get(data[0] & 0x7F, "UNKNOWN"), self._clock())

    def _on_emcy(self, node_id: int, err: EmcyError) -> None:
        with self._cond:
            if err.code:
                self._emcy[node_id] = err
            self._cond.notify_all()

    def _on_tpdo(self, node_id: int, number: int) -> None:
        with self._cond:
            self._received.add((node_id, number))
            self._last_tpdo_ns = self._rx_ns
            self._cond.notify_all()

    # ------------------------------------------------------------- control
    def _statusword(self, node: BaseNode402) -> int:
        return int(self._sdo(node, "reading statusword 0x6041", lambda: node.sdo[STATUSWORD].raw))

    def _write_cw(self, node: BaseNode402, cw: int) -> None:
        self._sdo(node, f"writing controlword 0x{cw:04X}", lambda: setattr(node.sdo[CONTROLWORD], "raw", cw))

    def _await_state(self, node: BaseNode402, wanted: tuple[State402, ...], what: str) -> State402:
        deadline = self._clock() + int(self._cia.state_timeout_s * 1e9)
        while True:
            state = state_of_statusword(self._statusword(node))
            if state in wanted:
                return state
            if self._clock() > deadline:
                label = "unknown" if state is None else state.label
                raise TimeoutError_(f"{self._name(node)} stayed in {label} after {what}")
            time.sleep(_STATE_POLL_S)

    def _control(self, action: DriveAction) -> None:
        self._raise_if_link_down()
        s = State402
        if action is DriveAction.ESTOP:
            self._cw = CW_QUICK_STOP
            self._send_rpdos(None)
            self.net.sync.transmit()  # a synchronous RPDO takes effect at the next SYNC
            return
        for node in self.nodes:
            if action is DriveAction.ENABLE:
                # BaseNode402's transition table, one step at a time, confirmed by the statusword
                for cw, target in ((CW_SHUTDOWN, s.READY_TO_SWITCH_ON), (CW_SWITCH_ON, s.SWITCHED_ON),
                                   (CW_ENABLE_OPERATION, s.OPERATION_ENABLED)):
                    state = state_of_statusword(self._statusword(node))
                    if state is s.FAULT:
                        raise DriveFaultError(f"{self._name(node)} is in FAULT ({self._fault_text(node.id)}); clear_fault() first")
                    self._write_cw(node, cw)
                    self._await_state(node, (target,), f"controlword 0x{cw:04X}")
                self._cw = CW_ENABLE_OPERATION
            elif action is DriveAction.DISABLE:
                self._cw = CW_DISABLE_VOLTAGE
                state = state_of_statusword(self._statusword(node))
                if state is s.OPERATION_ENABLED:
                    self._write_cw(node, CW_QUICK_STOP)
                    try:  # a drive brakes to rest, then falls to SWITCH ON DISABLED (quick stop option 2)
                        self._await_state(node, (s.SWITCH_ON_DISABLED, s.FAULT), "quick stop")
                    except TimeoutError_:
                        pass  # a lockstep plant moves only on SYNC: disable voltage below anyway
                self._write_cw(node, CW_DISABLE_VOLTAGE)
            elif action is DriveAction.CLEAR_FAULT:
                self._write_cw(node, CW_DISABLE_VOLTAGE)
                self._write_cw(node, CW_FAULT_RESET)
                self._await_state(node, (s.SWITCH_ON_DISABLED,), "fault reset")
                with self._cond:
                    self._emcy.pop(node.id, None)

    def _send_rpdos(self, torques: tuple[int, int] | None) -> None:
        for i, node in enumerate(self.nodes):
            pdo = node.rpdo[1]
            pdo["Controlword"].raw = self._cw
            pdo["Target torque"].raw = 0 if torques is None else torques[i]
            pdo.transmit()

    def _torque_for(self, i: int, current_a: float) -> int:
        """Target torque 0x6071 for a motor current target: Kt·i* in per mille of the rated torque read back."""
        return target_torque_per_mille(current_a, self.rated_torque_n_m[i], self._motor.torque_constant_n_m_per_a,
                                       self._max_torque_per_mille())

    def _now_ns(self) -> int:
        return self._clock()

    def _send_cycle(self, command: WheelCommand | None, cycle_index: int) -> None:
        self._raise_if_link_down()
        if command is not None:
            # a WheelCommand is in the drive's units: for this family (drive.command: current) amps
            torques = (self._torque_for(0, command.left_v), self._torque_for(1, command.right_v)) if command.enable else (0, 0)
            self._send_rpdos(torques)
        with self._cond:
            self._received.clear()
        self._sent = (cycle_index, self._clock(), command is not None)
        self.net.sync.transmit()

    def _collect(self, cycle_index: int, timeout_ns: int) -> RawWheelFeedback:
        self._raise_if_link_down()
        deadline = self._clock() + timeout_ns
        sent_index, sync_ns, commanded = self._sent
        if sent_index != cycle_index:
            raise ValueError(f"collect({cycle_index}): the SYNC sent last was cycle {sent_index}'s")
        wanted = {(n.id, k) for n in self.nodes for k in (1, 2)}
        with self._cond:
            while not wanted <= self._received and self._link_error is None:
                left = (deadline - self._clock()) / 1e9
                if left <= 0:
                    break
                self._cond.wait(left)
            missing = wanted - self._received
            received_ns = self._last_tpdo_ns if not missing else self._clock()
        self._raise_if_link_down()
        if missing:
            self._timeouts += 1
            names = sorted({f"node {nid} TPDO{k}" for nid, k in missing})
            raise TimeoutError_(f"cycle {cycle_index}: no {', '.join(names)} within {timeout_ns / 1e6:.3f} ms of SYNC")
        self._cycles += 1
        states, flags, counts, currents = [], [], [], []
        for i, node in enumerate(self.nodes):
            values = node.tpdo_values
            state = state_of_statusword(int(values.get(STATUSWORD, 0)))
            faulted = state in (State402.FAULT, State402.FAULT_REACTION_ACTIVE)
            states.append(DriveState.FAULT if faulted else DriveState.ENABLED if state is State402.OPERATION_ENABLED
                          else DriveState.DISABLED)
            flags.append(self._fault_code(node.id) if faulted else 0)
            counts.append(int(values.get(POSITION_ACTUAL, 0)) & 0xFFFFFFFF)
            currents.append(int(values.get(CURRENT_ACTUAL, 0)) / 1000.0 * self.rated_current_a[i])
        return RawWheelFeedback(
            cycle=cycle_index, raw_counts=(counts[0], counts[1]), current_a=(currents[0], currents[1]),
            drive_state=(states[0], states[1]), fault_flags=(flags[0], flags[1]),
            cmd_fresh=(commanded, commanded), sync_sent_ns=sync_ns, received_ns=received_ns,
        )

    def _fault_code(self, node_id: int) -> int:
        with self._cond:
            err = self._emcy.get(node_id)
        if err is not None:
            return fault_word(err.code)
        return int(FaultFlags.INTERNAL)  # a FAULT without an EMCY (yet): the error register says more

    def _fault_text(self, node_id: int) -> str:
        with self._cond:
            err = self._emcy.get(node_id)
        return "no EMCY received" if err is None else f"EMCY 0x{err.code:04X}, error register 0x{err.register:02X}"

    def error_register(self, index: int) -> int:
        """0x1001 of the left (0) or right (1) node, read by SDO."""
        node = self.nodes[index]
        return int(self._sdo(node, "reading error register 0x1001", lambda: node.sdo[ERROR_REGISTER].raw))

    def _health(self) -> DriveHealth:
        now = self._clock()
        nodes = []
        with self._cond:
            for node in self.nodes:
                hb = self._heartbeats.get(node.id)
                err = self._emcy.get(node.id)
                age = None if hb is None else now - hb[1]
                state = state_of_statusword(int(node.tpdo_values.get(STATUSWORD, 0)))
                drive_state = (DriveState.FAULT if err is not None or state is State402.FAULT else
                               DriveState.ENABLED if state is State402.OPERATION_ENABLED else DriveState.DISABLED)
                beat = None if hb is None else Heartbeat(
                    node.id, drive_state, FaultFlags.NONE if err is None else fault_flags_of_emcy(err.code))
                nodes.append(NodeHealth(node.id, beat, age, age is not None and age <= self._hb_timeout_ns, None))
            return DriveHealth(
                link_up=self._link_error is None and not self.closed, nodes=(nodes[0], nodes[1]),
                rejected=MappingProxyType({}), timeouts=self._timeouts, cycles=self._cycles, link_error=self._link_error,
            )

    def emcy_codes(self) -> dict[int, int]:
        """The latest EMCY error code per node id (a fault reset forgets it)."""
        with self._cond:
            return {nid: err.code for nid, err in self._emcy.items()}

    def _raise_if_link_down(self) -> None:
        if self._link_error is not None:
            raise BusError(f"CAN link on {self._bus.channel_info} is down: {self._link_error}")

    def _shutdown(self) -> None:
        self._stop.set()
        self.net.periodic.clear()
        if self._pump.is_alive() and self._pump is not threading.current_thread():
            self._pump.join(timeout=1.0)
        if self._owns_bus:
            try:
                self._bus.shutdown()
            except (can.CanError, OSError) as exc:
                raise BusError(f"shutting down {self._bus.channel_info}: {exc}") from exc
