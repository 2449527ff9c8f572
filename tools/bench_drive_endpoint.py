"""CPU per control cycle of the virtual drive endpoint, and the SYNC -> feedback latency it adds.

Two measurements (docs/performance.md, "Drive endpoint"):

``--part step``  no I/O: one cycle's frames (two commands, then SYNC) fed to
                 :class:`VirtualDrives` in-process, as ``can.Message`` objects through the
                 python-can path (``_on_message`` + ``housekeeping`` per frame, feedback through
                 ``bus.send``) and, where this tree has it, as one raw batch (``serve_raw_batch``,
                 feedback through ``send_raw``); ``time.process_time`` per cycle, median of repeats.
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
import time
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


def _drive_rig(bus: SprayHubBus, proto: object, pid: int, rate_hz: float, duration_s: float) -> dict[str, object]:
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
                cpu0, wall0, wake0 = cpu_s(pid), time.monotonic(), _wakeups(pid)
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
        cpu1, wall1, wake1 = cpu_s(pid), time.monotonic(), _wakeups(pid)
    finally:
        bus.shutdown()
    if cpu0 is None or cpu1 is None:
        raise SystemExit("the drive child went away")
    latencies.sort()
    q = lambda p: round(latencies[min(len(latencies) - 1, int(p * len(latencies)))], 1) if latencies else None  # noqa: E731
    return {"cycles": cycles, "achieved_rate_hz": round(cycles / (wall1 - wall0), 1), "missed_feedback": missed,
            "drives_cpu_us_per_cycle": round((cpu1 - cpu0) / cycles * 1e6, 1),
            "drives_wakeups_per_cycle": round((wake1 - wake0) / cycles, 2) if wake0 is not None and wake1 else None,
            "latency_us": {"p50": q(0.5), "p99": q(0.99), "max": q(1.0)},
            "states": {n: s.name for n, s in states.items()}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("step", "rig", "both", "floor"), default="both",
                   help="floor: the rig with an endpoint that only answers SYNC (the I/O's own cost)")
    p.add_argument("--cycles", type=int, default=5000, help="per repeat of the step part")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--base", type=Path, help="source tree of the drive child for the rig part (before/after)")
    args = p.parse_args(argv)
    out: dict[str, object] = {"pid": os.getpid()}
    if args.part in ("step", "both"):
        out["step"] = part_step(args.cycles, args.repeats)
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
