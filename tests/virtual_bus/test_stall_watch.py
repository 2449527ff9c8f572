"""StallWatch: the latest SYNC's lateness and what the process did meanwhile, on injected clocks."""

from __future__ import annotations

import gc

import pytest

from spray_hil.virtual_bus.stall_watch import StallWatch

PERIOD = 2_000_000  # 500 Hz


class _Clock:
    def __init__(self) -> None:
        self.t = 0

    def __call__(self) -> int:
        return self.t


def _watch() -> tuple[StallWatch, _Clock, _Clock]:
    cpu, wall = _Clock(), _Clock()
    return StallWatch(cpu_ns=cpu, clock_ns=wall, watch_gc=False), cpu, wall


def _on_time(w: StallWatch, cpu: _Clock, k: int, cpu_per_period: int = 300_000) -> None:
    cpu.t += cpu_per_period
    w.on_sync(k * PERIOD + 50_000, k * PERIOD)


def test_a_late_sync_while_the_cpu_clock_stood_still_is_not_running() -> None:
    w, cpu, _ = _watch()
    for k in range(10):
        _on_time(w, cpu, k)
    cpu.t += 300_000  # a normal period's work, then 25 ms of nothing
    w.on_sync(10 * PERIOD + 25_000_000, 10 * PERIOD)
    s = w.summary(PERIOD)
    assert s["worst_sync_lag_us"] == 25_000.0
    assert s["gap_us"] == pytest.approx((PERIOD + 25_000_000 - 50_000) / 1e3)
    assert s["gap_cpu_us"] == 300.0 and s["gap_gc_us"] == 0.0
    assert s["verdict"] == "not running"


def test_a_late_sync_while_the_process_burnt_cpu_is_busy() -> None:
    w, cpu, _ = _watch()
    for k in range(10):
        _on_time(w, cpu, k)
    cpu.t += 24_000_000
    w.on_sync(10 * PERIOD + 25_000_000, 10 * PERIOD)
    assert w.verdict(PERIOD) == "busy"
    # a later, smaller lateness does not replace the worst one
    cpu.t += 300_000
    w.on_sync(11 * PERIOD + 2_000_000, 11 * PERIOD)
    assert w.worst_lag_ns == 25_000_000 and w.worst_gap_cpu_ns == 24_000_000


def test_a_late_sync_across_a_collection_is_garbage() -> None:
    w, cpu, wall = _watch()
    for k in range(10):
        _on_time(w, cpu, k)
    wall.t = 100
    w.on_gc("start")
    wall.t = 100 + 20_000_000
    w.on_gc("stop")
    cpu.t += 20_300_000
    w.on_sync(10 * PERIOD + 21_000_000, 10 * PERIOD)
    s = w.summary(PERIOD)
    assert s["gap_gc_us"] == 20_000.0 and s["verdict"] == "collecting garbage"
    assert s["gc"] == {"collections": 1, "total_us": 20_000.0, "max_us": 20_000.0}


def test_lateness_under_half_a_period_is_none() -> None:
    w, cpu, _ = _watch()
    for k in range(10):
        _on_time(w, cpu, k)
    w.on_sync(10 * PERIOD + PERIOD // 2 - 1, 10 * PERIOD)
    assert w.verdict(PERIOD) == "none"


def test_the_first_sync_has_no_gap_to_judge() -> None:
    w, _, _ = _watch()
    w.on_sync(30_000_000, 0)
    assert w.worst_lag_ns == 0 and w.verdict(PERIOD) == "none"


def test_real_collections_are_counted_from_the_first_sync_until_closed_and_close_is_safe_twice() -> None:
    w = StallWatch()
    gc.collect()  # start-up's: not the run's
    assert w.gc_collections == 0
    w.on_sync(1_000, 0)
    gc.collect()
    seen = w.gc_collections
    assert seen >= 1 and w.gc_total_ns > 0 and w.gc_max_ns > 0
    w.close()
    gc.collect()
    assert w.gc_collections == seen
    w.close()


def test_a_watch_nobody_closed_is_not_kept_alive_by_the_collector() -> None:
    import weakref

    w = StallWatch()
    ref, callback = weakref.ref(w), w._callback
    del w
    gc.collect()
    assert ref() is None
    gc.collect()  # its callback, still listed, finds no watch and does nothing
    gc.callbacks.remove(callback)
