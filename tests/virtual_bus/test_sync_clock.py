"""SyncClock (virtual_bus/serving.py): real-time physics paced by SYNC, never ahead of the wall clock."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from spray_hil.virtual_bus.serving import SyncClock

T = 2_000_000  # 500 Hz


def _clock() -> tuple[SyncClock, list[int]]:
    steps: list[int] = []
    clock = SyncClock(T, lambda: steps.append(1))
    return clock, steps


@given(st.lists(st.integers(-T // 4 + 1, T // 4 - 1), min_size=5, max_size=200))
def test_one_period_per_sync_under_delivery_jitter(jitter: list[int]) -> None:
    clock, steps = _clock()
    clock.on_sync(1_000_000_000)
    for k, j in enumerate(jitter, start=1):
        clock.on_sync(1_000_000_000 + k * T + j)
        assert len(steps) == k


@given(st.lists(st.integers(-T // 2 + 1, T // 2 - 1), min_size=5, max_size=200))
def test_the_plant_follows_the_wall_clock_under_larger_jitter(jitter: list[int]) -> None:
    """Once the phase is set (an on-time warm-up), within a period of the SYNC schedule, never drifting."""
    clock, steps = _clock()
    t = 1_000_000_000
    clock.on_sync(t)
    warm = SyncClock.PHASE_SYNCS
    for k in range(1, warm + 1):
        clock.on_sync(t + k * T)
    for k, j in enumerate(jitter, start=warm + 1):
        clock.on_sync(t + k * T + j)
        assert abs(len(steps) - k) <= 1


def test_a_burst_of_queued_syncs_adds_no_motion_beyond_the_present() -> None:
    """The drive stalled 3 periods and then took the three SYNCs sent meanwhile at once."""
    clock, steps = _clock()
    t = 1_000_000_000
    for k in range(10):
        clock.on_sync(t + k * T)
    assert len(steps) == 9
    late = t + 12 * T + 100_000  # SYNCs 10, 11 and 12 arrive together
    for _ in range(3):
        clock.on_sync(late)
    assert len(steps) == 12  # the plant is at the present, not 2 periods ahead of it
    clock.on_sync(t + 13 * T)  # and the next on-time SYNC is one period again
    assert len(steps) == 13


def test_free_running_between_syncs_is_counted_once() -> None:
    clock, steps = _clock()
    t = 1_000_000_000
    clock.on_sync(t)
    clock.free_run(t + 4 * T)  # the controller went silent: the plant rolls on
    assert len(steps) == 3  # one per period beyond the first 1.5 without a SYNC
    clock.on_sync(t + 4 * T + 50_000)  # it comes back: the periods until now, minus those free-run
    assert len(steps) == 4
