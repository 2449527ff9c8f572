"""The pure CiA 402 part: the device state machine, the statusword decoding, the current loop, EMCY classes."""

from __future__ import annotations

import math

import pytest

from spray_hil.cia402 import (
    ABORT_QUICK_STOP, CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION, CW_FAULT_RESET, CW_QUICK_STOP, CW_SHUTDOWN, CW_SWITCH_ON,
    MODE_CSV, MODE_CST, Cia402Config, Cia402StateMachine, State402, current_loop_voltage_v, fault_word,
    mode_supported, per_mille, state_of_statusword,
)
from spray_hil.protocol import FaultFlags


def test_bring_up_walks_the_states_and_each_statusword_decodes_to_its_state() -> None:
    sm = Cia402StateMachine()
    seen = [sm.state]
    for cw in (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION):
        sm.controlword(cw)
        seen.append(sm.state)
        assert state_of_statusword(sm.statusword) is sm.state
    assert seen == [State402.SWITCH_ON_DISABLED, State402.READY_TO_SWITCH_ON, State402.SWITCHED_ON,
                    State402.OPERATION_ENABLED]


def test_enable_operation_from_switch_on_disabled_does_nothing() -> None:
    sm = Cia402StateMachine()
    sm.controlword(CW_ENABLE_OPERATION)
    assert sm.state is State402.SWITCH_ON_DISABLED


def test_quick_stop_brakes_then_switch_on_disabled_and_fault_needs_a_rising_reset() -> None:
    sm = Cia402StateMachine()
    for cw in (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION, CW_QUICK_STOP):
        sm.controlword(cw)
    assert sm.state is State402.QUICK_STOP_ACTIVE and sm.braking
    sm.controlword(CW_ENABLE_OPERATION)  # no way back while braking
    assert sm.state is State402.QUICK_STOP_ACTIVE
    sm.stopped()
    assert sm.state is State402.SWITCH_ON_DISABLED
    assert sm.fault(0x2310) and not sm.fault(0x2310)
    assert state_of_statusword(sm.statusword) is State402.FAULT and sm.error_code == 0x2310
    sm.controlword(CW_DISABLE_VOLTAGE)
    assert sm.state is State402.FAULT
    sm.controlword(CW_FAULT_RESET)
    assert sm.state is State402.SWITCH_ON_DISABLED and sm.error_code == 0


def test_abort_connection_quick_stop_only_from_operation_enabled() -> None:
    sm = Cia402StateMachine()
    assert not sm.abort_connection(ABORT_QUICK_STOP, 0x8130)
    for cw in (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION):
        sm.controlword(cw)
    assert sm.abort_connection(ABORT_QUICK_STOP, 0x8130) and sm.state is State402.QUICK_STOP_ACTIVE


def test_current_loop_reaches_its_target_as_a_first_order_lag() -> None:
    r, l, ke, t = 0.628, 1e-4, 0.067, 0.002
    # far above the loop's bandwidth the period mean is the steady-state voltage R·i* + Ke·ω
    u = current_loop_voltage_v(2.0, 2.0, 100.0, t, 1000.0, r, l, ke, 24.0)
    assert u == pytest.approx(r * 2.0 + ke * 100.0)
    # from 0 A the mean current is below the target, and the inductance asks for more voltage
    u0 = current_loop_voltage_v(2.0, 0.0, 0.0, t, 1000.0, r, l, ke, 24.0)
    wct = 2 * math.pi * 1000.0 * t
    mean = 2.0 * (1 - (1 - math.exp(-wct)) / wct)
    assert u0 == pytest.approx(r * mean + l * 2.0 * (1 - math.exp(-wct)) / t)
    assert current_loop_voltage_v(100.0, 0.0, 0.0, t, 1000.0, r, l, ke, 24.0) == 24.0


def test_scaling_modes_and_fault_words() -> None:
    assert per_mille(0.037, 0.074) == 500 and per_mille(1e9, 1.0, 1897) == 1897 and per_mille(math.nan, 1.0) == 0
    # finite, but beyond the float range once scaled: clamped, not an OverflowError
    assert per_mille(1.7e307, 0.074) == 32767 and per_mille(-1e308, 1.0, 1897) == -1897
    assert mode_supported(0x200, MODE_CST) and not mode_supported(0x200, MODE_CSV)
    assert fault_word(0x2310) == int(FaultFlags.OVERCURRENT) | 0x2310 << 8
    assert fault_word(0x8130) & 0xFF == FaultFlags.WATCHDOG and fault_word(0) == 0


def test_config_refuses_equal_or_out_of_range_node_ids() -> None:
    with pytest.raises(ValueError, match="two different CANopen node ids"):
        Cia402Config(node_ids=(3, 3))
    with pytest.raises(ValueError):
        Cia402Config(node_ids=(0, 200))


# ------------------------------------------------------------- the CST drive

from hypothesis import given, strategies as st  # noqa: E402

from spray_hil.cia402 import (  # noqa: E402
    CST_BRAKE, CST_OFF, CST_TRACK, STOPPED_RAD_S, CstDrive, cst_drive_of, cst_output_v, current_of_target,
    max_torque_per_mille, rated_torque_mnm, target_torque_per_mille,
)
from spray_hil.config import resolve_config  # noqa: E402

_DRIVE = CstDrive(rated_torque_n_m=0.074, torque_constant_n_m_per_a=0.0255, limit_a=5.5, bandwidth_hz=1000.0,
                  resistance_ohm=0.628, inductance_h=1e-4, back_emf_v_s_per_rad=0.067, supply_v=24.0, period_s=0.002)


@given(st.floats(-5.0, 5.0))
def test_a_current_target_survives_the_per_mille_encoding_within_half_a_step(current_a: float) -> None:
    raw = target_torque_per_mille(current_a, 0.074, 0.0255, 32767)
    step_a = 0.074 / 0.0255 / 1000.0  # one per mille of rated torque, in amps
    assert abs(current_of_target(raw, 0.074, 0.0255) - current_a) <= 0.5 * step_a + 1e-12


def test_the_encoding_clamps_to_max_torque_and_refuses_non_finite_targets() -> None:
    assert target_torque_per_mille(100.0, 0.074, 0.0255, 1897) == 1897
    assert target_torque_per_mille(-100.0, 0.074, 0.0255, 1897) == -1897
    assert target_torque_per_mille(math.nan, 0.074, 0.0255, 1897) == 0


def test_cst_output_tracks_through_the_current_loop_brakes_against_motion_and_is_zero_when_off() -> None:
    raw = target_torque_per_mille(2.0, _DRIVE.rated_torque_n_m, _DRIVE.torque_constant_n_m_per_a, 32767)
    target_a = current_of_target(raw, _DRIVE.rated_torque_n_m, _DRIVE.torque_constant_n_m_per_a)
    u = cst_output_v(_DRIVE, CST_TRACK, raw, 0.5, 100.0)
    assert u == current_loop_voltage_v(target_a, 0.5, 100.0, 0.002, 1000.0, 0.628, 1e-4, 0.067, 24.0)
    assert cst_output_v(_DRIVE, CST_OFF, raw, 0.5, 100.0) == 0.0
    # braking: full current against the motion, so less than the back EMF moving forward
    assert cst_output_v(_DRIVE, CST_BRAKE, raw, 0.0, 100.0) < 0.067 * 100.0
    assert cst_output_v(_DRIVE, CST_BRAKE, raw, 0.0, -100.0) > -0.067 * 100.0
    assert cst_output_v(_DRIVE, CST_BRAKE, 0, 0.0, 0.5 * STOPPED_RAD_S) == pytest.approx(0.067 * STOPPED_RAD_S / 2)


def test_cst_output_limits_the_target_to_the_drives_current() -> None:
    big = target_torque_per_mille(50.0, _DRIVE.rated_torque_n_m, _DRIVE.torque_constant_n_m_per_a, 32767)
    limited = current_loop_voltage_v(5.5, 0.0, 0.0, 0.002, 1000.0, 0.628, 1e-4, 0.067, 24.0)
    assert cst_output_v(_DRIVE, CST_TRACK, big, 0.0, 0.0) == limited


def test_the_cia402_config_derives_the_drive_from_the_motor_and_hil_section() -> None:
    cfg = resolve_config("asr-cia402")
    drive = cst_drive_of(cfg)
    assert rated_torque_mnm(0.0255, 2.9) == 74 and drive.rated_torque_n_m == 0.074
    assert max_torque_per_mille(cfg.hil.cia402, 5.5) == 1897
    assert drive.limit_a == 5.5  # 1897 ‰ of 74 mN·m over Kt is 5.505 A, above the current limit
    assert drive.period_s == 0.002 and drive.bandwidth_hz == cfg.hil.cia402.current_loop_bandwidth_hz
    assert cst_drive_of(cfg, max_per_mille=1000).limit_a == pytest.approx(0.074 / 0.0255)
