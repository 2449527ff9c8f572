"""What the benchmarks read from /proc: the machine's own ticks, and shares computed from two readings."""

from __future__ import annotations

import os
import time

from spray_hil.bench.procfs import cpu_s, machine_percent, machine_ticks


def test_machine_ticks_grow_with_time_and_steal_is_a_share_of_them() -> None:
    before = machine_ticks()
    assert before is not None
    steal, total = before
    assert 0 <= steal <= total
    time.sleep(0.3)  # ≥ some ticks on any clock rate (100 Hz: ≈ 60 on two CPUs)
    after = machine_ticks()
    assert after is not None and after[1] > before[1] and after[0] >= before[0]
    share = machine_percent(before, after)["steal_percent"]
    assert share is not None and 0.0 <= share <= 100.0


def test_machine_percent_of_readings_it_cannot_compare_is_none() -> None:
    assert machine_percent(None, (1, 100)) == {"steal_percent": None}
    assert machine_percent((1, 100), (1, 100)) == {"steal_percent": None}
    assert machine_percent((1, 100), (6, 200)) == {"steal_percent": 5.0}


def test_cpu_of_this_process_is_read_and_of_a_gone_one_is_none() -> None:
    assert (cpu_s(os.getpid()) or 0.0) > 0.0
    assert cpu_s(2**22 + 12345) is None  # above the kernel's pid range
