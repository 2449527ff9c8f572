"""Security: every listener (hub, Zenoh) binds to 127.0.0.1 unless configured otherwise.

Checked on the processes' real sockets (``/proc/<pid>/net``), not on their configs: the hub, the
controller with telemetry on, the drive endpoint and a telemetry viewer. Multicast scouting off
means no UDP socket at all (Zenoh's scouting would bind 0.0.0.0:7446).
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from spray_hil.drivers.transport import TransportConfig
from spray_hil.runtime.rig import Child, free_port

from e2e_rig import CLI, LongRun, ROOT, listening_sockets, lockstep_drives, run_argv
from spray_hil.hil_config import HilConfig
from spray_hil.runtime.telemetry import TelemetryConfig


def test_defaults_name_loopback_only() -> None:
    assert TelemetryConfig().listen == ("tcp/127.0.0.1:7447",)
    assert HilConfig().transport.host == "127.0.0.1"
    assert TransportConfig().host == "127.0.0.1"


def test_hub_controller_drives_and_viewer_listen_on_loopback_only(
    hub: tuple[Child, int], children: list[Child], tmp_path: Path,
) -> None:
    hub_child, port = hub
    assert listening_sockets(hub_child.proc.pid) == [("tcp", "127.0.0.1", port)]
    cfg = lockstep_drives(port, children, tmp_path)
    drives = children[-1]
    zport = free_port()
    with LongRun(run_argv(cfg, port, "lockstep", 600, "--no-log", "--telemetry-port", str(zport))) as run:
        run.wait_listening(zport)
        viewer = subprocess.Popen([*CLI, "telemetry", "--json", "--connect", f"tcp/127.0.0.1:{zport}",
                                   "--timeout", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, cwd=ROOT)
        try:
            assert viewer.stdout is not None
            assert viewer.stdout.readline()  # it is connected and receiving
            time.sleep(0.5)  # an absence cannot be polled for: give late sockets (scouting) time to appear
            assert viewer.poll() is None
            assert listening_sockets(run.proc.pid) == [("tcp", "127.0.0.1", zport)]
            assert listening_sockets(viewer.pid) == []
            assert listening_sockets(drives.proc.pid) == []
            assert listening_sockets(hub_child.proc.pid) == [("tcp", "127.0.0.1", port)]
        finally:
            viewer.kill()
            viewer.communicate()
        code, _, err = run.finish()
    assert code == 0, err[-2000:]
