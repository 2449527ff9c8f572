"""The virtual CiA 402 drive pair: two canopen LocalNodes in front of the one RobotPlant.

Each node is a servo drive as a CANopen master sees it (docs/cia402.md): its object dictionary
from the shipped EDS (configs/cia402/spray_cia402.eds), an SDO server, NMT slave with boot-up and
heartbeat producer (0x1017), the 402 state machine (:class:`spray_hil.cia402.Cia402StateMachine`)
driven by the controlword 0x6040 by SDO or RPDO, modes of operation 0x6060 checked against the
advertised 0x6502 and shown in 0x6061, SYNC-synchronous PDOs as the (re)mapped 0x1600/0x1A00
entries say, EMCY on every fault with the error register 0x1001 and error code 0x603F, and a
heartbeat consumer (0x1016) of the controller whose timeout triggers the abort connection option
0x6007.

In cyclic synchronous torque mode (CST) the drive's output stage
(:func:`spray_hil.cia402.cst_output_v`: target torque → current target, limits, quick-stop braking,
the current loop of bandwidth ``hil.cia402.current_loop_bandwidth_hz``) turns the target torque
0x6071 latched at SYNC k into the mean terminal voltage the plant integrates over [t_k, t_k+1); the
offline simulator calls the same function, so a lockstep run equals it bit for bit. Time modes as :mod:`spray_hil.virtual_bus.drive_sim`: lockstep advances the plant
one period per SYNC, real time follows the wall clock (free-running 1.5 periods after the last SYNC).
Watchdogs and heartbeats always use the wall clock.
"""

from __future__ import annotations

import contextlib
import copy
import math
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
from canopen import LocalNode
from canopen.sdo import SdoAbortedError

from spray_hil.cia402 import (
    ABORT_CONNECTION_OPTION, CONSUMER_HEARTBEAT, CONTROLWORD, CURRENT_ACTUAL, EMCY_HEARTBEAT_LOST, ERROR_CODE,
    ERROR_REGISTER, MAX_TORQUE, MODE_CST, MODES_OF_OPERATION, MODES_OF_OPERATION_DISPLAY, MOTOR_RATED_CURRENT,
    MOTOR_RATED_TORQUE, POSITION_ACTUAL, STATUSWORD, SUPPORTED_DRIVE_MODES, TORQUE_ACTUAL, VELOCITY_ACTUAL,
    CST_BRAKE, CST_OFF, CST_TRACK, STOPPED_RAD_S, Cia402StateMachine, CstDrive, State402, cst_drive_of, cst_output_v,
    mode_supported, per_mille, rated_torque_mnm,
)
from spray_hil.config import Config, ScenarioName
from spray_hil.drivers.cia402_net import Cia402Network, load_object_dictionary
from spray_hil.plant import RobotPlant
from spray_hil.trajectories import make_trajectory
from spray_hil.virtual_bus.faults import FaultScript
from spray_hil.virtual_bus.serving import OffGridPlant, SyncClock, bus_time_ns, serve_bus

_SDO_VALUE_RANGE = 0x06090030  # value range of parameter exceeded
_COMM_REGISTER_BIT, _GENERIC_REGISTER_BIT, _CURRENT_REGISTER_BIT = 0x10, 0x01, 0x02


@dataclass(frozen=True, slots=True)
class InjectedFault:
    """An internal drive fault at ``at_s`` after the first frame: FAULT and EMCY ``code``."""

    node_id: int
    at_s: float
    code: int


@dataclass
class _Node:
    local: LocalNode
    sm: Cia402StateMachine
    supported_modes: int
    mode: int = 0
    target_raw: int = 0  # 0x6071 latched at the last SYNC
    voltage_v: float = 0.0
    error_register: int = 0
    master_seen_ns: int | None = None
    comm_lost: bool = False
    nmt_seen: str = "INITIALISING"
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def node_id(self) -> int:
        return int(self.local.id)


class VirtualCia402Drives:
    """Both CiA 402 nodes on one python-can bus; :meth:`serve` blocks until :meth:`stop`."""

    def __init__(
        self, bus: can.BusABC, cfg: Config, scenario: ScenarioName, time_mode: str = "lockstep",
        clock_ns: Callable[[], int] = time.monotonic_ns, faults: FaultScript | None = None,
        supported_modes: int | None = None, injected: Sequence[InjectedFault] = (),
    ) -> None:
        self._cfg = cfg
        self.cia = cfg.hil.cia402
        self._clock = clock_ns
        self._time_mode = time_mode
        self._bus = bus
        self._faults = faults
        self._injected = sorted(injected, key=lambda f: f.at_s)
        self._start_ns: int | None = None
        self._stop = threading.Event()
        self.net = Cia402Network(bus, clock_ns=clock_ns, muted=self._muted)
        self.period_ns = cfg.controller.period_ns
        traj = make_trajectory(scenario, cfg.scenario)
        self.plant = RobotPlant(cfg, cfg.disturbance_for(scenario), traj.initial_pose, self.period_ns * 1e-9)
        copy.deepcopy(self.plant).step(0.0, 0.0)  # a JIT compile before the drive talks
        self.nodes: list[_Node] = []
        # per node: the output stage with max torque 0x6072 as last read (-1: not yet)
        self._drives: dict[int, tuple[int, CstDrive]] = {}
        self.emcy_sent: list[dict[str, Any]] = []
        self.syncs = self.physics_steps = self.frames_rx = 0
        self._first_sync = True
        # the current loop keeps regulating while free-running (a quick stop keeps braking)
        # real time: sampled where the SYNCs were (SyncClock.offset_ns); the positions a SYNC latched
        self._off_grid = OffGridPlant(self.plant, self.period_ns, cfg.physics.substeps,
                                      lambda: (self.nodes[0].voltage_v, self.nodes[1].voltage_v))
        self._latched: tuple[int, int] | None = None
        self._sync_clock = SyncClock(self.period_ns, self._physics_step, self._latch_all,
                                     save=self._off_grid.save, restore=self._off_grid.restore)
        for node_id in self.cia.node_ids:
            local = LocalNode(node_id, load_object_dictionary(node_id, self.cia.eds))
            modes = local.object_dictionary[SUPPORTED_DRIVE_MODES].default if supported_modes is None else supported_modes
            node = _Node(local, Cia402StateMachine(), int(modes))
            self.nodes.append(node)
            self.net.add_node(local)
            local.add_read_callback(self._reader(node))
            local.add_write_callback(self._writer(node))
        self.net.subscribe(0x80, self._on_sync)
        self.net.subscribe(0x700 + self.cia.master_node_id, self._on_master_heartbeat)
        for node in self.nodes:
            self._boot(node)

    # --------------------------------------------------------------- objects

    def _reader(self, node: _Node) -> Callable[..., Any]:
        def read(index: int, subindex: int, od: Any) -> Any:
            if index == STATUSWORD:
                return node.sm.statusword
            if index == MODES_OF_OPERATION_DISPLAY:
                return node.mode
            if index == SUPPORTED_DRIVE_MODES:
                return node.supported_modes
            if index == ERROR_REGISTER:
                return node.error_register
            if index == ERROR_CODE:
                return node.sm.error_code
            i = self.nodes.index(node)
            if index == POSITION_ACTUAL:
                return self._position_raw(i)
            if index == VELOCITY_ACTUAL:
                return self._velocity_raw(i)
            if index in (TORQUE_ACTUAL, CURRENT_ACTUAL):
                return self._current_raw(i)
            return None
        return read

    def _writer(self, node: _Node) -> Callable[..., None]:
        def write(index: int, subindex: int, od: Any, data: bytes) -> None:
            if index == CONTROLWORD:
                self._controlword(node, struct.unpack("<H", data)[0])
            elif index == MODES_OF_OPERATION:
                mode = struct.unpack("<b", data)[0]
                if not mode_supported(node.supported_modes, mode) and mode != 0:
                    raise SdoAbortedError(_SDO_VALUE_RANGE)
                node.mode = mode
        return write

    def _value(self, node: _Node, index: int, subindex: int = 0) -> int:
        return int(node.local.sdo[index].raw if subindex == 0 else node.local.sdo[index][subindex].raw)

    def _controlword(self, node: _Node, cw: int) -> None:
        before = node.sm.state
        node.sm.controlword(cw)
        self._note(node, before)

    def _note(self, node: _Node, before: State402) -> None:
        if node.sm.state is not before:
            node.events.append({"t_ns": self._clock(), "state": node.sm.state.label})

    def _position_raw(self, i: int) -> int:
        counts = self.plant.encoder_counts() if self._latched is None else self._latched
        return (counts[i] + (1 << 31)) % (1 << 32) - (1 << 31)

    def _velocity_raw(self, i: int) -> int:
        counts_per_rad = self.plant.command_limits[2]
        return round(float(self.plant.x[2 + i]) * counts_per_rad)

    def _current_raw(self, i: int) -> int:
        return per_mille(self.plant.currents_a()[i], self.cia.rated_current_a)

    # ------------------------------------------------------------------- nmt

    def _boot(self, node: _Node) -> None:
        """Power-up or reset: boot-up message, then PRE-OPERATIONAL with the heartbeat producer."""
        local = local_node = node.local
        for index in [i for i in local.data_store if 0x1000 <= i <= 0x1FFF]:
            del local.data_store[index]  # communication parameters back to their defaults
        local_node.sdo[MOTOR_RATED_CURRENT].raw = round(self.cia.rated_current_a * 1000)
        local_node.sdo[MOTOR_RATED_TORQUE].raw = rated_torque_mnm(self._cfg.motor.torque_constant_n_m_per_a,
                                                                  self.cia.rated_current_a)
        local.nmt._state = 0
        local.nmt.send_command(0x80)  # INITIALISING → PRE-OPERATIONAL: boot-up sent, heartbeat started
        self.net.send_message(0x700 + node.node_id, [0])
        node.nmt_seen = local.nmt.state

    def _after_frame(self) -> None:
        for node in self.nodes:
            state = node.local.nmt.state
            if state == node.nmt_seen:
                continue
            if state == "INITIALISING":  # a reset command: boot again
                self._boot(node)
                continue
            if state == "OPERATIONAL":
                # the master may have remapped the PDOs by SDO in PRE-OPERATIONAL: take them from the dictionary
                for pdo in (*node.local.rpdo.values(), *node.local.tpdo.values()):
                    if pdo.enabled and pdo.cob_id is not None:
                        self.net.unsubscribe(pdo.cob_id, pdo.on_message)
                node.local.rpdo.read()
                node.local.tpdo.read()
            node.nmt_seen = state

    # ------------------------------------------------------------------ time

    def _physics_step(self) -> None:
        self._off_grid.step()
        self.physics_steps += 1

    # ------------------------------------------------------------------- sync

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        now = self._clock()
        self.syncs += 1
        if self._time_mode == "lockstep":
            if not self._first_sync:
                self._physics_step()
        else:
            # the positions latch at the SYNC's time on the wire (``timestamp``, the bus's stamp),
            # not at our handling of it: see VirtualDrives._on_sync
            self._sync_clock.on_sync(bus_time_ns(round(timestamp * 1e9), now, self._clock))
        self._first_sync = False
        self._latched = self._off_grid.sample(self._sync_clock.offset_ns)  # the TPDOs' positions (on the grid in lockstep)
        try:
            self._transmit_tpdos()
        finally:
            self._latched = None
        self._latch_all()

    def _transmit_tpdos(self) -> None:
        for node in self.nodes:
            if node.local.nmt.state != "OPERATIONAL":
                continue
            for pdo in node.local.tpdo.values():
                if not pdo.enabled or pdo.trans_type is None or not 1 <= pdo.trans_type <= 240:
                    continue
                for var in pdo:
                    value = self._reader(node)(var.index, var.subindex, var.od)
                    if value is not None:
                        var.raw = value
                pdo.transmit()

    def _latch_all(self) -> None:
        for i, node in enumerate(self.nodes):
            self._latch(i, node)

    def _latch(self, i: int, node: _Node) -> None:
        """Take the RPDO data received before this SYNC and set the current loop's target for the next period."""
        if node.local.nmt.state == "OPERATIONAL":
            for pdo in node.local.rpdo.values():
                if pdo.enabled and pdo.is_received:
                    pdo.is_received = False
                    for var in pdo:
                        if var.index == CONTROLWORD:
                            self._controlword(node, int(var.raw))
                        elif var.index == 0x6071:
                            node.target_raw = int(var.raw)
                        elif var.index == MODES_OF_OPERATION:
                            mode = int(var.raw)
                            node.mode = mode if mode_supported(node.supported_modes, mode) else node.mode
        speed = float(self.plant.x[2 + i])
        current = float(self.plant.x[4 + i])
        if node.sm.braking and abs(speed) < STOPPED_RAD_S:
            before = node.sm.state
            node.sm.stopped()
            self._note(node, before)
        # enabled in another mode than CST: the current loop holds zero current
        raw = node.target_raw if node.mode == MODE_CST else 0
        action = CST_TRACK if node.sm.operation_enabled else CST_BRAKE if node.sm.braking else CST_OFF
        # the physics of the drive's output exists once, in spray_hil.cia402 (the offline simulator calls it too)
        node.voltage_v = cst_output_v(self._drive_of(i, node), action, raw, current, speed)

    def _drive_of(self, i: int, node: _Node) -> CstDrive:
        """Node ``i``'s output stage on its own motor, with max torque 0x6072 as the dictionary holds it now."""
        pm = self._value(node, MAX_TORQUE)
        held = self._drives.get(i)
        if held is None or held[0] != pm:
            held = self._drives[i] = (pm, cst_drive_of(self._cfg, pm, self.plant.motors[i]))
        return held[1]

    # ---------------------------------------------------------------- faults

    def _on_master_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        now = self._clock()
        for node in self.nodes:
            node.master_seen_ns = now

    def _emcy(self, node: _Node, code: int, register_bits: int) -> None:
        node.error_register |= register_bits
        node.local.emcy.send(code, node.error_register)
        self.emcy_sent.append({"node": node.node_id, "code": code, "register": node.error_register, "t_ns": self._clock()})

    def _muted(self, can_id: int) -> bool:
        if self._faults is None or self._start_ns is None:
            return False
        node_id = can_id & 0x7F
        if node_id not in self.cia.node_ids or can_id == 0x80:
            return False
        return self._faults.is_drive_silent(node_id, self._clock() - self._start_ns)

    def housekeeping(self, now_ns: int) -> None:
        """Consumer heartbeat, injected faults, heartbeat producers, real-time physics."""
        for node in self.nodes:
            entry = self._value(node, CONSUMER_HEARTBEAT, 1)
            timeout_ms = entry & 0xFFFF
            watched = (entry >> 16) & 0x7F
            if (timeout_ms and watched == self.cia.master_node_id and node.master_seen_ns is not None
                    and not node.comm_lost and now_ns - node.master_seen_ns > timeout_ms * 1_000_000):
                node.comm_lost = True
                before = node.sm.state
                self._emcy(node, EMCY_HEARTBEAT_LOST, _COMM_REGISTER_BIT)
                node.sm.abort_connection(self._value(node, ABORT_CONNECTION_OPTION), EMCY_HEARTBEAT_LOST)
                self._note(node, before)
            elif node.comm_lost and node.master_seen_ns is not None and now_ns - node.master_seen_ns <= timeout_ms * 1_000_000:
                node.comm_lost = False  # the master is back; a latched FAULT still needs a fault reset
                node.error_register &= ~_COMM_REGISTER_BIT
        while self._injected and self._start_ns is not None and now_ns - self._start_ns >= self._injected[0].at_s * 1e9:
            fault = self._injected.pop(0)
            for node in self.nodes:
                if node.node_id == fault.node_id:
                    before = node.sm.state
                    if node.sm.fault(fault.code):
                        self._emcy(node, fault.code, _GENERIC_REGISTER_BIT | (_CURRENT_REGISTER_BIT if fault.code >> 12 == 2 else 0))
                    self._note(node, before)
                    node.voltage_v = 0.0
        self.net.poll(now_ns)
        if self._time_mode == "realtime":
            self._sync_clock.free_run(now_ns)

    # ----------------------------------------------------------------- serve

    def step_message(self, msg: can.Message, now_ns: int) -> None:
        if self._start_ns is None:
            self._start_ns = now_ns
        self.frames_rx += 1
        self.net.feed(msg, now_ns)
        self._after_frame()

    def stop(self) -> None:
        self._stop.set()

    def serve(self, duration_s: float | None = None) -> None:
        end = None if duration_s is None else self._clock() + int(duration_s * 1e9)
        serve_bus(self._bus, who="virtual CiA 402 drives", stop=self._stop, clock=self._clock, end_ns=end,
                  on_message=self._on_message, housekeeping=self.housekeeping)

    def _on_message(self, msg: can.Message, now_ns: int) -> bool:
        self.step_message(msg, now_ns)
        return True

    def close(self) -> None:
        """Stop and shut the bus down; safe to call twice."""
        self.stop()
        bus, self._bus = self._bus, None  # type: ignore[assignment]
        if bus is not None:
            with contextlib.suppress(can.CanError, OSError):  # a broken link fails to close too: nothing to keep
                bus.shutdown()

    def __enter__(self) -> VirtualCia402Drives:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def summary(self) -> dict[str, Any]:
        return {
            "family": "cia402",
            "frames_rx": self.frames_rx,
            "syncs": self.syncs,
            "physics_steps": self.physics_steps,
            "states": [n.sm.state.label for n in self.nodes],
            "output_voltage_v": [n.voltage_v for n in self.nodes],
            "emcy": self.emcy_sent,
            "muted_frames": self.net.muted_frames,
            "nodes": [{
                "node": n.node_id, "state": n.sm.state.label, "nmt": n.local.nmt.state, "mode": n.mode,
                "error_code": n.sm.error_code, "error_register": n.error_register, "comm_lost": n.comm_lost,
                "target_torque_per_mille": n.target_raw, "events": n.events,
            } for n in self.nodes],
            "pose": [self.plant.pose.x_m, self.plant.pose.y_m, self.plant.pose.theta_rad],
            "finite": all(math.isfinite(v) for v in self.plant.x),
        }
