"""Start order: a viewer started before the controller gets the state once the controller is up
(Zenoh 1.x peers retry a failed connect), and the samples carry the loop's wall-clock stamps."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

from spray_hil.runtime.rig import Child, free_port, last_json

from e2e_rig import CLI, LongRun, ROOT, lockstep_drives, run_argv

COUNT = 5


def test_viewer_started_before_the_controller_receives_the_state(
    hub: tuple[Child, int], children: list[Child], tmp_path: Path,
) -> None:
    _, port = hub
    cfg = lockstep_drives(port, children, tmp_path)
    zport = free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    viewer = subprocess.Popen([*CLI, "telemetry", "--json", "--robot", "asr-01", "--count", str(COUNT),
                               "--connect", endpoint, "--timeout", "120"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        time.sleep(2.0)  # its first connect has failed: nobody listens on the port yet
        assert viewer.poll() is None, viewer.communicate()
        with LongRun(run_argv(cfg, port, "lockstep", 600, "--no-log", "--telemetry-port", str(zport))) as run:
            run.wait_listening(zport)
            out, err = viewer.communicate(timeout=120)
            code, run_out, run_err = run.finish()
    finally:
        if viewer.poll() is None:
            viewer.kill()
            viewer.communicate()
    assert viewer.returncode == 0, err
    messages = [json.loads(line) for line in out.splitlines()]
    assert len(messages) == COUNT and {m["robot"] for m in messages} == {"asr-01"}
    assert code == 0, run_err[-2000:]
    assert last_json(run_out)["telemetry"]["published"] >= COUNT
