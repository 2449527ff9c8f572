"""The HIL rig: hub, virtual drives and controller as child processes of this same Python.

One place starts them (``sys.executable``, so a venv or a wheel install runs its own code),
waits for their readiness lines, collects what they print (their last JSON line is their
summary) and stops them: a signal first, then a kill after a timeout. ``spray-hil demo``,
``spray-hil bench hil``, ``tools/soak.py`` and the tests all build on it.

Children's stdout and stderr are drained by threads from the start, so a long run never
blocks on a full pipe; with ``log_dir`` they are also written to ``<name>.out``/``<name>.err``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, NamedTuple, TypeVar

from spray_hil.errors import BusError, ConfigError, TimeoutError_
from spray_hil.runtime.lifetime import parent_env

if TYPE_CHECKING:
    from spray_hil.config import Config

T = TypeVar("T")

# The hub's entry point; the one place that names it (it becomes ``-m spray_hil.virtual_bus``
# when the virtual bus gets its own CLI module).
HUB_MODULE: tuple[str, ...] = ("-m", "spray_hil.virtual_bus")
CLI_MODULE: tuple[str, ...] = ("-m", "spray_hil.cli")
HUB_READY = "socketcand-hub ready"
DRIVES_READY = "drive-sim ready"
LOOPBACK = "127.0.0.1"
CHANNEL = "can0"
READY_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 20.0

# Timing limits for real-time rigs on a shared, loaded machine (``bench hil``, ``soak --relaxed``,
# the tests): a process stalled for tens of ms is counted and coasted instead of ending the run
# the way the robot's own limits (25 ms stall, 10 missed feedbacks, 50 ms watchdog) end it.
RELAXED_HIL: Mapping[str, Mapping[str, Any]] = {
    "drive_logic": {"watchdog_timeout_ns": 300_000_000},
    # the diverged-observer stop too: a relaxed rig measures a loaded machine, it does not stop on it
    "loop": {"feedback_timeout_fraction": 2.0, "max_missed_feedback": 50, "max_stall_s": 0.25,
             "max_speed_estimate_ratio": 100.0, "max_speed_estimate_cycles": 1000},
}


def relaxed_hil(**drive_logic: Any) -> dict[str, Any]:
    """A fresh copy of :data:`RELAXED_HIL`, ``drive_logic`` fields merged in."""
    out = {section: dict(values) for section, values in RELAXED_HIL.items()}
    out["drive_logic"].update(drive_logic)
    return out


class Finished(NamedTuple):
    """What a stopped child left: exit status and everything it printed."""

    returncode: int
    stdout: str
    stderr: str


def wait_until(predicate: Callable[[], T], timeout_s: float, what: str, poll_s: float = 0.02) -> T:
    """Poll ``predicate`` until it returns something truthy and return that; TimeoutError_ naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError_(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


def last_json(text: str) -> dict[str, Any]:
    """The last line of ``text`` that is a JSON object (a child's summary), or {} if none is."""
    for line in reversed(text.strip().splitlines()):
        try:
            value = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(value, dict):
            return value
    return {}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for listeners that cannot take port 0)."""
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def port_in_use(port: int) -> bool:
    """Whether something listens on 127.0.0.1:``port`` now (a socket left in TIME_WAIT does not count)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((LOOPBACK, port))
        except OSError:
            return True
    return False


def hub_argv(*extra: str, port: int = 0) -> list[str]:
    """The hub child's command line (``--stats-json``: it prints its statistics on exit)."""
    return [sys.executable, *HUB_MODULE, "--port", str(port), "--stats-json", *extra]


def cli_argv(command: str, *args: str) -> list[str]:
    """``spray-hil COMMAND ARGS`` as a child of this Python."""
    return [sys.executable, *CLI_MODULE, command, *args]


#: how the rig's children reach its hub: the binary link (``sprayhub``), not socketcand's ASCII
HUB_INTERFACE = "sprayhub"


def bus_args(port: int, time_mode: str, host: str = LOOPBACK, channel: str = CHANNEL,
             interface: str = HUB_INTERFACE) -> list[str]:
    """The bus options of ``drive-sim`` and ``run`` for the hub at ``host:port``."""
    return ["--interface", interface, "--host", host, "--port", str(port), "--channel", channel,
            "--time-mode", time_mode]


class _Stream:
    """Lines of one pipe, read by a thread (timestamped, monotonic ns), optionally teed to a file."""

    def __init__(self, pipe: IO[str], copy_to: Path | None) -> None:
        self.lines: list[tuple[int, str]] = []
        self._lock = threading.Lock()
        self._new = threading.Condition(self._lock)
        self._copy = copy_to.open("w", encoding="utf-8") if copy_to is not None else None
        self.closed = False
        self._thread = threading.Thread(target=self._run, args=(pipe,), daemon=True)
        self._thread.start()

    def _run(self, pipe: IO[str]) -> None:
        try:
            for line in pipe:
                if self._copy is not None:
                    self._copy.write(line)
                    self._copy.flush()
                with self._new:
                    self.lines.append((time.monotonic_ns(), line.rstrip("\n")))
                    self._new.notify_all()
        finally:
            if self._copy is not None:
                self._copy.close()
            with self._new:
                self.closed = True
                self._new.notify_all()

    def find(self, text: str, occurrence: int = 1, prefix: bool = False) -> tuple[int, str] | None:
        with self._lock:
            hits = [(t, ln) for t, ln in self.lines if (ln.startswith(text) if prefix else text in ln)]
        return hits[occurrence - 1] if len(hits) >= occurrence else None

    def wait_change(self, timeout_s: float) -> None:
        with self._new:
            if not self.closed:
                self._new.wait(timeout_s)

    def text(self) -> str:
        with self._lock:
            return "".join(ln + "\n" for _, ln in self.lines)

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)


class Child:
    """A child process of the rig; with ``ready``, the constructor returns once it printed that line.

    Stopping is safe twice; ``with Child(...)`` kills it on the way out whatever happened.
    """

    def __init__(self, argv: Sequence[str], ready: str | None = None, *, name: str | None = None,
                 timeout_s: float = READY_TIMEOUT_S, log_dir: Path | None = None, cwd: Path | None = None,
                 env: Mapping[str, str] | None = None) -> None:
        self.argv = list(argv)
        self.name = name or Path(self.argv[2] if len(self.argv) > 2 else self.argv[0]).name
        self.ready_line = ""
        try:
            # the child ends with this process however it ends (runtime/lifetime.py); the kernel's watch
            # follows the thread that forks, so only a child of the main thread is marked
            lifetime = parent_env() if threading.current_thread() is threading.main_thread() else {}
            self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd,
                                         env={**os.environ, **(env or {}), **lifetime, "PYTHONUNBUFFERED": "1"})
        except OSError as exc:
            raise BusError(f"{self.name}: cannot start {self.argv[0]}: {exc}") from exc
        assert self.proc.stdout is not None and self.proc.stderr is not None
        self._out = _Stream(self.proc.stdout, log_dir / f"{self.name}.out" if log_dir else None)
        self._err = _Stream(self.proc.stderr, log_dir / f"{self.name}.err" if log_dir else None)
        self._finished: Finished | None = None
        if ready is not None:
            try:
                self.ready_line = self._wait_ready(ready, timeout_s)
            except BusError:
                self.kill()
                raise

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _wait_ready(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            hit = self._out.find(prefix, prefix=True)
            if hit is not None:
                return hit[1]
            if self._out.closed or self.proc.poll() is not None or time.monotonic() > deadline:
                if self._out.closed:  # its stdout ended: it is exiting, give it a moment to say how
                    try:
                        self.proc.wait(2.0)
                    except subprocess.TimeoutExpired:
                        pass
                self._err.join(1.0)
                why = "exited" if self.proc.returncode is not None else f"no {prefix!r} line within {timeout_s:g} s"
                raise BusError(f"{self.name} did not start ({why}): {self._err.text().strip()[-800:]}")
            self._out.wait_change(0.05)

    def poll(self) -> int | None:
        return self.proc.poll()

    def running(self) -> bool:
        return self.proc.poll() is None

    def send_signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stdout(self) -> str:
        return self._out.text()

    def stderr(self) -> str:
        return self._err.text()

    def wait_line(self, text: str, timeout_s: float, occurrence: int = 1, stream: str = "stderr") -> int:
        """Monotonic ns when ``text`` appeared on ``stream`` for the ``occurrence``-th time."""
        lines = self._err if stream == "stderr" else self._out
        deadline = time.monotonic() + timeout_s
        while True:
            hit = lines.find(text, occurrence)
            if hit is not None:
                return hit[0]
            if time.monotonic() > deadline or lines.closed:
                raise TimeoutError_(f"{self.name}: no {text!r} (x{occurrence}) on {stream} within {timeout_s:g} s:\n"
                                    f"{lines.text()[-3000:]}")
            lines.wait_change(0.05)

    def count(self, text: str, stream: str = "stderr") -> int:
        lines = self._err if stream == "stderr" else self._out
        with lines._lock:
            return sum(1 for _, ln in lines.lines if text in ln)

    def wait(self, timeout_s: float) -> Finished:
        """Until it exits by itself; TimeoutError_ (and still running) if it does not in ``timeout_s``."""
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired as exc:
            raise TimeoutError_(f"{self.name} still running after {timeout_s:g} s") from exc
        return self._collect()

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = STOP_TIMEOUT_S) -> Finished:
        """``sig``, then SIGKILL if it has not exited within ``timeout_s``; what it printed."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self._collect()

    def kill(self) -> Finished:
        return self.stop(signal.SIGKILL, timeout_s=10.0)

    def _collect(self) -> Finished:
        if self._finished is None:
            self._out.join(10.0)
            self._err.join(10.0)
            self._finished = Finished(int(self.proc.returncode), self._out.text(), self._err.text())
        return self._finished

    def last_json(self) -> dict[str, Any]:
        return last_json(self._out.text())

    def __enter__(self) -> Child:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.kill()


def parse_hub_port(ready_line: str) -> int:
    """The port of the hub's ready line ``socketcand-hub ready host=… port=N …``."""
    for word in ready_line.split():
        if word.startswith("port="):
            return int(word.removeprefix("port="))
    raise BusError(f"hub ready line carries no port: {ready_line!r}")


def start_hub(*extra: str, port: int = 0, log_dir: Path | None = None) -> tuple[Child, int]:
    """A hub child on 127.0.0.1 (port 0: the kernel picks one); (child, its port)."""
    hub = Child(hub_argv(*extra, port=port), HUB_READY, name="hub", log_dir=log_dir)
    return hub, parse_hub_port(hub.ready_line)


def _config_args(config: str | Path | None, scenario: str | None) -> list[str]:
    return [*(["--config", str(config)] if config is not None else []), *(["--scenario", scenario] if scenario else [])]


def start_drives(port: int, time_mode: str, *args: str, config: str | Path | None = None, scenario: str | None = None,
                 log_dir: Path | None = None) -> Child:
    """A ``drive-sim --json`` child on the hub at ``port``; ``args`` are more drive-sim options."""
    argv = cli_argv("drive-sim", "--json", *_config_args(config, scenario), *args, *bus_args(port, time_mode))
    return Child(argv, DRIVES_READY, name="drives", log_dir=log_dir)


def start_controller(port: int, time_mode: str, *args: str, config: str | Path | None = None,
                     scenario: str | None = None, log_dir: Path | None = None) -> Child:
    """A ``run --json`` child on the hub at ``port``; it prints no readiness line, so none is awaited."""
    argv = cli_argv("run", "--json", *_config_args(config, scenario), *args, *bus_args(port, time_mode))
    return Child(argv, name="controller", log_dir=log_dir)


def start_attached(time_mode: str, *args: str, emulate_bitrate: bool = False, config: str | Path | None = None,
                   scenario: str | None = None, log_dir: Path | None = None) -> tuple[Child, int]:
    """``drive-sim --host-bus``: the hub and the drives on its bus in one child; (child, its port).

    Its stdout carries the hub's ready line, then the drives' one, and at the end the drives'
    summary JSON with the hub's final stats under ``"hub"``.
    """
    argv = cli_argv("drive-sim", "--json", "--host-bus", "--bus-port", "0",
                    *(["--emulate-bitrate"] if emulate_bitrate else []), *_config_args(config, scenario), *args,
                    *bus_args(1, time_mode))  # the listening port is --bus-port; --port is only the config's
    child = Child(argv, DRIVES_READY, name="drives+hub", log_dir=log_dir)
    hit = child._out.find(HUB_READY, prefix=True)
    if hit is None:
        child.kill()
        raise BusError(f"drive-sim --host-bus printed no {HUB_READY!r} line before its own")
    return child, parse_hub_port(hit[1])


LAYOUTS = ("attached", "separate")


def default_layout(cfg: Config) -> str:
    """``attached`` (hub and drives in one process, one hop less) where the drive family allows it.

    The CiA 402 family's virtual drives run their own canopen network threads on a python-can
    bus, so they stay a separate client of the hub.
    """
    return "separate" if cfg.hil.loop.driver == "cia402" else "attached"


def check_layout(cfg: Config, layout: str) -> None:
    if layout not in LAYOUTS:
        raise ConfigError(f"rig layout {layout!r} is not one of {', '.join(LAYOUTS)}")
    if layout == "attached" and cfg.hil.loop.driver == "cia402":
        raise ConfigError("rig layout 'attached' is not available for the cia402 drive family: use 'separate'")


def bus_summary(hub: Child, drives: Child, attached: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the hub's final stats, the drives' summary) of a finished rig, whichever the layout."""
    if not attached:
        return hub.last_json(), drives.last_json()
    summary = dict(drives.last_json())
    return summary.pop("hub", {}) or {}, summary


#: the hub's options that ``drive-sim --host-bus`` takes itself (the rest come from the config)
_ATTACHED_HUB_FLAGS = {"--emulate-bitrate"}


@contextmanager
def hub_and_drives(time_mode: str, drive_args: Sequence[str] = (), hub_args: Sequence[str] = (),
                   log_dir: Path | None = None, attached: bool = False) -> Iterator[tuple[Child, Child, int]]:
    """Hub, then drives on it; (hub, drives, port). Both are stopped on the way out (drives first).

    ``attached``: one ``drive-sim --host-bus`` child that is both (returned twice). Of
    ``hub_args`` it takes ``--emulate-bitrate``; its real-time settings come from the config
    and its fault script from ``drive_args`` (``--faults``), which the callers give both.
    """
    if attached:
        unknown = [a for a in hub_args if a.startswith("--") and a not in _ATTACHED_HUB_FLAGS
                   and a not in ("--realtime-priority", "--faults")]
        if unknown:
            raise ConfigError(f"rig: hub options {unknown} have no attached-drives equivalent")
        both, port = start_attached(time_mode, *drive_args, emulate_bitrate="--emulate-bitrate" in hub_args,
                                    log_dir=log_dir)
        try:
            yield both, both, port
        finally:
            both.stop()
        return
    hub, port = start_hub(*hub_args, log_dir=log_dir)
    try:
        drives = start_drives(port, time_mode, *drive_args, log_dir=log_dir)
        try:
            yield hub, drives, port
        finally:
            drives.stop()
    finally:
        hub.stop()


def hub_realtime_args(cfg: Config, time_mode: str) -> list[str]:
    """The hub's share of ``hil.realtime`` (the hub takes no config file): its SCHED_FIFO priority."""
    rt = cfg.hil.realtime
    if time_mode != "realtime" or not rt.enabled or rt.priority == 0:
        return []
    return ["--realtime-priority", str(rt.priority)]


def config_with_hil(source: str | Path | None, hil: Mapping[str, Mapping[str, Any]], out_dir: Path | None = None,
                    **top: Any) -> Path:
    """A copy of a run config (a file or built-in name, default ``asr``) with ``hil`` sections merged in.

    ``top`` replaces top-level keys. The copy is written to ``out_dir`` (a fresh temporary
    folder by default) and returned; it is validated here so that a bad merge fails now, not
    in a child process.
    """
    import yaml

    from spray_hil.config import resolve_config
    from spray_hil.resources import builtin_config

    resolve_config(str(source) if source is not None else None)  # an empty or bad file is refused as itself
    path = Path(source) if source is not None else None
    if path is not None and path.exists():
        text, stem = path.read_text(encoding="utf-8"), path.stem
    else:
        name = str(source or "asr")
        text, stem = builtin_config(name).read_text(encoding="utf-8"), name
    data = yaml.safe_load(text) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a config must be a mapping")
    data.update(top)
    merged = dict(data.get("hil") or {})
    for section, values in hil.items():
        merged[section] = {**(merged.get(section) or {}), **values}
    data["hil"] = merged
    folder = out_dir if out_dir is not None else Path(tempfile.mkdtemp(prefix="spray-hil-rig-"))
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / f"{stem}-rig.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    resolve_config(str(out))  # refuse a bad merge now, not in a child process
    return out
