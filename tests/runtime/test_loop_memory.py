"""A shift-long run in bounded memory: the loop's buffers do not grow with the cycle count,
its streamed metrics equal the exact ones on a short run, and a run until stopped ends where
the trajectory does (rows) or when asked.

In process: real python-can virtual buses and the virtual drives, in lockstep.
"""

from __future__ import annotations

import math
import threading
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from spray_hil.config import Config, ScenarioName, load_config_file
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.metrics import compute_metrics, path_errors
from spray_hil.runtime.loop import UNTIL_STOPPED, ControlLoop, LoopResult
from spray_hil.runtime.rig import config_with_hil
from spray_hil.trajectories import end_time_s, make_trajectory
from spray_hil.virtual_bus.drive_sim import VirtualDrives

SUMMED = {"rms_position_error_m", "rms_path_error_m", "rms_heading_error_rad", "control_total_variation_v_per_s"}


def _cfg(tmp_path: Path, window_s: float = 60.0, **scenario: object) -> Config:
    cfg = load_config_file(config_with_hil("asr", out_dir=tmp_path, hil={"loop": {
        "time_mode": "lockstep", "startup_timeout_s": 0.5, "lockstep_feedback_timeout_s": 0.5,
        "trace_window_s": window_s}}))
    if scenario:
        cfg = cfg.model_copy(update={"scenario": cfg.scenario.model_copy(update=scenario)})
    return cfg


def _run(cfg: Config, scenario: ScenarioName, duration_s: float, on_cycle=None, loop_out: list | None = None) -> LoopResult:
    channel = f"mem-{uuid.uuid4().hex}"
    sim = VirtualDrives(can.Bus(interface="virtual", channel=channel), cfg, scenario, cfg.hil.protocol,
                        cfg.hil.drive_logic, "lockstep")
    thread = threading.Thread(target=sim.serve, daemon=True)
    thread.start()
    try:
        with CanDrivePair(can.Bus(interface="virtual", channel=channel), cfg.hil.protocol) as pair:
            loop = ControlLoop(cfg, cfg.hil, scenario, pair, duration_s=duration_s, install_signal_handlers=False,
                               on_cycle=None if on_cycle is None else (lambda k, out: on_cycle(loop, k)))
            if loop_out is not None:
                loop_out.append(loop)
            return loop.run()
    finally:
        sim.close()
        thread.join(5)


def test_streamed_metrics_equal_the_exact_ones_on_a_short_run(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    res = _run(cfg, "curve", 1.0)
    n = round(1.0 * cfg.controller.rate_hz)
    assert res.cycles == n and res.trace.t_s.size == n  # the window holds a run shorter than it
    traj = make_trajectory("curve", cfg.scenario)
    exact = compute_metrics(path_errors(res.trace, traj), cfg.scenario.settle_tolerance_m)
    assert np.array_equal(res.trace.path_error_m, path_errors(res.trace, traj).path_error_m)
    assert res.metrics.keys() == exact.keys()
    for key, want in exact.items():
        if key in SUMMED:
            assert res.metrics[key] == pytest.approx(want, rel=1e-9, abs=0.0), key
        else:
            assert res.metrics[key] == want, key  # exact (None stays None)
    for name in ("jitter_us", "latency_us", "compute_us"):
        assert set(res.timing[name]) == {"p50", "p99", "max"}
    assert res.timing["latency_us"]["p50"] <= res.timing["latency_us"]["p99"] <= res.timing["latency_us"]["max"]


def _rss_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS in /proc/self/status")


def test_the_loop_buffers_do_not_grow_with_the_cycle_count(tmp_path: Path) -> None:
    """Structural: what the loop holds is fixed at its start; RSS, with a generous margin, agrees."""
    cfg = _cfg(tmp_path, window_s=1.0)
    seen: dict[int, tuple[int, int]] = {}
    marks = (1000, 3000, 9000)

    def watch(loop: ControlLoop, k: int) -> None:
        if k in marks:
            seen[k] = (loop.buffer_bytes(), _rss_bytes())
        if k == marks[-1]:
            loop.request_stop("enough")

    res = _run(cfg, "circle", UNTIL_STOPPED, on_cycle=watch)
    assert res.stopped_by_signal == "enough" and res.fault == "" and res.cycles == marks[-1] + 1
    sizes = {seen[k][0] for k in marks}
    assert len(sizes) == 1, seen
    # the 1 s window (501 rows of 16 floats), 3 histograms, the metric blocks: well under 1 MB
    assert sizes.pop() < 1_000_000
    assert res.trace.t_s.size == round(cfg.hil.loop.trace_window_s * cfg.controller.rate_hz) + 1
    assert res.trace.t_s[-1] == pytest.approx(marks[-1] * cfg.controller.period_ns * 1e-9)
    assert seen[marks[-1]][1] - seen[marks[0]][1] < 20 * 2**20, seen  # RSS: 8000 more cycles, < 20 MiB more


def test_a_run_until_stopped_on_rows_ends_with_the_last_row(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, rows_count=1, rows_length_m=0.15)
    end_s = end_time_s(make_trajectory("rows", cfg.scenario))
    assert end_s is not None and 0.5 < end_s < 2.0
    res = _run(cfg, "rows", UNTIL_STOPPED)
    assert res.fault == "" and res.stopped_by_signal == ""
    assert res.cycles == math.ceil(end_s * cfg.controller.rate_hz) + 1
    assert res.trace.t_s[-1] >= end_s


def test_only_rows_has_an_end(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    assert [end_time_s(make_trajectory(s, cfg.scenario)) is None for s in ("straight", "circle", "curve", "rows")] \
        == [True, True, True, False]
