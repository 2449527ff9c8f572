"""Real-time process settings: applied where the OS permits, reported with the reason where not.

Each case runs in a child process, since the settings are the process's own.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys

import pytest

pytestmark = pytest.mark.processes

PROBE = """
import json, os, gc, sys
import numpy  # loads OpenBLAS: its thread pool is there to be limited
from threadpoolctl import threadpool_info
from spray_hil.hil_config import RealtimeConfig
from spray_hil.runtime.realtime import apply_realtime
cfg = RealtimeConfig.model_validate_json(sys.argv[1])
report = apply_realtime(cfg)
print(json.dumps({**report.as_dict(), "policy": os.sched_getscheduler(0),
                  "affinity": sorted(os.sched_getaffinity(0)), "gc_enabled": gc.isenabled(),
                  "frozen": gc.get_freeze_count(),
                  "blas": sorted({p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"})}))
"""


def _probe(cfg: dict[str, object], drop_caps: bool = False) -> dict[str, object]:
    argv = [sys.executable, "-c", PROBE, json.dumps(cfg)]
    if drop_caps:
        # what a controller started without CAP_SYS_NICE / CAP_IPC_LOCK gets (e.g. on the robot
        # without an rtprio limit), with a small memlock limit as distributions ship it
        argv = ["capsh", "--drop=cap_sys_nice,cap_ipc_lock", "--", "-c",
                "ulimit -l 64; exec " + " ".join(shlex.quote(a) for a in argv)]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    result: dict[str, object] = json.loads(out.stdout)
    return result


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root (or CAP_SYS_NICE) to be granted SCHED_FIFO")
def test_settings_are_applied_where_permitted() -> None:
    r = _probe({"priority": 10, "cpus": [0], "lock_memory": True, "gc": "freeze"})
    assert r["policy"] == os.SCHED_FIFO
    assert r["affinity"] == [0]
    assert r["refused"] == {}
    assert set(r["applied"]) == {"sched", "cpus", "mlockall", "gc", "blas_threads"}  # type: ignore[arg-type]
    assert r["frozen"] > 0 and r["gc_enabled"]
    assert r["blas"] == [1]  # the default: numpy's OpenBLAS pool down to one thread


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("capsh") is None,
                    reason="needs root and capsh (libcap2-bin) to start the probe without the capabilities")
def test_refused_settings_are_reported_with_the_reason_and_the_process_runs_on() -> None:
    r = _probe({"priority": 50, "lock_memory": True, "gc": "disable", "blas_threads": 0}, drop_caps=True)
    refused = r["refused"]
    assert isinstance(refused, dict)
    assert "sched" in refused and "Operation not permitted" in refused["sched"]
    assert "mlockall" in refused
    assert r["policy"] == os.SCHED_OTHER
    assert r["applied"] == {"gc": "disabled"}
    assert r["gc_enabled"] is False


def test_an_impossible_affinity_is_refused_not_fatal() -> None:
    r = _probe({"priority": 0, "cpus": [4095], "lock_memory": False, "gc": "default", "blas_threads": 0})
    assert "cpus" in r["refused"]  # type: ignore[operator]
    assert r["applied"] == {}


def test_off_means_untouched() -> None:
    r = _probe({"enabled": False, "priority": 50})
    assert r["applied"] == {"realtime": "off"} and r["policy"] == os.SCHED_OTHER
    assert r["blas"] == [os.cpu_count()] or os.cpu_count() == 1  # OpenBLAS's own default: a thread per core


def test_blas_threads_limits_the_native_thread_pools() -> None:
    r = _probe({"priority": 0, "lock_memory": False, "gc": "default", "blas_threads": 1})
    assert r["blas"] == [1] and r["refused"] == {}
    assert str(r["applied"]["blas_threads"]).startswith("1 (")  # type: ignore[index]
    assert _probe({"priority": 0, "lock_memory": False, "gc": "default", "blas_threads": 0})["applied"] == {}
