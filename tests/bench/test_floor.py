"""The machine's floors of ``bench hil`` (spray_hil/bench/floor.py) and the rig layouts it accepts."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from spray_hil.bench.floor import bare_loop, round_trip
from spray_hil.config import load_builtin_config
from spray_hil.errors import ConfigError
from spray_hil.runtime import rig


def test_bare_loop_reports_every_period() -> None:
    out = bare_loop(1000.0, 0.05)
    assert out["cycles"] == 50
    lat = out["lateness_us"]
    assert 0 <= lat["p50"] <= lat["p99"] <= lat["max"]
    assert 0 <= out["late_periods"] <= out["late_half_periods"] <= 50 and out["cpu_us_per_cycle"] > 0


def test_bare_loop_counts_half_period_wakeups_apart_from_whole_periods(monkeypatch: pytest.MonkeyPatch) -> None:
    """A wake-up 0.7 periods late is a late half period, not a late period; one 1.2 late is both."""
    import spray_hil.bench.floor as floor

    period = 1_000_000
    lateness = iter([0, 700_000, 0, 1_200_000, 100_000])
    clock = {"now": 0}
    monkeypatch.setattr(floor, "sleep_until", lambda deadline, spin_ns=0: clock.update(now=deadline + next(lateness)))
    # the module's own clock, not the time module's (other threads of the test process use that)
    monkeypatch.setattr(floor, "time", SimpleNamespace(monotonic_ns=lambda: clock["now"],
                                                       process_time_ns=time.process_time_ns))
    out = floor.bare_loop(1e9 / period, 5 / 1000)
    assert out["cycles"] == 5 and out["late_periods"] == 1 and out["late_half_periods"] == 2
    assert out["lateness_us"]["max"] == 1200.0


@pytest.mark.parametrize("link", ["unix", "tcp"])
def test_round_trip_reaches_a_real_echo_process(link: str) -> None:
    out = round_trip(500.0, 0.1, link=link)
    assert out["link"] == link
    assert 0 < out["p50"] <= out["p99"] <= out["max"]
    assert out["cpu_us_per_cycle"]["caller"] > 0
    assert out["cpu_us_per_cycle"]["echo"] is not None  # read from the child's /proc entry before it exited
    with pytest.raises(ValueError, match="link"):
        round_trip(500.0, 0.1, link="carrier-pigeon")


def test_layouts() -> None:
    asr, cia = load_builtin_config("asr"), load_builtin_config("asr-cia402")
    assert rig.default_layout(asr) == "attached" and rig.default_layout(cia) == "separate"
    rig.check_layout(asr, "separate")
    with pytest.raises(ConfigError, match="cia402"):
        rig.check_layout(cia, "attached")
    with pytest.raises(ConfigError, match="not one of"):
        rig.check_layout(asr, "sideways")
