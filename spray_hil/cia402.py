"""CiA 402 drives, the pure part: the ``hil.cia402`` config, the device state machine, unit scaling
and the drive's current loop (docs/cia402.md, docs/design.md §8).

Used by both ends: the virtual drive (:mod:`spray_hil.virtual_bus.cia402_sim`) runs
:class:`Cia402StateMachine` and :func:`current_loop_voltage_v` in front of the RobotPlant, the
driver (:mod:`spray_hil.drivers.cia402`) uses the same names for controlword, statusword and the
per-mille scaling. No I/O here.
"""

from __future__ import annotations

import math
from enum import Enum
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from pydantic import Field, field_validator

from spray_hil.config_base import Frozen
from spray_hil.protocol import FaultFlags, round_clamped

if TYPE_CHECKING:
    from spray_hil.config import Config, MotorConfig

# ------------------------------------------------------------ object dictionary
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
ABORT_CONNECTION_OPTION = 0x6007
ERROR_CODE = 0x603F
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071
MAX_TORQUE = 0x6072
MOTOR_RATED_CURRENT = 0x6075
MOTOR_RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077
CURRENT_ACTUAL = 0x6078
SUPPORTED_DRIVE_MODES = 0x6502
ERROR_REGISTER = 0x1001
COMM_CYCLE_PERIOD = 0x1006
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017

#: modes of operation (0x6060) and their bit in the supported drive modes (0x6502): bit mode−1
MODE_CSP, MODE_CSV, MODE_CST = 8, 9, 10
MODE_NAMES = {MODE_CSP: "CSP", MODE_CSV: "CSV", MODE_CST: "CST"}


def mode_supported(supported_modes: int, mode: int) -> bool:
    return bool(supported_modes >> (mode - 1) & 1)


# ------------------------------------------------------------------- commands
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080

# abort connection option codes (0x6007)
ABORT_NONE, ABORT_FAULT, ABORT_DISABLE_VOLTAGE, ABORT_QUICK_STOP = 0, 1, 2, 3

# EMCY error codes the virtual drive raises (CiA 301 / 402 classes)
EMCY_OVERCURRENT = 0x2310
EMCY_HEARTBEAT_LOST = 0x8130
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_INTERNAL = 0x6100


class State402(Enum):
    """The device states, each with its statusword bits (mask, value) from the profile."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @property
    def label(self) -> str:
        return self.name.replace("_", " ")


def state_of_statusword(statusword: int) -> State402 | None:
    for state in State402:
        mask, value = state.value
        if statusword & mask == value:
            return state
    return None


SW_VOLTAGE_ENABLED = 0x0010
SW_WARNING = 0x0080
SW_REMOTE = 0x0200


def fault_flags_of_emcy(code: int) -> FaultFlags:
    """Our fault class of a CiA 301 EMCY error code (by its high byte)."""
    high = code >> 8
    if high in (0x81, 0x82):  # communication: heartbeat/guarding, PDO length or timeout
        return FaultFlags.WATCHDOG
    if code >> 12 == 0x2:
        return FaultFlags.OVERCURRENT
    if code >> 12 == 0x3:
        return FaultFlags.SUPPLY
    if code >> 12 == 0x4:
        return FaultFlags.OVERTEMP
    if high == 0x73:
        return FaultFlags.ENCODER
    return FaultFlags.INTERNAL


def fault_word(code: int) -> int:
    """``fault_flags`` as the CiA 402 driver reports them: bits 0–7 our class, bits 8–23 the EMCY code."""
    return int(fault_flags_of_emcy(code)) | (code & 0xFFFF) << 8 if code else 0


class Cia402StateMachine:
    """The device-side state machine, driven by controlword writes and internal events.

    ``power`` says whether the power stage drives the motor; in QUICK STOP ACTIVE the drive
    brakes (:attr:`braking`) and, as quick stop option 2 asks, falls to SWITCH ON DISABLED once
    the motor has stopped (:meth:`stopped`).
    """

    def __init__(self) -> None:
        self.state = State402.SWITCH_ON_DISABLED  # after the automatic transitions 0 and 1
        self._last_cw = 0
        self.error_code = 0

    @property
    def statusword(self) -> int:
        word = self.state.value[1] | SW_REMOTE
        if self.state in (State402.SWITCHED_ON, State402.OPERATION_ENABLED, State402.QUICK_STOP_ACTIVE,
                          State402.FAULT_REACTION_ACTIVE):
            word |= SW_VOLTAGE_ENABLED
        return word

    @property
    def operation_enabled(self) -> bool:
        return self.state is State402.OPERATION_ENABLED

    @property
    def braking(self) -> bool:
        return self.state is State402.QUICK_STOP_ACTIVE

    def controlword(self, cw: int) -> None:
        rising_reset = bool(cw & CW_FAULT_RESET) and not self._last_cw & CW_FAULT_RESET
        self._last_cw = cw
        s = State402
        if self.state is s.FAULT:
            if rising_reset:
                self.state = s.SWITCH_ON_DISABLED
                self.error_code = 0
            return
        if self.state in (s.FAULT_REACTION_ACTIVE, s.NOT_READY_TO_SWITCH_ON):
            return
        if cw & 0x02 == 0:  # disable voltage (transitions 7, 9, 10, 12)
            self.state = s.SWITCH_ON_DISABLED
        elif cw & 0x06 == 0x02:  # quick stop (7, 10, 11)
            self.state = s.QUICK_STOP_ACTIVE if self.state is s.OPERATION_ENABLED else (
                self.state if self.state is s.QUICK_STOP_ACTIVE else s.SWITCH_ON_DISABLED)
        elif self.state is s.QUICK_STOP_ACTIVE:
            return  # leaves only by disable voltage or when the motor has stopped (option 2)
        elif cw & 0x87 == 0x06:  # shutdown (2, 6, 8)
            self.state = s.READY_TO_SWITCH_ON
        elif cw & 0x8F == 0x07:  # switch on (3) / disable operation (5)
            if self.state in (s.READY_TO_SWITCH_ON, s.SWITCHED_ON, s.OPERATION_ENABLED):
                self.state = s.SWITCHED_ON
        elif cw & 0x8F == 0x0F:  # enable operation (4), or 3 + 4 from READY TO SWITCH ON
            if self.state in (s.READY_TO_SWITCH_ON, s.SWITCHED_ON, s.OPERATION_ENABLED):
                self.state = s.OPERATION_ENABLED

    def fault(self, code: int) -> bool:
        """Enter FAULT (the reaction is immediate: power stage off). False if already faulted."""
        if self.state is State402.FAULT:
            return False
        self.state = State402.FAULT
        self.error_code = code
        return True

    def abort_connection(self, option: int, code: int) -> bool:
        """The reaction 0x6007 asks for on a lost connection; True if the state changed."""
        if self.state is not State402.OPERATION_ENABLED and option != ABORT_FAULT:
            return False
        if option == ABORT_FAULT:
            return self.fault(code)
        if option == ABORT_DISABLE_VOLTAGE:
            self.state = State402.SWITCH_ON_DISABLED
        elif option == ABORT_QUICK_STOP:
            self.state = State402.QUICK_STOP_ACTIVE
        else:
            return False
        return True

    def stopped(self) -> None:
        """The motor has come to rest: quick stop option 2 ends in SWITCH ON DISABLED."""
        if self.state is State402.QUICK_STOP_ACTIVE:
            self.state = State402.SWITCH_ON_DISABLED


# ---------------------------------------------------------------- current loop


def current_loop_voltage_v(
    target_a: float, current_a: float, speed_rad_s: float, period_s: float, bandwidth_hz: float,
    resistance_ohm: float, inductance_h: float, back_emf_v_s_per_rad: float, supply_v: float,
) -> float:
    """The mean terminal voltage over one period of a current loop closed to ``bandwidth_hz``.

    The loop makes the armature current a first-order lag of the target (the usual PI design
    cancelling the electrical pole: Kp = L·ωc, Ki = R·ωc), i(t) = i* + (i0 − i*)·e^(−ωc·t), with
    the speed held over the period. From La·di/dt = u − Ra·i − Ke·ω its mean voltage is
    Ra·ī + La·(i(T) − i0)/T + Ke·ω (docs/cia402.md, "Current loop"), limited by the supply.
    """
    wc = 2.0 * math.pi * bandwidth_hz
    decay = math.exp(-wc * period_s)
    end_a = target_a + (current_a - target_a) * decay
    mean_a = target_a + (current_a - target_a) * (1.0 - decay) / (wc * period_s)
    u = resistance_ohm * mean_a + inductance_h * (end_a - current_a) / period_s + back_emf_v_s_per_rad * speed_rad_s
    return max(-supply_v, min(supply_v, u))


def per_mille(value: float, rated: float, limit: int = 32767) -> int:
    """``value`` as a CiA 402 per-mille INTEGER16 of ``rated`` (rounded, clamped to ±limit)."""
    return round_clamped(1000.0 * value / rated, -limit, limit) if math.isfinite(value) else 0


# ------------------------------------------------------------- the CST drive
# One implementation of what a CiA 402 drive in cyclic synchronous torque mode does with its
# target: the virtual drive (virtual_bus/cia402_sim.py) and the offline simulator
# (spray_hil/simulator.py) call the functions below, the driver (drivers/cia402.py) the
# encoding, so a lockstep HIL run and the offline run see the same voltages, bit for bit.


def rated_torque_mnm(torque_constant_n_m_per_a: float, rated_current_a: float) -> int:
    """0x6076 as the virtual drive reports it: Kt × rated current in whole mN·m (at least 1)."""
    return max(1, round(torque_constant_n_m_per_a * rated_current_a * 1000))


def target_torque_per_mille(current_a: float, rated_torque_n_m: float, torque_constant_n_m_per_a: float,
                            max_per_mille: int) -> int:
    """The RPDO's target torque 0x6071 for a current target: Kt·i* in per mille of the rated torque.

    Clamped to ±``max_per_mille`` (0x6072) as the drive would; a non-finite target becomes 0.
    """
    return per_mille(torque_constant_n_m_per_a * current_a, rated_torque_n_m, max_per_mille)


def current_of_target(raw: int, rated_torque_n_m: float, torque_constant_n_m_per_a: float) -> float:
    """The drive's current target for 0x6071 = ``raw``: the torque over the motor's Kt."""
    return raw / 1000.0 * rated_torque_n_m / torque_constant_n_m_per_a


@dataclass(frozen=True, slots=True)
class CstDrive:
    """The constants of one CST drive's output stage and of the motor its current loop regulates."""

    rated_torque_n_m: float  # 0x6076
    torque_constant_n_m_per_a: float
    limit_a: float  # the smaller of the current limit and max torque 0x6072
    bandwidth_hz: float
    resistance_ohm: float
    inductance_h: float
    back_emf_v_s_per_rad: float
    supply_v: float
    period_s: float


#: what the power stage does over the coming period
CST_OFF, CST_TRACK, CST_BRAKE = 0, 1, 2
#: motor speed below which a quick stop has ended (the drive brakes with full current above it)
STOPPED_RAD_S = 2.0


def cst_output_v(drive: CstDrive, action: int, target_raw: int, current_a: float, speed_rad_s: float) -> float:
    """The mean motor voltage a CST drive applies over the period that starts at this SYNC.

    ``action``: CST_TRACK (OPERATION ENABLED in CST: follow 0x6071 = ``target_raw``), CST_BRAKE
    (QUICK STOP ACTIVE: full current against the motion until nearly stopped), CST_OFF (0 V).
    The target is limited to ±``limit_a`` and reached by the current loop
    (:func:`current_loop_voltage_v`) from the motor's current and speed at the SYNC.
    """
    if action == CST_OFF:
        return 0.0
    if action == CST_TRACK:
        target_a = current_of_target(target_raw, drive.rated_torque_n_m, drive.torque_constant_n_m_per_a)
    else:
        target_a = -speed_rad_s * drive.limit_a / STOPPED_RAD_S if abs(speed_rad_s) >= STOPPED_RAD_S else 0.0
    target_a = max(-drive.limit_a, min(drive.limit_a, target_a))
    return current_loop_voltage_v(
        target_a, current_a, speed_rad_s, drive.period_s, drive.bandwidth_hz, drive.resistance_ohm,
        drive.inductance_h, drive.back_emf_v_s_per_rad, drive.supply_v,
    )


def max_torque_per_mille(cia: Cia402Config, current_limit_a: float) -> int:
    """0x6072 as the driver writes it: the configured value, or the drive's current limit over rated."""
    if cia.max_torque_per_mille is not None:
        return cia.max_torque_per_mille
    return min(32767, round(1000 * current_limit_a / cia.rated_current_a))


def drive_limit_a(max_per_mille: int, rated_torque_n_m: float, torque_constant_n_m_per_a: float,
                  current_limit_a: float) -> float:
    """The current a CST drive allows: its current limit, or max torque 0x6072 over Kt if lower."""
    return min(current_limit_a, max_per_mille / 1000.0 * rated_torque_n_m / torque_constant_n_m_per_a)


def cst_drive_of(cfg: Config, max_per_mille: int | None = None, motor: MotorConfig | None = None) -> CstDrive:
    """The virtual CST drive of ``cfg``.

    ``max_per_mille``: 0x6072 as the drive holds it (default: what the driver writes). ``motor``:
    the motor the drive's current loop regulates (default: the configured one). The loop makes
    *that* motor's current follow the target — a real drive's PI loop, closed at many times the
    control rate, reaches its target whatever the motor's resistance and back EMF — so its R, L and
    Ke set the voltage; the target's conversion from torque uses the configured motor's Kt (the motor
    data the drive was set up with). A mismatched motor then shows as a torque-constant error, as it would.
    """
    m, cia = cfg.motor, cfg.hil.cia402
    real = m if motor is None else motor
    kt = m.torque_constant_n_m_per_a
    rated = rated_torque_mnm(kt, cia.rated_current_a) / 1000.0
    pm = max_torque_per_mille(cia, cfg.drive.current_limit_a) if max_per_mille is None else max_per_mille
    return CstDrive(
        rated, kt, drive_limit_a(pm, rated, kt, cfg.drive.current_limit_a), cia.current_loop_bandwidth_hz,
        real.resistance_ohm, real.inductance_h, real.back_emf_v_s_per_rad, cfg.drive.supply_voltage_v,
        cfg.controller.period_ns * 1e-9,
    )


def drive_current_limit_a(cfg: Config) -> float:
    """The current the configured CST drive allows (the controller's command range)."""
    return cst_drive_of(cfg).limit_a


# ---------------------------------------------------------------------- config


class Cia402Config(Frozen):
    """``hil.cia402``: two CiA 402 nodes behind the ``cia402`` driver and their virtual twin.

    Units follow the shipped EDS (configs/cia402/spray_cia402.eds): position in encoder counts,
    velocity in counts per second, torque and current in per mille of rated (0x6076, 0x6075).
    """

    node_ids: tuple[int, int] = Field((1, 2), description="left, right CANopen node ids (1..127)")
    master_node_id: int = Field(0x7F, ge=1, le=127, description="the controller's heartbeat id (drives' 0x1016)")
    mode: Literal["cst"] = Field("cst", description="cyclic mode; CST (10) is the one this driver commands")
    rated_current_a: float = Field(2.9, gt=0, le=1000, description="motor rated current written to 0x6075")
    max_torque_per_mille: int | None = Field(
        None, ge=1, le=32767, description="0x6072; default: drive.current_limit_a / rated_current_a")
    current_loop_bandwidth_hz: float = Field(1000.0, gt=0, le=100_000, description="virtual drive's current loop")
    heartbeat_period_ms: int = Field(100, ge=1, le=65535, description="drives' heartbeat producer 0x1017")
    master_heartbeat_ms: int = Field(50, ge=1, le=65535, description="controller's heartbeat period")
    consumer_timeout_ms: int = Field(300, ge=1, le=65535, description="drives' 0x1016: master silent this long")
    abort_connection_option: int = Field(3, ge=0, le=3, description="0x6007: 0 none, 1 fault, 2 disable voltage, 3 quick stop")
    sdo_timeout_s: float = Field(0.5, gt=0, le=30)
    state_timeout_s: float = Field(1.0, gt=0, le=30, description="each 402 state transition at bring-up")
    eds: str | None = Field(None, description="the nodes' EDS/DCF file; default: the shipped virtual drive's")

    @field_validator("node_ids")
    @classmethod
    def _nodes(cls, value: tuple[int, int]) -> tuple[int, int]:
        if any(not 1 <= n <= 127 for n in value) or value[0] == value[1]:
            raise ValueError(f"node_ids {list(value)} must be two different CANopen node ids in 1..127")
        return value

    @property
    def mode_code(self) -> int:
        return {"cst": MODE_CST}[self.mode]
