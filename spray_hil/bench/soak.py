"""Soak: a long real-time HIL run under realistic bus faults, then checks. NOT part of ``make test``.

Starts on loopback (:mod:`spray_hil.runtime.rig`): the socketcand hub with a fault script (default
the built-in ``realistic``), a sniffer (a raw hub client that is delivered every frame
on the bus), the virtual drives and ``spray-hil run`` (real time, telemetry on, MCAP log). It
samples the controller's VmRSS while it runs. Afterwards it checks:

1. **run**: exit 0, no safety stop, and every period of ``--minutes`` controlled
   (``cycles + overruns == minutes * 60 * rate``); the log is complete (not truncated, recorder
   did not fail, nothing dropped).
2. **frames**: hub and log agree exactly for the controller's hub connection.
   - ``log tx == frames_in``: every frame the controller sent is logged. The log records frames
     before the bus applies its faults, and so does the hub's ``frames_in``.
   - ``log rx + tail == frames_out + error_frames_out``. The right side counts what the hub
     queued to the controller, after drops, duplicates, latency and injected error frames.
     The log's rx frames must be a contiguous run of what the sniffer saw from other senders
     on the ids the controller listens to (its drives' feedback and heartbeats, and error
     frames: the hub filters the rest out for it), starting at the controller's join point. The sniffer sees the same emit order as the
     controller, since the hub queues every frame to all raw clients at once. So the log is
     missing nothing in between. The *tail* is what the hub queued after the controller's
     last receive, before it closed its socket; it is reported and must be short. Frames the
     driver rejects as stale or duplicate feedback are still in the log, because the driver
     logs every frame it receives before decoding it. Frames it cannot convert (CAN FD,
     ``rejected.invalid_frame``) never reach the log and must be 0. The sniffer's own
     delivery count must match its list (``queue_drops == 0``).
   - the timestamps of the logged frames never decrease.
3. **memory**: the least-squares slope of VmRSS after warm-up must stay within
   ``--max-rss-slope-kib-min``, net of the MCAP writer's chunk index (one entry per chunk,
   kept for the file's summary; measured from the log itself).
4. It records the loop statistics (timing, drive health, telemetry, recorder, hub fault
   counts) in ``OUT/soak-report.json``.

It prints a report and exits 1 if a check fails, 2 if the rig could not start.

    python tools/soak.py --minutes 10            # the acceptance soak
    python tools/soak.py --minutes 2 --out out/soak-2min

The frame accounting, the memory slope and the sniffer are used by the tests as well.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from spray_hil.bench.procfs import rss_kib
from spray_hil.errors import SprayHilError
from spray_hil.frames import CanFrame
from spray_hil.runtime import rig

if TYPE_CHECKING:
    from spray_hil.protocol import ProtocolConfig

MAX_TAIL = 50
FrameKey = tuple[int, bool, bool, bool, bytes]


# --------------------------------------------------------------- frame accounting

def frame_key(frame: CanFrame) -> FrameKey:
    """What a frame is on the wire, without its (receiver-local) timestamp.

    An error frame is its class alone: the binary link carries it as 8 zero bytes, python-can's
    ASCII socketcand client as an extended frame with one byte; neither is on the wire.
    """
    if frame.is_error_frame:
        return (frame.arbitration_id, False, False, True, b"")
    return (frame.arbitration_id, frame.is_extended_id, frame.is_remote_frame, False, bytes(frame.data))


def controller_ids(protocol: ProtocolConfig) -> frozenset[int]:
    """CAN ids only the controller sends (NMT, SYNC, voltage commands)."""
    return frozenset({protocol.nmt_id, protocol.sync_id, *(protocol.command_id(n) for n in protocol.node_ids)})


def sent_by_controller(frame: CanFrame, ids: frozenset[int]) -> bool:
    return not frame.is_error_frame and frame.arbitration_id in ids


def heard_by_controller(frame: CanFrame, protocol: ProtocolConfig) -> bool:
    """Whether the controller's filters (:func:`~spray_hil.drivers.can_drive.listen_filters`) pass the frame."""
    from spray_hil.drivers.can_drive import listen_filters

    ids = {f["can_id"] for f in listen_filters(protocol)}
    return frame.is_error_frame or (not frame.is_extended_id and frame.arbitration_id in ids)


class BusSniffer:
    """A raw client on the hub that keeps every frame it is delivered, in order."""

    def __init__(self, port: int, host: str = rig.LOOPBACK, channel: str = rig.CHANNEL) -> None:
        from spray_hil.drivers.transport import TransportConfig, open_bus

        self._bus = open_bus(TransportConfig(interface="socketcand", host=host, port=port, channel=channel))
        self.frames: list[CanFrame] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sniffer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from spray_hil.drivers.transport import message_to_frame

        while not self._stop.is_set():
            msg = self._bus.recv(timeout=0.05)
            if msg is not None:
                self.frames.append(message_to_frame(msg, time.monotonic_ns()))

    def settle(self, expected: int, timeout_s: float = 30.0) -> bool:
        """Wait until it holds ``expected`` frames; False on timeout."""
        try:
            rig.wait_until(lambda: len(self.frames) >= expected, timeout_s, f"{expected} sniffed frames", poll_s=0.05)
        except SprayHilError:
            return False
        return True

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._bus.shutdown()

    def __enter__(self) -> BusSniffer:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


@dataclass
class FrameAccount:
    """The comparison of a flight log with the hub's counts for the controller's connection."""

    log_tx: int
    log_rx: int
    hub_frames_in: int
    hub_delivered: int
    joined_at: int | None
    tail: list[str]
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _run_start(needle: list[FrameKey], hay: list[FrameKey]) -> int | None:
    """Where ``needle`` occurs as a contiguous run in ``hay`` (first occurrence), else None."""
    if not needle:
        return 0
    first = needle[0]
    for start in range(len(hay) - len(needle) + 1):
        if hay[start] == first and hay[start:start + len(needle)] == needle:
            return start
    return None


def account_frames(logged: Sequence[tuple[str, CanFrame]], sniffed: Sequence[CanFrame],
                   ctrl_client: dict[str, Any], protocol: ProtocolConfig) -> FrameAccount:
    """Check the rule of the module docstring, item 2 (``logged``: (direction, frame) in log order)."""
    tx = [f for d, f in logged if d == "tx"]
    rx = [f for d, f in logged if d == "rx"]
    ours = controller_ids(protocol)
    others = [f for f in sniffed if not sent_by_controller(f, ours) and heard_by_controller(f, protocol)]
    delivered = int(ctrl_client["frames_out"]) + int(ctrl_client["error_frames_out"])
    acc = FrameAccount(len(tx), len(rx), int(ctrl_client["frames_in"]), delivered, None, [])
    if len(tx) != acc.hub_frames_in:
        acc.problems.append(f"log tx {len(tx)} != hub frames_in {acc.hub_frames_in} of the controller's connection")
    start = _run_start([frame_key(f) for f in rx], [frame_key(f) for f in others])
    if start is None:
        acc.problems.append("the log's rx frames are not a contiguous run of the frames the hub delivered")
    else:
        acc.joined_at = start
        tail = others[start + len(rx):start + delivered]
        acc.tail = [f"0x{f.arbitration_id:03X}{' error' if f.is_error_frame else ''}" for f in tail]
        if len(rx) + len(tail) != delivered:
            acc.problems.append(f"log rx {len(rx)} + tail {len(tail)} != hub delivered {delivered}")
        if len(tail) > MAX_TAIL:
            acc.problems.append(f"{len(tail)} frames delivered after the controller's last receive")
    stamps = [f.timestamp_ns for _, f in logged]
    if any(b < a for a, b in zip(stamps, stamps[1:])):
        acc.problems.append("logged frame timestamps go backwards")
    return acc


def controller_client(stats: dict[str, Any], ids_before: set[int], channel: str = rig.CHANNEL) -> dict[str, Any]:
    """The hub connection the controller opened: the one bus client that is new since ``ids_before``."""
    new = [c for c in stats["clients"] if c["channel"] == channel and c["id"] not in ids_before]
    if len(new) != 1:
        raise SprayHilError(f"expected one new client on {channel}, found {len(new)}: {new}")
    return dict(new[0])


# ------------------------------------------------------------------------ memory

def mcap_index_kib_per_min(log_path: Path, duration_s: float) -> float:
    """Growth the MCAP writer's in-memory chunk index explains: chunks × bytes per index entry."""
    import pickle
    import tracemalloc

    from mcap.reader import make_reader

    with open(log_path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = summary.chunk_indexes if summary is not None else []
    if not chunks:
        return 0.0
    sample = chunks[:500]
    tracemalloc.start()
    copies = [pickle.loads(pickle.dumps(c)) for c in sample]
    size, _ = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    del copies
    return len(chunks) * size / len(sample) / 1024.0 / (duration_s / 60.0)


def slope_kib_per_min(samples: Sequence[tuple[float, int]]) -> float:
    """Least-squares slope of (seconds, KiB) samples, in KiB per minute (nan if < 3 samples)."""
    if len(samples) < 3:
        return math.nan
    t, kib = np.array(samples, dtype=float).T
    return float(np.polyfit(t, kib, 1)[0]) * 60.0


class RssSampler:
    def __init__(self, pid: int, every_s: float) -> None:
        self.samples: list[tuple[float, int]] = []
        self._pid, self._every = pid, every_s
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self._every):
            kib = rss_kib(self._pid)
            if kib is None:
                return
            self.samples.append((time.monotonic() - self._t0, kib))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


# ------------------------------------------------------------------------- soak

@dataclass
class Check:
    name: str
    ok: bool
    detail: str


def _run_rig(args: argparse.Namespace, out: Path, duration_s: float) -> dict[str, Any]:
    """Start everything, run the controller to the end, collect what the checks need."""
    from spray_hil.virtual_bus.client import query_stats

    common = ["--config", str(args.config)] if args.config else []
    common += ["--rate", str(args.rate)] if args.rate else []
    host = rig.LOOPBACK
    attached = getattr(args, "layout", "attached") == "attached"
    drive_args = ["--scenario", args.scenario, "--faults", str(args.faults), *common]
    if attached:  # the drives on the hub's own bus, in one process (drive-sim --host-bus)
        hub, port = rig.start_attached("realtime", *drive_args, log_dir=out)
    else:
        hub, port = rig.start_hub("--faults", str(args.faults), log_dir=out)
    drives: rig.Child | None = hub if attached else None
    try:
        with BusSniffer(port) as sniffer:
            sniffer_ids = {c["id"] for c in query_stats(host, port)["clients"] if c["channel"] == rig.CHANNEL}
            if not attached:
                drives = rig.start_drives(port, "realtime", *drive_args, log_dir=out)
            ids_before = {c["id"] for c in query_stats(host, port)["clients"]}
            log = out / "soak.mcap"
            ctrl = rig.start_controller(port, "realtime", "--scenario", args.scenario, "--duration", str(duration_s),
                                        "--log", str(log), "--telemetry-port", str(rig.free_port()), *common,
                                        log_dir=out)
            sampler = RssSampler(ctrl.pid, args.sample_s)
            t0 = time.monotonic()
            deadline = t0 + duration_s * 1.5 + 120
            while ctrl.running() and time.monotonic() < deadline:
                time.sleep(1.0)
                if not args.quiet and int(time.monotonic() - t0) % 60 == 0 and sampler.samples:
                    print(f"soak: {time.monotonic() - t0:5.0f} s, controller RSS {sampler.samples[-1][1] / 1024:.1f} MiB",
                          file=sys.stderr, flush=True)
            ran = ctrl.stop(timeout_s=30.0)
            sampler.stop()
            with_ctrl_gone = query_stats(host, port)
            assert drives is not None
            # attached, the drives are the hub: its counts are read before it stops
            drive_rc = 0 if attached else drives.stop(timeout_s=30.0).returncode
            final = query_stats(host, port)
            sniff = next(c for c in final["clients"] if c["id"] in sniffer_ids)
            expected = sniff["frames_out"] + sniff["error_frames_out"]
            settled = sniffer.settle(expected)
            sniffed = list(sniffer.frames)
        if attached:
            drive_rc = drives.stop(timeout_s=30.0).returncode
    finally:
        if drives is not None:
            drives.stop()
        hub.stop()
    _, drive_summary = rig.bus_summary(hub, drives, attached) if drives else ({}, {})
    return {"log": log, "summary": rig.last_json(ran.stdout), "controller_rc": ran.returncode,
            "drives": drive_summary, "drive_rc": drive_rc, "hub": final,
            "ctrl_client": controller_client(with_ctrl_gone, ids_before), "sniffer_client": sniff,
            "sniffer_settled": settled, "sniffed": sniffed, "rss": sampler.samples}


def run_soak(args: argparse.Namespace) -> tuple[list[Check], dict[str, Any]]:
    from spray_hil.config import resolve_config
    from spray_hil.runtime.logread import read_log

    cfg = resolve_config(str(args.config) if args.config else None)
    hil = cfg.hil
    rate = float(args.rate or cfg.controller.rate_hz)
    duration_s = args.minutes * 60.0
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    rig = _run_rig(args, out, duration_s)
    summary, checks = rig["summary"], []
    timing = summary.get("timing") or {}
    periods = round(duration_s * rate)
    checks.append(Check("run", rig["controller_rc"] == 0 and summary.get("fault") == "" and
                        timing.get("cycles", 0) + timing.get("overruns", 0) == periods,
                        f"exit {rig['controller_rc']}, fault {summary.get('fault')!r}, cycles {timing.get('cycles')} "
                        f"+ overruns {timing.get('overruns')} of {periods} periods"))

    log = read_log(rig["log"])
    stats = log.stats or {}
    dropped = sum((stats.get("dropped") or {}).values())
    checks.append(Check("log complete", not log.truncated and summary.get("recorder_failed") is None and dropped == 0
                        and not log.decode_errors and len(log.states) == timing.get("cycles"),
                        f"truncated={log.truncated}, recorder_failed={summary.get('recorder_failed')}, "
                        f"dropped={dropped}, states={len(log.states)} for {timing.get('cycles')} cycles"))
    acc = account_frames([(f.direction, f.frame) for f in log.frames], rig["sniffed"], rig["ctrl_client"],
                         hil.protocol)
    invalid = ((summary.get("drive_health") or {}).get("rejected") or {}).get("invalid_frame", 0)
    sniff = rig["sniffer_client"]
    if invalid:
        acc.problems.append(f"{invalid} received frames the driver could not convert (not in the log)")
    if not rig["sniffer_settled"] or sniff["queue_drops"]:
        acc.problems.append(f"the sniffer's reference is incomplete ({len(rig['sniffed'])} of "
                            f"{sniff['frames_out'] + sniff['error_frames_out']}, queue_drops {sniff['queue_drops']})")
    checks.append(Check("frames", acc.ok,
                        f"log tx {acc.log_tx} == hub frames_in {acc.hub_frames_in}; log rx {acc.log_rx} + tail "
                        f"{len(acc.tail)} == hub delivered {acc.hub_delivered} (frames_out "
                        f"{rig['ctrl_client']['frames_out']} + error_frames_out {rig['ctrl_client']['error_frames_out']})"
                        + (f"; PROBLEMS: {'; '.join(acc.problems)}" if acc.problems else "")))

    warmup_s = min(60.0, 0.25 * duration_s)
    # after warm-up, and only while the loop runs (at the end the trace becomes arrays, metrics, a summary)
    samples = [s for s in rig["rss"] if warmup_s <= s[0] <= duration_s]
    slope = slope_kib_per_min(samples)
    # The MCAP writer must keep one chunk index per chunk until it writes the file's summary at
    # close: that growth is the format's, measured here from the log itself; everything else
    # (the loop's buffers are allocated and touched up front) must be flat.
    index = mcap_index_kib_per_min(Path(rig["log"]), duration_s)
    judged = slope - index
    checks.append(Check("memory", math.isfinite(judged) and judged <= args.max_rss_slope_kib_min,
                        f"VmRSS slope {slope:+.0f} KiB/min after {warmup_s:.0f} s warm-up ({len(samples)} samples, "
                        f"{samples[0][1] / 1024 if samples else math.nan:.1f} -> "
                        f"{samples[-1][1] / 1024 if samples else math.nan:.1f} MiB); the MCAP writer's chunk index "
                        f"accounts for {index:+.0f} KiB/min; the rest {judged:+.0f} <= {args.max_rss_slope_kib_min:g}"))
    channel = (rig["hub"].get("channels") or {}).get("can0", {})
    report = {
        "minutes": args.minutes, "rate_hz": rate, "scenario": args.scenario, "faults": str(args.faults),
        "config": str(args.config or "asr"),
        "checks": [asdict(c) for c in checks], "passed": all(c.ok for c in checks),
        "timing": timing, "drive_health": summary.get("drive_health"), "telemetry": summary.get("telemetry"),
        "recorder": stats, "log_bytes": rig["log"].stat().st_size,
        "metrics": {k: v for k, v in summary.items() if isinstance(v, (int, float)) and not isinstance(v, bool)},
        "frames": asdict(acc), "hub_faults": channel.get("faults"), "bus_load": channel.get("bus_load"),
        "drives": {k: rig["drives"].get(k) for k in ("frames_rx", "frames_tx", "syncs", "late_syncs", "stall", "states", "faults")},
        "rss": {"slope_kib_per_min": slope, "mcap_index_kib_per_min": index, "warmup_s": warmup_s,
                "samples": rig["rss"]},
    }
    (out / "soak-report.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
    return checks, report


def _print_report(checks: list[Check], report: dict[str, Any]) -> None:
    t = report["timing"] or {}
    print(f"soak: {report['minutes']:g} min at {report['rate_hz']:g} Hz, scenario {report['scenario']}, "
          f"faults {report['faults']}")
    if t:
        j, lat = t["jitter_us"], t["latency_us"]
        print(f"loop: {t['cycles']} cycles, achieved {t['achieved_rate_hz']:.2f} Hz, overruns {t['overruns']}, "
              f"missed feedback {t['missed_feedback']}, jitter p50/p99/max {j['p50']:.0f}/{j['p99']:.0f}/"
              f"{j['max']:.0f} µs, cmd->feedback p50/p99 {lat['p50']:.0f}/{lat['p99']:.0f} µs, "
              f"CPU {t['cpu_us_per_cycle']:.0f} µs/cycle")
    print(f"bus: load {100 * (report['bus_load'] or 0):.1f} %, faults {report['hub_faults']}; "
          f"log {report['log_bytes'] / 1e6:.1f} MB; tail {report['frames']['tail']}")
    stall = (report.get("drives") or {}).get("stall")
    if stall:
        print(f"drives: {report['drives'].get('late_syncs')} SYNCs handled half a period late or more; the latest "
              f"{stall['worst_sync_lag_us']:.0f} µs after its time on the bus, {stall['gap_us']:.0f} µs after the "
              f"SYNC before it, the process's CPU {stall['gap_cpu_us']:.0f} µs of them and the garbage collector's "
              f"{stall['gap_gc_us']:.0f}: {stall['verdict']}")
    for c in checks:
        print(f"[{'PASS' if c.ok else 'FAIL'}] {c.name}: {c.detail}")
    print("soak: PASSED" if report["passed"] else "soak: FAILED")


def _without_latency(script: str, out: Path) -> Path:
    """A copy of the fault script (a file or a built-in name) without its ``latency`` rules (validated as the hub will)."""
    import yaml

    from spray_hil.resources import fault_script_source
    from spray_hil.virtual_bus.faults import load_fault_script

    text, source = fault_script_source(script)
    data = yaml.safe_load(text)
    data.pop("latency", None)
    data["description"] = f"{data.get('description', source)} (latency rules stripped by tools/soak.py)"
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{Path(script).stem}-no-latency.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    load_fault_script(path)
    return path


def main(argv: list[str] | None = None) -> int:
    from spray_hil.cli.common import SCENARIOS, Bounded, Parser, bounded_help
    from spray_hil.cli.common import RATE_HZ as rate_hz

    minutes, sample_s, slope_kib = Bounded(False, 0.0, 1440.0, lo_open=True), Bounded(False, 0.0, 600.0, lo_open=True), \
        Bounded(False, 0.0, 1e7)
    p = Parser(prog="tools/soak.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=minutes, default=10.0, help=bounded_help("run length (default 10)", minutes))
    p.add_argument("--faults", default="realistic", metavar="FILE|NAME",
                   help="fault script, a file or a built-in name (default realistic)")
    p.add_argument("--config", type=Path, default=None, help="run config (default asr)")
    p.add_argument("--scenario", choices=SCENARIOS, default="circle", help="bounded in space for long runs (default circle)")
    p.add_argument("--rate", type=rate_hz, default=None, help=bounded_help("control rate override [Hz]", rate_hz))
    p.add_argument("--out", type=Path, default=None, help="default out/soak/<time>")
    p.add_argument("--sample-s", type=sample_s, default=2.0, help=bounded_help("VmRSS sampling period [s]", sample_s))
    p.add_argument("--max-rss-slope-kib-min", type=slope_kib, default=256.0,
                   help=bounded_help("the memory check's limit [KiB/min]", slope_kib))
    p.add_argument("--strip-latency", action="store_true",
                   help="drop the script's latency rules (the hub cannot emulate sub-millisecond latency: "
                        "asyncio's epoll waits round up to 1 ms, so 100 µs becomes ~1.3 ms per hop)")
    p.add_argument("--relaxed", action="store_true",
                   help="loop/watchdog timing of the real-time tests (feedback wait 2 periods, 50 missed, 250 ms "
                        "stall, 300 ms watchdog): for a shared, noisy machine; the default is the config's own")
    p.add_argument("--layout", choices=rig.LAYOUTS, default="attached",
                   help="attached (default): the drives on the hub's own bus in one process; separate: two processes")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true", help="print the report JSON instead of text")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = Path("out") / "soak" / time.strftime("%Y%m%dT%H%M%S")
    from spray_hil.drivers.transport import quiet_socketcand_logger

    quiet_socketcand_logger()  # the sniffer reads through python-can's socketcand client
    try:
        if args.strip_latency:
            args.faults = _without_latency(args.faults, args.out)
        from spray_hil.virtual_bus.faults import load_fault_script

        load_fault_script(args.faults)  # a bad script fails here with one line, not in the hub
        if args.relaxed:
            args.config = rig.config_with_hil(args.config, rig.RELAXED_HIL, args.out)
        checks, report = run_soak(args)
    except (OSError, SprayHilError) as exc:
        print(f"soak: the rig failed: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({k: v for k, v in report.items() if k != "rss"} | {"rss_slope": report["rss"]["slope_kib_per_min"]},
                         default=str))
    else:
        _print_report(checks, report)
        print(f"report: {args.out / 'soak-report.json'}")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
