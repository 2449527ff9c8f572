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


class _Plant:
    """A plant whose state is the list of voltages it integrated (one per period)."""

    def __init__(self) -> None:
        self.periods: list[float] = []
        self.voltage = 1.0

    def step(self) -> None:
        self.periods.append(self.voltage)

    def save(self) -> list[float]:
        return list(self.periods)

    def restore(self, state: list[float]) -> None:
        self.periods = list(state)


def _undoing() -> tuple[SyncClock, _Plant]:
    plant = _Plant()
    return SyncClock(T, plant.step, save=plant.save, restore=plant.restore), plant


def test_a_sync_learnt_late_undoes_the_free_run_periods_past_its_time() -> None:
    """The drive's process was descheduled 2.6 periods: it free-ran past a SYNC it had not yet read."""
    clock, plant = _undoing()
    t = 1_000_000_000
    for k in range(10):
        clock.on_sync(t + k * T)
    assert len(plant.periods) == 9
    clock.free_run(t + 9 * T + 26 * T // 10)  # 2.6 periods after SYNC 9: two periods free-run
    assert len(plant.periods) == 11
    clock.on_sync(t + 10 * T)  # SYNC 10, stamped on time: it samples period 10, not 11
    assert len(plant.periods) == 10 and clock.undone == 1
    plant.voltage = 2.0  # the command SYNC 10 latched drives the next period, as if read at once
    clock.on_sync(t + 11 * T)
    assert plant.periods == [1.0] * 10 + [2.0]


def test_without_save_and_restore_the_free_run_periods_stay() -> None:
    clock, steps = _clock()
    t = 1_000_000_000
    for k in range(10):
        clock.on_sync(t + k * T)
    clock.free_run(t + 9 * T + 26 * T // 10)
    clock.on_sync(t + 10 * T)
    assert len(steps) == 11 and clock.undone == 0


def test_a_silent_controller_free_runs_and_nothing_is_undone_when_it_returns() -> None:
    clock, plant = _undoing()
    t = 1_000_000_000
    for k in range(10):
        clock.on_sync(t + k * T)
    for j in range(1, 50):  # 49 periods without a SYNC: more than MAX_UNDO saved states
        clock.free_run(t + 9 * T + j * T + T // 2 + 1)
    assert len(plant.periods) == 9 + 49
    clock.on_sync(t + 9 * T + 50 * T)  # it comes back on the clock: one more period, none undone
    assert len(plant.periods) == 9 + 50 and clock.undone == 0


def _counted() -> tuple[SyncClock, list[int]]:
    steps: list[int] = []
    return SyncClock(T, lambda: steps.append(1), counter_modulus=256), steps


def test_a_sync_sent_late_is_its_own_cycles_by_its_counter() -> None:
    """The controller sent SYNC 10 0.74 periods late and SYNC 11 on time: the plant samples cycles 10
    and 11. Its grid is 0.8 periods after the warm-up's (which set the wall-clock phase). Without the
    counter the stamps place it too, being under 3/4 of a period late (rounding their distance put
    the plant a period ahead at SYNC 10)."""
    t = 1_000_000_000
    warm = SyncClock.PHASE_SYNCS
    for make, at_10, at_11 in ((_counted, 1, 2), (_clock, 1, 2)):
        clock, steps = make()
        for k in range(warm):  # the warm-up: one counter value, its own grid
            clock.on_sync(t + k * T, 0)
        run0 = t + warm * T + 8 * T // 10
        for j in range(10):
            clock.on_sync(run0 + j * T, j)
        before = len(steps)
        clock.free_run(run0 + 9 * T + 16 * T // 10)  # 1.6 periods without a SYNC: one period free-run
        clock.on_sync(run0 + 10 * T + 74 * T // 100, 10)
        assert len(steps) - before == at_10
        clock.on_sync(run0 + 11 * T, 11)
        assert len(steps) - before == at_11


def test_coasted_cycles_are_counted_by_the_counter() -> None:
    clock, steps = _counted()
    t = 1_000_000_000
    for k in range(10):
        clock.on_sync(t + k * T, k)
    clock.free_run(t + 9 * T + 36 * T // 10)  # the controller coasted cycles 10..12: three free-run
    clock.on_sync(t + 13 * T + 4 * T // 10, 13)  # SYNC 13, 0.4 periods late
    assert len(steps) == 13


@given(st.integers(0, 255), st.integers(5, 250))
def test_a_counter_that_disagrees_with_the_stamps_is_not_taken(start: int, jump: int) -> None:
    """A new controller (or a counter reset) one period after the last SYNC: one period, whatever its counter."""
    clock, steps = _counted()
    t = 1_000_000_000
    for k in range(5):
        clock.on_sync(t + k * T, (start + k) % 256)
    clock.on_sync(t + 5 * T, (start + 4 + jump) % 256)
    assert len(steps) == 5


def test_the_counter_wraps_and_long_silences_count_by_the_stamps() -> None:
    clock, steps = _counted()
    t = 1_000_000_000
    for k in range(250, 260):  # across the wrap: 250..255, 0..3
        clock.on_sync(t + k * T, k % 256)
    assert len(steps) == 9
    clock.on_sync(t + (259 + 300) * T, (259 + 300) % 256)  # 300 periods of silence (no free-run asked)
    assert len(steps) == 9 + 300


@given(st.integers(1, 99), st.lists(st.integers(0, 45), min_size=5, max_size=100))
def test_a_paced_plant_takes_one_period_per_cycle_whatever_the_warm_ups_grid(offset_pct: int, late_pct: list[int]) -> None:
    """The run's grid ``offset_pct`` % of a period after the warm-up's, each SYNC up to 45 % late:
    exactly one period per SYNC, whatever the phase the warm-up set."""
    clock, steps = _counted()
    t = 1_000_000_000
    warm = SyncClock.PHASE_SYNCS
    for k in range(warm):
        clock.on_sync(t + k * T, 0)
    run0 = t + warm * T + offset_pct * T // 100
    clock.on_sync(run0, 1)
    for j, late in enumerate(late_pct, start=1):
        before = len(steps)
        clock.on_sync(run0 + j * T + late * T // 100, (1 + j) % 256)
        assert len(steps) - before == 1


def test_a_sync_whose_write_was_delayed_more_than_a_period_keeps_the_plant_on_the_controllers_grid() -> None:
    """SYNC 10's write came 1.44 periods after its deadline (the controller preempted after its
    lateness check): the drive free-ran a period meanwhile, and the plant stays on the controller's
    grid (rounding the 2.44 periods to SYNC 11 put it a period ahead from there on)."""
    clock, steps = _counted()
    t = 1_000_000_000
    for k in range(10):
        clock.on_sync(t + k * T, k)
    clock.free_run(t + 9 * T + 16 * T // 10)
    clock.on_sync(t + 10 * T + 144 * T // 100, 10)
    assert len(steps) == 10
    for k in range(11, 20):
        clock.on_sync(t + k * T, k)
        assert len(steps) == k


def test_a_sync_sent_late_is_placed_off_the_grid_by_its_lateness() -> None:
    """Paced SYNCs with a few µs of jitter, one 0.7 periods late: the late one's offset is its lateness over
    the earliest SYNCs', the others' a few µs; the plant takes one period per SYNC all the same."""
    clock, steps = _counted()
    t = 1_000_000_000
    jitter = [3_000, 11_000, 0, 7_000, 5_000, 2_000, 9_000, 4_000]
    offsets = []
    for k in range(40):
        late = 7 * T // 10 if k == 20 else 0
        clock.on_sync(t + k * T + 100_000 + jitter[k % 8] + late, k % 256)
        offsets.append(clock.offset_ns)
    assert len(steps) == 39
    assert offsets[20] == 7 * T // 10 + jitter[20 % 8]  # over the earliest (jitter 0) SYNC's time
    assert all(o <= 11_000 for k, o in enumerate(offsets) if k != 20)
    assert offsets[21] == jitter[21 % 8]  # the next one on time again


def test_a_lasting_shift_of_the_syncs_is_the_grids_after_a_block() -> None:
    """The path's delay grows by 0.3 periods for good (a startup's first interval, a slower route): it is an
    offset until a block of ANCHOR_SYNCS has seen it, then the grid's."""
    clock, steps = _counted()
    t = 1_000_000_000
    n = SyncClock.ANCHOR_SYNCS
    for k in range(n):
        clock.on_sync(t + k * T, k % 256)
    assert clock.offset_ns == 0
    offsets = []
    for k in range(n, 4 * n):
        clock.on_sync(t + k * T + 3 * T // 10, k % 256)
        offsets.append(clock.offset_ns)
    assert offsets[0] == 3 * T // 10
    assert offsets[-1] == 0 and offsets.count(3 * T // 10) <= 2 * n  # re-anchored within two blocks
    assert len(steps) == 4 * n - 1


def test_without_a_counter_a_sync_under_three_quarters_late_is_placed_and_a_later_one_is_the_next_periods() -> None:
    clock, steps = _clock()  # no counter: the stamps alone
    t = 1_000_000_000
    for k in range(10):
        clock.on_sync(t + k * T + (4 * T // 10 if k == 7 else 0))
        assert clock.offset_ns == (4 * T // 10 if k == 7 else 0)
    assert len(steps) == 9
    clock.on_sync(t + 10 * T + 8 * T // 10)  # 0.8 periods late: taken for the next period's, early
    assert len(steps) == 11 and clock.offset_ns == 0


def test_a_sync_more_than_a_period_late_is_placed_a_period_late_at_most() -> None:
    t = 1_000_000_000
    paced, _ = _counted()
    for k in range(10):
        paced.on_sync(t + k * T, k)
    paced.on_sync(t + 10 * T + 14 * T // 10, 10)  # its write delayed 1.4 periods (preempted after the check)
    assert paced.offset_ns == T
