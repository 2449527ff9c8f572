"""Processes of a HIL rig for the tests: the hub, the virtual drives, a controller."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"


class Child:
    """A child process that prints a readiness line first."""

    def __init__(self, argv: list[str], ready: str, timeout_s: float = 30.0) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        deadline = time.monotonic() + timeout_s
        assert self.proc.stdout is not None
        while True:
            line = self.proc.stdout.readline()
            if line.startswith(ready):
                self.ready_line = line.strip()
                return
            if (not line and self.proc.poll() is not None) or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"{argv} did not start: {self.proc.stderr.read() if self.proc.stderr else ''}")

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> tuple[int, str, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        out, err = self.proc.communicate(timeout=timeout_s)
        return self.proc.returncode, out, err

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate(timeout=10)


def start_hub() -> tuple[Child, int]:
    hub = Child([sys.executable, "-m", "spray_hil.virtual_bus.hub", "--port", "0", "--stats-json"], "socketcand-hub ready")
    port = int(hub.ready_line.split("port=")[1].split()[0])
    return hub, port


def bus_args(port: int, mode: str) -> list[str]:
    return ["--interface", "socketcand", "--host", "127.0.0.1", "--port", str(port), "--channel", "can0", "--time-mode", mode]


def start_drives(port: int, mode: str, config: Path, scenario: str = "straight", extra: list[str] | None = None) -> Child:
    argv = [sys.executable, "-m", "spray_hil.cli", "drive-sim", "--config", str(config), "--scenario", scenario, "--json", *bus_args(port, mode)]
    return Child(argv + (extra or []), "drive-sim ready")


def write_config(tmp: Path, base: str = "asr", hil: dict | None = None, **top: object) -> Path:
    data = yaml.safe_load((CONFIGS / f"{base}.yaml").read_text())
    data.update(top)
    data["hil"] = hil or {}
    path = tmp / f"{base}-test.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        try:
            value = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(value, dict):
            return value
    raise AssertionError(f"no JSON line in: {text[-2000:]}")
