"""The rig's children: readiness, output collection, stopping with a signal then a kill; merged configs."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import pytest
import yaml

from spray_hil.errors import BusError, ConfigError, TimeoutError_
from spray_hil.runtime import rig

READY_THEN_JSON = ("import json, signal, sys, time\n"
                   "signal.signal(signal.SIGTERM, lambda *_: (print(json.dumps({'stopped': True})), sys.exit(0)))\n"
                   "print('noise'); print('thing ready port=4711', flush=True)\n"
                   "while True: time.sleep(0.01)\n")
IGNORES_TERM = ("import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
                "print('ready', flush=True)\nwhile True: time.sleep(0.01)\n")


def test_child_waits_for_its_ready_line_and_stops_with_its_summary() -> None:
    with rig.Child([sys.executable, "-c", READY_THEN_JSON], "thing ready", name="thing") as child:
        assert child.ready_line == "thing ready port=4711"
        assert rig.parse_hub_port(child.ready_line) == 4711
        done = child.stop()
        assert done.returncode == 0 and rig.last_json(done.stdout) == {"stopped": True}
        assert child.stop() == done  # safe twice


def test_a_child_that_ignores_sigterm_is_killed_after_the_timeout() -> None:
    child = rig.Child([sys.executable, "-c", IGNORES_TERM], "ready")
    done = child.stop(signal.SIGTERM, timeout_s=0.5)
    assert done.returncode == -signal.SIGKILL


def test_a_child_that_dies_before_ready_is_one_bus_error_with_its_stderr() -> None:
    with pytest.raises(BusError, match=r"did not start \(exited\): .*boom"):
        rig.Child([sys.executable, "-c", "import sys; sys.exit('boom')"], "never", name="dying")


def test_wait_line_and_wait_until_name_what_they_waited_for() -> None:
    with rig.Child([sys.executable, "-c", "import sys; print('hello', file=sys.stderr, flush=True)"]) as child:
        assert child.wait_line("hello", 30) > 0
        with pytest.raises(TimeoutError_, match="'absent'"):
            child.wait_line("absent", 0.2)
    with pytest.raises(TimeoutError_, match="waiting for the impossible"):
        rig.wait_until(lambda: False, 0.05, "the impossible")
    assert rig.wait_until(lambda: 42, 1, "a value") == 42


def test_config_with_hil_merges_sections_and_validates(tmp_path: Path) -> None:
    path = rig.config_with_hil("asr", rig.RELAXED_HIL, tmp_path, seed=7)
    data = yaml.safe_load(path.read_text())
    assert data["seed"] == 7 and data["hil"]["loop"]["max_stall_s"] == 0.25
    again = rig.config_with_hil(path, {"loop": {"time_mode": "lockstep"}}, tmp_path / "b")
    loop = yaml.safe_load(again.read_text())["hil"]["loop"]
    assert loop["time_mode"] == "lockstep" and loop["max_missed_feedback"] == 50  # merged, not replaced
    with pytest.raises(ConfigError):
        rig.config_with_hil("asr", {"loop": {"tyme_mode": "lockstep"}}, tmp_path / "c")
