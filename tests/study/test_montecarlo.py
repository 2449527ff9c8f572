"""The Monte-Carlo study: reproducible draws, the same result on any engine, failures judged as documented."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from spray_hil.config import load_builtin_config
from spray_hil.study import FailureRules, StudyError, StudyRanges, draw_sample, run_study
from spray_hil.study.runs import longest_run_s, run_sample
from spray_hil.study.sampling import MOTOR_FIELDS, sampled_plant

KINDS = ("ssmc", "smc", "fuzzy", "pid")


def test_a_sample_depends_only_on_seed_and_index() -> None:
    ranges = StudyRanges()
    assert draw_sample(5, 17, ranges) == draw_sample(5, 17, ranges)
    assert draw_sample(5, 17, ranges) != draw_sample(5, 18, ranges)
    assert draw_sample(5, 17, ranges) != draw_sample(6, 17, ranges)


def test_draws_stay_in_the_documented_ranges_and_wheels_differ() -> None:
    ranges = StudyRanges()
    samples = [draw_sample(1, i, ranges) for i in range(300)]
    motors = np.array([s.motor_factors for s in samples])  # (n, 2, fields)
    assert motors.min() >= 0.8 and motors.max() <= 1.2 and motors.min() < 0.82 and motors.max() > 1.18
    assert not np.array_equal(motors[:, 0], motors[:, 1])  # left and right drawn independently
    assert abs(np.corrcoef(motors[:, 0, 0], motors[:, 1, 0])[0, 1]) < 0.2
    fills = np.array([s.tank_fill for s in samples])
    assert fills.min() >= 0.0 and fills.max() <= 1.0
    assert all(0.8 <= s.body_mass_factor <= 1.2 and 0.0 <= s.soil_factor <= 2.0 for s in samples)
    assert len({s.disturbance_seed for s in samples}) == len(samples)


def test_the_plant_varies_the_controller_does_not() -> None:
    cfg = load_builtin_config("asr")
    s = draw_sample(3, 0, StudyRanges())
    plant_cfg, dist, (left, right) = sampled_plant(cfg, "straight", s)
    for name, f_l, f_r in zip(MOTOR_FIELDS, *s.motor_factors):
        assert getattr(left, name) == getattr(cfg.motor, name) * f_l
        assert getattr(right, name) == getattr(cfg.motor, name) * f_r
    assert plant_cfg.robot.body_mass_kg == cfg.robot.body_mass_kg * s.body_mass_factor
    assert plant_cfg.robot.tank is not None and cfg.robot.tank is not None
    assert plant_cfg.robot.tank.initial_l == cfg.robot.tank.capacity_l * s.tank_fill
    assert dist.rough_soil_std_n_m == cfg.disturbance_for("straight").rough_soil_std_n_m * s.soil_factor
    assert cfg.robot.body_mass_kg == 40.0  # the nominal config is untouched


def test_motor_draws_change_the_run() -> None:
    cfg = load_builtin_config("paper")
    a = run_sample(cfg, "straight", "ssmc", draw_sample(1, 0, StudyRanges()), duration_s=1.0)
    b = run_sample(cfg, "straight", "ssmc", draw_sample(1, 1, StudyRanges()), duration_s=1.0)
    assert a.rms_position_error_m != b.rms_position_error_m
    again = run_sample(cfg, "straight", "ssmc", draw_sample(1, 0, StudyRanges()), duration_s=1.0)
    assert again == a


def test_longest_run() -> None:
    flags = np.array([0, 1, 1, 0, 1, 1, 1, 0, 1], bool)
    assert longest_run_s(flags, 0.5) == 1.5
    assert longest_run_s(np.zeros(4, bool), 0.5) == 0.0
    assert longest_run_s(np.ones(4, bool), 0.25) == 1.0


def test_failures_are_judged_as_documented() -> None:
    cfg = load_builtin_config("asr")
    s = draw_sample(1, 0, StudyRanges())
    # from P(0) the geared robot needs > 1.85 s to reach the line: 1 s never settles; accelerating holds the limit
    short = run_sample(cfg, "straight", "ssmc", s, FailureRules(current_hold_s=0.05), duration_s=1.0)
    assert "never settles" in short.failures
    assert short.current_limit_held_s > 0.05 and "current limit held" in short.failures
    assert short.settling_time_s == float("inf")
    full = run_sample(cfg, "straight", "ssmc", s)
    assert full.failures == () and not full.failed


def test_summary_quantiles_and_failure_rate() -> None:
    cfg = load_builtin_config("paper")
    r = run_study(cfg, "straight", 6, 11, ("ssmc", "pid"), workers=1, duration_s=0.2)
    assert [o.index for o in r.outcomes] == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    for kind in ("ssmc", "pid"):
        s = r.summaries[kind]
        rms = sorted(o.rms_position_error_m for o in r.outcomes if o.controller == kind)
        assert s["rms_position_error_m"]["max"] == rms[-1]
        assert s["rms_position_error_m"]["p50"] == pytest.approx((rms[2] + rms[3]) / 2)
        # 0.2 s is too short to settle from P(0) (1 m from the line at 24 V): every run fails, every settling quantile is "never"
        assert s["failure_rate"] == 1.0 and s["failures"]["never settles"] == 6
        assert s["settling_time_s"]["p50"] == float("inf")


def test_chunking_does_not_change_the_result() -> None:
    cfg = load_builtin_config("paper")
    a = run_study(cfg, "circle", 5, 2, KINDS, workers=1, duration_s=1.0, chunk_size=1)
    b = run_study(cfg, "circle", 5, 2, KINDS, workers=1, duration_s=1.0, chunk_size=4)
    assert a.outcomes == b.outcomes and a.summaries == b.summaries


@pytest.mark.processes
def test_process_pool_gives_the_same_result_as_one_process() -> None:
    cfg = load_builtin_config("paper")
    one = run_study(cfg, "curve", 6, 9, KINDS, workers=1, duration_s=1.0)
    pool = run_study(cfg, "curve", 6, 9, KINDS, workers=2, duration_s=1.0, chunk_size=2)
    assert pool.engine == "local, 2 processes"
    assert pool.outcomes == one.outcomes and pool.summaries == one.summaries


def test_dask_cluster_gives_the_same_result_as_the_local_run() -> None:
    distributed = pytest.importorskip("distributed", reason="the optional extra 'dask' is not installed")
    cfg = load_builtin_config("paper")
    local = run_study(cfg, "circle", 6, 4, KINDS, workers=1, duration_s=1.0)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1", dashboard_address=None,
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = run_study(cfg, "circle", 6, 4, KINDS, scheduler=cluster.scheduler_address, duration_s=1.0, chunk_size=2)
    assert remote.engine.startswith("dask tcp://127.0.0.1:")
    assert remote.outcomes == local.outcomes and remote.summaries == local.summaries


def test_bad_scheduler_address_is_one_error() -> None:
    with pytest.raises(StudyError, match="expected tcp://HOST:PORT"):
        run_study(load_builtin_config("paper"), "circle", 1, 1, ("ssmc",), scheduler="http://x")


@pytest.mark.processes
def test_cli_json_is_one_object_per_controller(tmp_path) -> None:  # type: ignore[no-untyped-def]
    cmd = [sys.executable, "-m", "spray_hil.cli", "montecarlo", "--config", "paper", "--scenario", "straight",
           "--samples", "3", "--workers", "1", "--duration", "2", "--controllers", "ssmc", "pid", "--json",
           "--out", str(tmp_path)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=True).stdout
    lines = [json.loads(line) for line in out.splitlines()]
    assert [d["controller"] for d in lines] == ["ssmc", "pid"]
    assert all(d["samples"] == 3 and set(d["rms_position_error_m"]) == {"p50", "p95", "max"} for d in lines)
    assert (tmp_path / "montecarlo_paper-asr_straight_cdf.png").stat().st_size > 0
    doc = json.loads((tmp_path / "montecarlo_paper-asr_straight.json").read_text())
    assert len(doc["runs"]) == 6 and len(doc["samples_drawn"]) == 3
    bad = subprocess.run([*cmd[:-3], "--scheduler", "nowhere"], capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and bad.stderr.strip() == "spray-hil montecarlo: error: --scheduler: expected tcp://HOST:PORT, got 'nowhere'"
