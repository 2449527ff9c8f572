"""Fault handling: a full disk stops the flight log with a fault while control continues.

``--log /dev/full``: every write fails with ENOSPC, as on a full file system.
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path
from typing import Any

import pytest
import zenoh

from spray_hil.runtime.rig import Child, RELAXED_HIL, config_with_hil, free_port, last_json, start_drives, wait_until

from e2e_rig import CLI, LongRun, ROOT, lockstep_drives, run_argv
from spray_hil.runtime.telemetry import zenoh_config
from spray_hil.state import fault_from_json_dict

pytestmark = pytest.mark.skipif(not Path("/dev/full").exists(), reason="/dev/full not available")


def test_realtime_run_on_a_full_disk_completes_its_duration(
    hub: tuple[Child, int], children: list[Child], tmp_path: Path,
) -> None:
    _, port = hub
    cfg = config_with_hil("asr", out_dir=tmp_path, hil=RELAXED_HIL)  # a shared CI machine may stall a process for tens of ms
    drives = start_drives(port, "realtime", config=cfg)
    children.append(drives)
    run = subprocess.run(run_argv(cfg, port, "realtime", 2.0, "--log", "/dev/full",
                                  "--telemetry-port", str(free_port())),
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    _, drive_out, _ = drives.stop()
    summary = last_json(run.stdout)
    assert run.returncode == 0, (summary.get("fault"), run.stderr[-2000:])
    assert summary["fault"] == ""
    assert "No space left" in summary["recorder_failed"]
    timing = summary["timing"]
    assert timing["cycles"] + timing["overruns"] == 1000  # the whole duration was controlled
    for key in ("rms_position_error_m", "final_position_error_m", "peak_voltage_v"):
        assert math.isfinite(summary[key])
    assert summary["final_position_error_m"] < summary["max_position_error_m"]  # it steered
    assert summary["telemetry"]["faults_published"] == 1  # the recorder fault, published live
    assert last_json(drive_out)["syncs"] == timing["cycles"] + timing["startup_syncs"]


def _status_once_faulted(endpoint: str) -> dict[str, Any]:
    """Ask the status queryable until it reports a fault and a state (a late viewer's view)."""
    with zenoh.open(zenoh_config(connect=(endpoint,))) as session:
        def ask() -> dict[str, Any] | None:
            for reply in session.get("spray_hil/asr-01/status", timeout=2.0):
                if reply.ok is not None:
                    value = json.loads(reply.ok.payload.to_bytes())
                    if value["last_fault"] is not None and value["latest"] is not None:
                        return dict(value)
            return None
        return wait_until(ask, 60, "a status reply with the recorder's fault", poll_s=0.2)


def test_recorder_failure_is_a_live_fault_and_the_state_keeps_flowing(
    hub: tuple[Child, int], children: list[Child], tmp_path: Path,
) -> None:
    _, port = hub
    cfg = lockstep_drives(port, children, tmp_path)
    zport = free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    with LongRun(run_argv(cfg, port, "lockstep", 600, "--log", "/dev/full", "--telemetry-port", str(zport))) as run:
        run.wait_listening(zport)
        reply = _status_once_faulted(endpoint)
        states = subprocess.run([*CLI, "telemetry", "--json", "--count", "10", "--connect", endpoint,
                                 "--timeout", "60"], capture_output=True, text=True, timeout=120, cwd=ROOT)
        code, out, err = run.finish()
    assert states.returncode == 0, states.stderr
    fault = fault_from_json_dict(reply["last_fault"])
    assert (fault.source, fault.code) == ("recorder", "recorder_failed")
    assert "No space left" in fault.reason
    # control went on after the failure: cycles beyond those of the status reply, no safe stop
    cycles = [json.loads(line)["cycle"] for line in states.stdout.splitlines()]
    assert len(cycles) == 10 and min(cycles) >= reply["latest"]["cycle"]
    assert all(not json.loads(line)["safe_state"] for line in states.stdout.splitlines())
    summary = last_json(out)
    assert code == 0, err[-2000:]
    assert summary["fault"] == "" and "No space left" in summary["recorder_failed"]
    assert summary["timing"]["cycles"] > max(cycles)
