"""CPU per control cycle of the virtual drive endpoint, and the SYNC -> feedback latency it adds.

Two measurements (docs/performance.md, "Drive endpoint"):

``--part step``  no I/O: one cycle's frames (two commands, then SYNC) fed to
                 :class:`VirtualDrives` in-process, as ``can.Message`` objects through the
                 python-can path (``_on_message`` + ``housekeeping`` per frame, feedback through
                 ``bus.send``) and, where this tree has it, as one raw batch (``serve_raw_batch``,
                 feedback through ``send_raw``); ``time.process_time`` per cycle, median of repeats.
``--part attached``  the real-time layout's one process: ``drive-sim --host-bus`` (the hub with the
                 drives on its own bus), driven by this process as the controller exactly as in
                 ``--part rig``; its CPU from /proc. ``--repeats N`` runs it N times, alternating with
                 ``--base DIR`` where given (A/B in the same minutes), and reports the medians.
                 ``--profile``: the hub thread of the child is profiled with cProfile on its thread's
                 CPU clock over the measured window only (SIGUSR1 starts it, SIGUSR2 dumps it) and
                 the top functions are reported in µs per cycle (inflated by the profiler: read
                 the ranking and the shares).
``--part rig``   a hub child and a ``drive-sim`` child on it (realtime mode); this process is the
                 controller on the ``sprayhub`` binary link, sending each cycle's three frames in one
                 write at ``--rate`` and waiting for both feedbacks. The drive child's CPU is read
                 from /proc (utime + stime); the latency is SYNC sent -> both feedbacks received.
                 ``--base DIR``: run the drive child from another source tree (an exported older
                 commit with spray_hil/{drivers,virtual_bus,configs} symlinked in), for a
                 before/after in the same run.

Timings are reported, never asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import signal
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import can

from spray_hil.bench.procfs import cpu_s
from spray_hil.config import load_builtin_config, load_config_file
from spray_hil.frames import RawFrame
from spray_hil.protocol import (
    DriveState,
    Heartbeat,
    NmtCommand,
    NmtCommandCode,
    Sync,
    VoltageCommand,
    decode,
    encode_command,
    encode_nmt,
    encode_sync,
)
from spray_hil.drivers.transport import frame_to_message
from spray_hil.virtual_bus.fastlink_bus import SprayHubBus


class _Sink(can.BusABC):
    """A bus that drops what is sent (both surfaces), for the no-I/O measurement."""

    def __init__(self) -> None:
        self.channel_info = "sink"
        self.sent = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent += 1

    def send_raw(self, frames: object) -> None:
        self.sent += len(frames)  # type: ignore[arg-type]

    def recv_raw(self, timeout: float | None) -> list[RawFrame]:
        return []

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


def _raw(frame: object) -> RawFrame:
    return (frame.arbitration_id, len(frame.data), 0, frame.data.ljust(8, b"\0"))  # type: ignore[attr-defined]


def part_step(cycles: int, repeats: int) -> dict[str, object]:
    from spray_hil.virtual_bus.drive_sim import VirtualDrives

    cfg = load_builtin_config("asr")
    proto = cfg.hil.protocol
    out: dict[str, object] = {}
    for path in ("python-can", "raw"):
        bus = _Sink()
        drives = VirtualDrives(bus, cfg, "straight", proto, cfg.hil.drive_logic, "realtime")
        if path == "raw" and not hasattr(drives, "serve_raw_batch"):
            continue
        per = cfg.controller.period_ns
        now = time.monotonic_ns()
        for code in (NmtCommandCode.CLEAR_FAULT, NmtCommandCode.ENABLE):
            for n in drives.nodes:
                drives.step_frame(encode_nmt(NmtCommand(code, n.node_id, n.session), proto, now), now)
        # every cycle's frames made beforehand: the controller's encoding is not the drives' CPU
        total = cycles * (repeats + 1)
        batches = []
        for k in range(total):
            alive = (k + 1) % 4096
            frames = [encode_command(VoltageCommand(n.node_id, 1.0, True, alive, n.session), proto)
                      for n in drives.nodes] + [encode_sync(Sync(k % 256), proto)]
            batches.append([_raw(f) for f in frames] if path == "raw" else [frame_to_message(f) for f in frames])
        samples = []
        k = 0
        for rep in range(repeats + 1):
            t0 = time.process_time()
            for _ in range(cycles):
                now += per
                if path == "raw":
                    drives.serve_raw_batch(batches[k], now)  # type: ignore[attr-defined]
                else:
                    for msg in batches[k]:
                        if drives._on_message(msg, now):
                            drives.housekeeping(now)
                k += 1
            if rep:  # the first repeat warms up
                samples.append((time.process_time() - t0) / cycles * 1e6)
        states = [n.state.name for n in drives.nodes]
        if states != ["ENABLED", "ENABLED"] or bus.sent < 2 * total:
            raise SystemExit(f"step harness broke: states {states}, {bus.sent} frames sent")
        out[path] = {"cpu_us_per_cycle_median": round(statistics.median(samples), 1),
                     "samples": [round(s, 1) for s in samples]}
    return out


# the floor of the endpoint's I/O: a process that answers each SYNC with two fixed feedbacks and does nothing else
_ECHO = """
import sys
from spray_hil.virtual_bus.fastlink_bus import SprayHubBus
bus = SprayHubBus(host="127.0.0.1", port=int(sys.argv[sys.argv.index("--port") + 1]))
print("drive-sim ready pid=echo", flush=True)
while True:
    for id_word, dlc, ts, data in bus.recv_raw(0.005):
        if id_word == 0x80:
            body = bytes(6) + data[:1] + bytes(1)
            bus.send_raw([(0x181, body), (0x182, body)])
"""


def _drive_argv(base: Path | None, *args: str, echo: bool = False) -> list[str]:
    from spray_hil.runtime.rig import cli_argv

    if echo:
        return [sys.executable, "-c", _ECHO, *args]
    if base is None:
        return cli_argv("drive-sim", *args)
    # the editable install's finder would map spray_hil.* back to this tree: drop it, put base first
    boot = ("import sys, runpy; sys.meta_path[:] = [f for f in sys.meta_path if 'editable' not in repr(f)]; "
            f"sys.path.insert(0, {str(base)!r}); runpy.run_module('spray_hil.cli', run_name='__main__')")
    return [sys.executable, "-c", boot, "drive-sim", *args]


def part_rig(rate_hz: float, duration_s: float, base: Path | None, echo: bool = False) -> dict[str, object]:
    from spray_hil.runtime.rig import Child, DRIVES_READY, bus_args, config_with_hil, relaxed_hil, start_hub

    config = config_with_hil("asr", relaxed_hil())
    cfg = load_config_file(config)
    proto = cfg.hil.protocol
    hub, port = start_hub()
    try:
        argv = _drive_argv(base, "--config", str(config), *bus_args(port, "realtime"), echo=echo)
        with Child(argv, DRIVES_READY, name="drives") as drives:
            return _drive_rig(SprayHubBus(host="127.0.0.1", port=port), proto, drives.pid, rate_hz, duration_s)
    finally:
        hub.stop()


def _user_sys_s(pid: int) -> tuple[float, float] | None:
    """(utime, stime) of ``pid`` in seconds: Python's share and the kernel's (sockets, epoll, wake-ups)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return None
    fields = stat[stat.rindex(b")") + 2:].split()
    tick = os.sysconf("SC_CLK_TCK")
    return int(fields[11]) / tick, int(fields[12]) / tick


def _wakeups(pid: int) -> int | None:
    """Voluntary context switches of every thread of ``pid``: how often it slept and woke."""
    total = 0
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            for line in (task / "status").read_text().splitlines():
                if line.startswith("voluntary_ctxt_switches:"):
                    total += int(line.split()[1])
    except OSError:
        return None
    return total


def _drive_rig(bus: SprayHubBus, proto: object, pid: int, rate_hz: float, duration_s: float,
               window: Callable[[bool], None] | None = None) -> dict[str, object]:
    """Play the controller; ``window(True)``/``window(False)`` mark the measured part's start and end."""
    sessions: dict[int, int] = {}
    states: dict[int, DriveState] = {}
    fb_ids = {proto.feedback_id(n) for n in proto.node_ids}  # type: ignore[attr-defined]

    def absorb(frames: list[RawFrame], echo: int = -1) -> int:
        """Feedback frames of the cycle whose SYNC counter is ``echo`` (a late one is not counted)."""
        got = 0
        for id_word, dlc, _ts, data in frames:
            if id_word in fb_ids:
                got += data[6] == echo  # byte 6 of a feedback: the SYNC counter it answers
                continue
            from spray_hil.frames import CanFrame

            msg = decode(CanFrame(id_word, data[:dlc]), proto)  # type: ignore[arg-type]
            if isinstance(msg, Heartbeat):
                sessions[msg.node_id], states[msg.node_id] = msg.session, msg.state
        return got

    def pump(until: float) -> None:
        while time.monotonic() < until:
            absorb(bus.recv_raw(0.01))

    try:
        pump(time.monotonic() + 0.5)
        for code in (NmtCommandCode.CLEAR_FAULT, NmtCommandCode.ENABLE):
            for node in proto.node_ids:  # type: ignore[attr-defined]
                f = encode_nmt(NmtCommand(code, node, sessions.get(node, 0)), proto)  # type: ignore[arg-type]
                bus.send_raw([(f.arbitration_id, f.data)])
                pump(time.monotonic() + 0.05)
        period = 1.0 / rate_hz
        cycles = int(duration_s * rate_hz)
        warm = int(rate_hz)  # the first second warms up
        latencies, missed = [], 0
        cpu0 = None
        next_t = time.monotonic()
        for k in range(warm + cycles):
            if k == warm:
                if window is not None:
                    window(True)
                cpu0, wall0, wake0, us0 = cpu_s(pid), time.monotonic(), _wakeups(pid), _user_sys_s(pid)
            next_t += period
            frames = [encode_command(VoltageCommand(n, 1.0, True, (k + 1) % 4096, sessions.get(n, 0)), proto)  # type: ignore[arg-type]
                      for n in proto.node_ids] + [encode_sync(Sync(k % 256), proto)]  # type: ignore[attr-defined, arg-type]
            t_sync = time.perf_counter_ns()
            bus.send_raw([(f.arbitration_id, f.data) for f in frames])
            got = 0
            while got < 2:
                left = next_t - time.monotonic()
                if left <= 0:
                    break
                got += absorb(bus.recv_raw(left), k % 256)
            if got >= 2:
                if k >= warm:
                    latencies.append((time.perf_counter_ns() - t_sync) / 1000)
            elif k >= warm:
                missed += 1
            left = next_t - time.monotonic()
            if left > 0:
                time.sleep(left)
        cpu1, wall1, wake1, us1 = cpu_s(pid), time.monotonic(), _wakeups(pid), _user_sys_s(pid)
        if window is not None:
            window(False)
    finally:
        bus.shutdown()
    if cpu0 is None or cpu1 is None:
        raise SystemExit("the drive child went away")
    latencies.sort()
    q = lambda p: round(latencies[min(len(latencies) - 1, int(p * len(latencies)))], 1) if latencies else None  # noqa: E731
    return {"cycles": cycles, "achieved_rate_hz": round(cycles / (wall1 - wall0), 1), "missed_feedback": missed,
            "drives_cpu_us_per_cycle": round((cpu1 - cpu0) / cycles * 1e6, 1),
            "drives_user_sys_us_per_cycle": [round((b - a) / cycles * 1e6, 1) for a, b in zip(us0, us1)]
            if us0 is not None and us1 is not None else None,
            "drives_wakeups_per_cycle": round((wake1 - wake0) / cycles, 2) if wake0 is not None and wake1 else None,
            "latency_us": {"p50": q(0.5), "p99": q(0.99), "max": q(1.0)},
            "states": {n: s.name for n, s in states.items()}}


# the attached child under a profiler: cProfile on the hub thread's CPU clock, started by SIGUSR1 and
# dumped by SIGUSR2 (each handler hands the switch to the hub's loop thread, where the work runs)
_PROFILE_BOOT = """
import cProfile, signal, sys, time
import spray_hil.virtual_bus.hub as hub_module
out = sys.argv.pop(1)
hubs = []
start = hub_module.SocketcandHub.start
def keep(self, *a, **k):
    hubs.append(self)
    return start(self, *a, **k)
hub_module.SocketcandHub.start = keep
prof = cProfile.Profile()  # its own C clock: a Python-level CPU clock costs more per call than a 1 kHz cycle can carry
def on(*_):
    hubs[0]._aloop.call_soon_threadsafe(prof.enable)
def off(*_):
    def dump():
        prof.disable()
        prof.dump_stats(out)
    hubs[0]._aloop.call_soon_threadsafe(dump)
signal.signal(signal.SIGUSR1, on)
signal.signal(signal.SIGUSR2, off)
"""


def _attached_argv(base: Path | None, profile_out: Path | None, *args: str) -> list[str]:
    boot = ""
    if base is not None:  # the editable install's finder would map spray_hil.* back to this tree
        boot += ("import sys; sys.meta_path[:] = [f for f in sys.meta_path if 'editable' not in repr(f)]; "
                 f"sys.path.insert(0, {str(base)!r})\n")
    if profile_out is not None:
        boot += _PROFILE_BOOT
    boot += "\nimport runpy; runpy.run_module('spray_hil.cli', run_name='__main__')\n"
    return [sys.executable, "-c", boot, *([str(profile_out)] if profile_out is not None else []),
            "drive-sim", *args]


def part_attached(rate_hz: float, duration_s: float, base: Path | None, profile: bool = False,
                  top: int = 25) -> dict[str, object]:
    """``drive-sim --host-bus`` (hub + drives, one process) driven at ``rate_hz``; its CPU per cycle from /proc."""
    from spray_hil.runtime.rig import (DRIVES_READY, HUB_READY, Child, bus_args, config_with_hil, parse_hub_port,
                                       relaxed_hil)

    config = config_with_hil("asr", relaxed_hil())
    cfg = load_config_file(config)
    proto = cfg.hil.protocol
    prof_out = Path(tempfile.mkdtemp(prefix="bench-attached-")) / "hub.pstats" if profile else None
    # --rate: the drives' plant period is the control period (the config's own is 500 Hz)
    argv = _attached_argv(base, prof_out, "--config", str(config), "--rate", f"{rate_hz:g}", "--host-bus",
                          "--bus-port", "0", *bus_args(1, "realtime"))  # the listening port is --bus-port
    with Child(argv, DRIVES_READY, name="drives+hub") as child:
        hit = child._out.find(HUB_READY, prefix=True)
        if hit is None:
            raise SystemExit("drive-sim --host-bus printed no hub ready line")
        port = parse_hub_port(hit[1])

        def window(start: bool) -> None:
            if prof_out is not None:
                child.send_signal(signal.SIGUSR1 if start else signal.SIGUSR2)

        # the controller's own hub-side filters (its drives' feedback and heartbeats), as in the rig
        from spray_hil.drivers.can_drive import listen_filters

        bus = SprayHubBus(host="127.0.0.1", port=port, can_filters=listen_filters(proto))
        result = _drive_rig(bus, proto, child.pid, rate_hz, duration_s, window=window)
        if prof_out is not None:
            deadline = time.monotonic() + 10.0
            while not prof_out.exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.2)  # the dump is written by the child's loop thread
    if prof_out is not None:
        result["profile"] = _profile_table(prof_out, int(result["cycles"]), top)  # type: ignore[call-overload]
    return result


def _profile_table(path: Path, cycles: int, top: int) -> dict[str, object]:
    """The hub thread's profile in µs per cycle: total, and the top functions by own and by cumulative time."""
    import pstats

    stats = pstats.Stats(str(path))
    rows = []
    for (file, line, func), (_cc, nc, tt, ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        where = f"{Path(file).name}:{line}({func})" if line else func
        rows.append((where, nc / cycles, tt / cycles * 1e6, ct / cycles * 1e6))
    total = sum(r[2] for r in rows)

    def fmt(sorted_rows: list[tuple[str, float, float, float]]) -> list[dict[str, object]]:
        return [{"where": w, "calls_per_cycle": round(n, 2), "own_us": round(t, 1), "cum_us": round(c, 1)}
                for w, n, t, c in sorted_rows[:top]]
    return {"thread_cpu_us_per_cycle": round(total, 1),
            "by_own": fmt(sorted(rows, key=lambda r: -r[2])),
            "by_cumulative": fmt(sorted(rows, key=lambda r: -r[3]))}


def attached_ab(rate_hz: float, duration_s: float, base: Path | None, repeats: int) -> dict[str, object]:
    """``repeats`` attached runs of this tree, alternating with ``base``'s where given; medians of each."""
    runs: dict[str, list[dict[str, object]]] = {"new": []}
    if base is not None:
        runs["base"] = []
    for _ in range(repeats):
        for which in runs:
            runs[which].append(part_attached(rate_hz, duration_s, base if which == "base" else None))
    out: dict[str, object] = {}
    for which, results in runs.items():
        cpu = [float(r["drives_cpu_us_per_cycle"]) for r in results]  # type: ignore[arg-type]
        p50 = [float(r["latency_us"]["p50"]) for r in results if r["latency_us"]["p50"] is not None]  # type: ignore[index]
        split = [r["drives_user_sys_us_per_cycle"] for r in results if r["drives_user_sys_us_per_cycle"]]
        out[which] = {"cpu_us_per_cycle_median": round(statistics.median(cpu), 1), "cpu_us_per_cycle": cpu,
                      "user_sys_us_per_cycle_median": [round(statistics.median(x[j] for x in split), 1)  # type: ignore[index]
                                                       for j in (0, 1)] if split else None,
                      "latency_p50_us_median": round(statistics.median(p50), 1) if p50 else None,
                      "missed_feedback": [r["missed_feedback"] for r in results]}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("step", "rig", "both", "floor", "attached"), default="both",
                   help="floor: the rig with an endpoint that only answers SYNC (the I/O's own cost)")
    p.add_argument("--cycles", type=int, default=5000, help="per repeat of the step part")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--base", type=Path, help="source tree of the drive child for the rig part (before/after)")
    p.add_argument("--profile", action="store_true", help="with --part attached: one profiled run (cProfile, CPU clock)")
    p.add_argument("--top", type=int, default=25, help="rows of the profile")
    args = p.parse_args(argv)
    out: dict[str, object] = {"pid": os.getpid()}
    if args.part in ("step", "both"):
        out["step"] = part_step(args.cycles, args.repeats)
    if args.part == "attached":
        if args.profile:
            out["attached_profile"] = part_attached(args.rate, args.duration, args.base.resolve() if args.base else None,
                                                    profile=True, top=args.top)
        else:
            out["attached"] = attached_ab(args.rate, args.duration, args.base.resolve() if args.base else None,
                                          args.repeats)
    if args.part == "floor":
        out["floor"] = part_rig(args.rate, args.duration, None, echo=True)
    if args.part in ("rig", "both"):
        if args.base is not None:  # before, then after, in the same run
            out["rig_base"] = part_rig(args.rate, args.duration, args.base.resolve())
        out["rig"] = part_rig(args.rate, args.duration, None)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
