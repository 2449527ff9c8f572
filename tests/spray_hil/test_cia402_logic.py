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
    assert mode_supported(0x200, MODE_CST) and not mode_supported(0x200, MODE_CSV)
    assert fault_word(0x2310) == int(FaultFlags.OVERCURRENT) | 0x2310 << 8
    assert fault_word(0x8130) & 0xFF == FaultFlags.WATCHDOG and fault_word(0) == 0


def test_config_refuses_equal_or_out_of_range_node_ids() -> None:
    with pytest.raises(ValueError, match="two different CANopen node ids"):
        Cia402Config(node_ids=(3, 3))
    with pytest.raises(ValueError):
        Cia402Config(node_ids=(0, 200))
