"""Test lanes and parallel groups, in one place.

- ``processes``: the test starts child processes (hub, drives, controller, viewers, writers).
  ``make test-fast`` runs everything else that is quick (``-m "not processes and not slow"``): the
  pure and in-process tests, without the long grids, fuzzers and kernel matrices (``slow``).
- ``realtime``: the test runs a real-time rig whose timing limits (a drive silent for 1.5
  heartbeat periods, a stall of 250 ms) a heavy test on the other core could break. ``make test``
  runs everything else on two pytest-xdist workers, then these alone, one after another.

Every rig takes its ports from the kernel (port 0) or from a just-freed one, so tests do not
collide across workers.
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

_TESTS = Path(__file__).resolve().parent

# A suite started in the background (`make test &`, a CI runner's job) inherits SIGINT ignored, as
# POSIX shells start background jobs, and hands that on to every child: the CLIs the tests stop
# with SIGINT (Ctrl-C) would then never see it. The tests' own process puts Python's handler back,
# so its children start with the default disposition, as from a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# whole modules that start processes
_PROCESS_MODULES = {
    "runtime/test_hil.py",
    "drivers/test_cycle_lane.py",
    "runtime/test_rig.py",
    "bench/test_flood.py",
    "safety/test_safety_watchdog.py",
    "safety/test_safety_wrap.py",
}
_PROCESS_FOLDERS = {"telemetry_e2e"}
# single tests that start processes in otherwise in-process modules
_PROCESS_TESTS = {
    "runtime/test_telemetry.py": {
        "test_cli_exits_cleanly_on_ctrl_c", "test_cli_times_out_with_a_clear_message",
        "test_status_and_config_queryables_answer", "test_stuck_subscriber_does_not_block_the_publisher",
        "test_subscribe_example_script_prints_states", "test_subscriber_process_receives_states_that_validate",
    },
    "runtime/test_recorder.py": {"test_sigkilled_writer_leaves_a_readable_prefix"},
    "virtual_bus/test_hub.py": {
        "test_child_processes_exchange_frames_through_the_hub",
        "test_hub_process_ready_line_live_query_stats_file_and_clean_sigterm",
        "test_hub_process_rejects_a_bad_fault_script", "test_hub_process_reports_a_busy_port",
    },
    "safety/test_safety_malformed.py": {"test_malformed_frames_through_the_hub_to_the_drive_process"},
    "safety/test_safety_supervise.py": {
        "test_killed_and_restarted_hub_reconnects_without_motion_until_reenabled",
        "test_silent_or_restarted_drive_endpoint_is_detected_and_motion_resumes_only_on_request",
    },
    "cli/test_cli.py": {"test_module_entry_point_runs_in_a_child"},
}
# in-process but long (seconds each: grids against scikit-fuzzy, the compiled kernel against the
# Python loop on every law × scenario × config, fuzzers, real-time waits): the full suite only
_SLOW_MODULES = {
    "spray_hil/test_fuzzy_skfuzzy.py",
    "spray_hil/test_offline_kernel.py",
    "safety/test_safety_fuzz.py",
    "runtime/test_loop_memory.py",
    "drivers/test_cia402_driver.py",
}
_SLOW_TESTS = {
    "runtime/test_foxglove.py": {"test_realtime_log_times_are_the_wall_clock"},
    "drivers/test_can_drive.py": {"test_heartbeat_timeout_follows_the_configured_period"},
    "runtime/test_recorder.py": {
        "test_recover_reads_every_prefix_to_its_last_complete_message", "test_truncated_prefixes_read_cleanly",
        "test_sigkilled_controller_still_gets_a_complete_file", "test_sigkilled_process_group_leaves_a_prefix_that_recovers",
    },
    "spray_hil/test_config.py": {
        "test_sim_refuses_a_bad_hil_section_exactly_as_run", "test_command_line_overrides_name_the_option",
        "test_an_empty_config_file_fails_the_command",
    },
    "study/test_montecarlo.py": {"test_dask_cluster_gives_the_same_result_as_the_local_run"},
    "spray_hil/test_controller_kernel.py": {"test_compiled_controller_equals_the_python_controller"},
}
# real-time rigs: run alone, after the parallel part
_REALTIME_MODULES = {
    "runtime/test_hil.py",
    "drivers/test_cycle_lane.py",
    "safety/test_safety_watchdog.py",
    "safety/test_safety_supervise.py",
    "telemetry_e2e/test_e2e_disk_full.py",
}
_REALTIME_TESTS = {
    "runtime/test_cia402_rig.py": {"test_a_silent_drive_in_real_time_is_a_safe_stop_that_names_it"},
    "bench/test_flood.py": {"test_bench_hil_with_a_flood_reports_the_flood_beside_the_loop"},
}


def pytest_configure(config: pytest.Config) -> None:
    """Build (or load) the HIL loop's compiled controller cycle (and plain real-time cycle) once, in the main process, before any
    worker or child process starts: on a fresh clone numba's cache is empty, and every controller
    process started before it is written would compile it again (seconds each, on a loaded machine)."""
    if hasattr(config, "workerinput"):  # an xdist worker: the main process has done it
        return
    from spray_hil.controller_kernel import compiled_controller_cycle
    from spray_hil.cycle_kernel import compiled_lane_cycle

    compiled_controller_cycle()
    compiled_lane_cycle()  # the real-time loop's plain cycle, likewise


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        rel = item.path.resolve().relative_to(_TESTS).as_posix()
        name = item.originalname if isinstance(item, pytest.Function) else item.name
        if rel in _PROCESS_MODULES or rel.split("/")[0] in _PROCESS_FOLDERS or name in _PROCESS_TESTS.get(rel, ()):
            item.add_marker(pytest.mark.processes)
        if rel in _REALTIME_MODULES or name in _REALTIME_TESTS.get(rel, ()):
            item.add_marker(pytest.mark.realtime)
        if rel in _SLOW_MODULES or name in _SLOW_TESTS.get(rel, ()):
            item.add_marker(pytest.mark.slow)
