"""Benchmark telemetry and recording at a 1 kHz loop (a measurement, not a test).

Measures, in one run on this machine:
  * cost of one ``TelemetryPublisher.offer()``, of the recorder's ``log_*()``
    calls and of the live Foxglove sink's ``log_state()`` (50 Hz, with a
    foxglove.websocket.v1 client subscribed to every topic when ``websockets``
    is installed) as seen by the loop thread (median / p99, µs; timer overhead
    subtracted);
  * loop wake-up lateness at 1 kHz without and with telemetry + recording +
    Foxglove running in the same process (their background threads share the GIL);
  * end-to-end latency loop -> subscriber in another process over
    tcp/127.0.0.1 (p50 / p99, µs): the subscriber's wall clock minus the
    sample's Zenoh timestamp, as any subscriber measures it;
  * MCAP bytes per minute at 1 kHz with 5 CAN frames per cycle.

Usage: python -m spray_hil.bench.telemetry [--seconds S] [--json]
``run_benchmark(seconds)`` returns the figures as a dict (for ``spray-hil bench telemetry``).
"""

from __future__ import annotations

import dataclasses
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from spray_hil.errors import SprayHilError
from spray_hil.frames import CanFrame
from spray_hil.runtime.recorder import FlightRecorder
from spray_hil.runtime.telemetry import TelemetryConfig, TelemetryPublisher
from spray_hil.state import example_state

LOOP_HZ = 1000.0
PERIOD_NS = 1_000_000
FRAMES_PER_CYCLE = 5

SUBSCRIBER = r"""
import json, sys, time, zenoh
n = int(sys.argv[2])
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints", "[]")
c.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
lat = []
def on(sample):
    now = time.time_ns()
    d = json.loads(sample.payload.to_bytes())
    if d["cycle"] >= 0 and sample.timestamp is not None:
        lat.append(now - sample.timestamp.get_time_as_ntp64().as_nanos())
with zenoh.open(c) as s:
    s.declare_subscriber("spray_hil/*/state", on)
    print("ready", flush=True)
    while len(lat) < n:
        time.sleep(0.01)
with open(sys.argv[3], "w") as f:  # not stdout: a long line would fill the pipe
    json.dump(lat[:n], f)
"""


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def _summary_us(values_ns: list[float]) -> dict[str, float]:
    return {"p50_us": statistics.median(values_ns) / 1e3, "p99_us": _pct(values_ns, 0.99) / 1e3,
            "max_us": max(values_ns) / 1e3, "n": len(values_ns)}


def _timer_overhead_ns() -> float:
    samples = []
    for _ in range(20000):
        t0 = time.perf_counter_ns()
        samples.append(time.perf_counter_ns() - t0)
    return statistics.median(samples)


def _loop(cycles: int, body: Callable[[int, int], None]) -> list[float]:
    """Run ``body(cycle, t_ns)`` at 1 kHz; return wake-up lateness per cycle (ns)."""
    lateness = []
    deadline = time.monotonic_ns()
    for cycle in range(cycles):
        deadline += PERIOD_NS
        delay = deadline - time.monotonic_ns()
        if delay > 0:
            time.sleep(delay / 1e9)
        now = time.monotonic_ns()
        lateness.append(float(now - deadline))
        body(cycle, now)
    return lateness


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class _FoxgloveReader:
    """A foxglove.websocket.v1 client in a thread, subscribed to every channel, counting messages."""

    def __init__(self, url: str) -> None:
        from websockets.sync.client import connect

        self._connection = connect(url, subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"])  # type: ignore[list-item]
        self._ws = self._connection.__enter__()
        self.received = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        subscribed = 0
        try:
            for raw in self._ws:
                if isinstance(raw, bytes):
                    self.received += 1
                    continue
                msg = json.loads(raw)
                if msg["op"] == "advertise":
                    subs = [{"id": subscribed + k, "channelId": c["id"]} for k, c in enumerate(msg["channels"])]
                    subscribed += len(subs)
                    self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        except Exception:  # noqa: BLE001 - the connection closes at the end of the benchmark
            return

    def close(self) -> None:
        self._connection.__exit__(None, None, None)
        self._thread.join(timeout=5.0)


def _foxglove() -> tuple[Any, Any]:
    """(sink, reader) for the benchmark, or (None, None) without the foxglove extra."""
    try:
        from spray_hil.runtime.foxglove import FoxgloveSettings, FoxgloveSink

        sink = FoxgloveSink(FoxgloveSettings(port=0, rate_hz=50.0), "bench", LOOP_HZ)
    except (ImportError, SprayHilError):
        return None, None
    try:
        reader = _FoxgloveReader(sink.url)
    except ImportError:
        reader = None
    else:
        deadline = time.monotonic() + 30.0
        while reader.received == 0 and time.monotonic() < deadline:  # until the client subscribed
            sink.log_state(example_state())
            time.sleep(0.001)
    return sink, reader


def bench_costs(seconds: float, workdir: Path) -> dict[str, Any]:
    cycles = int(seconds * LOOP_HZ)
    overhead = _timer_overhead_ns()
    base_state = example_state()
    frames = [CanFrame(0x100 + k, bytes(range(8)), timestamp_ns=0) for k in range(FRAMES_PER_CYCLE)]
    baseline = _loop(cycles, lambda c, t: None)

    offer_ns: list[float] = []
    log_state_ns: list[float] = []
    log_frame_ns: list[float] = []
    foxglove_ns: list[float] = []
    mcap = workdir / "bench.mcap"
    tcfg = TelemetryConfig(listen=(_free_endpoint(),), rate_hz=50.0)
    fox, reader = _foxglove()
    with TelemetryPublisher(tcfg, "bench", LOOP_HZ) as pub, \
            FlightRecorder(mcap, config_json={"bench": True}, dbc_text=None) as rec:

        def body(cycle: int, t_ns: int) -> None:
            state = dataclasses.replace(base_state, cycle=cycle, t_ns=t_ns)
            stamped = [dataclasses.replace(f, timestamp_ns=t_ns + k) for k, f in enumerate(frames)]
            t0 = time.perf_counter_ns()
            pub.offer(state)
            t1 = time.perf_counter_ns()
            rec.log_state(state)
            t2 = time.perf_counter_ns()
            for k, f in enumerate(stamped):
                rec.log_frame("tx" if k < 2 else "rx", f)
            t3 = time.perf_counter_ns()
            if fox is not None:
                fox.log_state(state)
                foxglove_ns.append(time.perf_counter_ns() - t3 - overhead)
            offer_ns.append(t1 - t0 - overhead)
            log_state_ns.append(t2 - t1 - overhead)
            log_frame_ns.append((t3 - t2 - overhead) / FRAMES_PER_CYCLE)

        try:
            loaded = _loop(cycles, body)
        finally:
            if reader is not None:
                reader.close()
            if fox is not None:
                fox.close()
    stats = rec.stats()
    size = mcap.stat().st_size
    return {
        "cycles": cycles,
        "offer": _summary_us(offer_ns),
        "log_state": _summary_us(log_state_ns),
        "log_frame": _summary_us(log_frame_ns),
        "lateness_baseline": _summary_us(baseline),
        "lateness_with_telemetry_recorder_foxglove": _summary_us(loaded),
        "foxglove_log_state": _summary_us(foxglove_ns) if foxglove_ns else None,
        "foxglove": None if fox is None else {**dataclasses.asdict(fox.stats()),
                                              "client_messages": None if reader is None else reader.received},
        "recorder_dropped": dict(stats.dropped),
        "mcap_bytes_per_minute": size * 60.0 / seconds,
        "mcap_bytes": size,
    }


def bench_latency(seconds: float, rate_hz: float, workdir: Path, max_delay_s: float | None = None) -> dict[str, Any]:
    """Loop -> subscriber latency; ``max_delay_s`` None: the shipped batching of wake-ups, 0: each sample at once."""
    endpoint = _free_endpoint()
    n = max(50, int(seconds * rate_hz))
    result_file = workdir / f"latency_{rate_hz:g}_{max_delay_s}.json"
    batching = {} if max_delay_s is None else {"max_delay_s": max_delay_s}
    cfg = TelemetryConfig(listen=(endpoint,), rate_hz=rate_hz, queue_size=1024, **batching)
    with TelemetryPublisher(cfg, "bench", LOOP_HZ) as pub:
        child = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, str(n),
                                  str(result_file)], stdout=subprocess.PIPE, text=True)
        assert child.stdout is not None
        child.stdout.readline()  # "ready"
        base = example_state()
        # warm-up with negative cycles (ignored by the child) until the link is up
        _loop(1000, lambda c, t: pub.offer(dataclasses.replace(base, cycle=-1, t_ns=t)))
        cycle = 0

        def body(c: int, t_ns: int) -> None:
            nonlocal cycle
            pub.offer(dataclasses.replace(base, cycle=cycle, t_ns=time.monotonic_ns()))
            cycle += 1

        while child.poll() is None and cycle < 60 * n * LOOP_HZ / rate_hz:
            _loop(100, body)
        child.communicate(timeout=30)
    latencies = json.loads(result_file.read_text())
    return {"rate_hz": rate_hz, "max_delay_s": cfg.max_delay_s, **_summary_us([float(v) for v in latencies]),
            "dropped": pub.stats().dropped}


def run_benchmark(seconds: float = 5.0) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        return {"costs": bench_costs(seconds, Path(tmp)),
                "latency_50hz": bench_latency(seconds, 50.0, Path(tmp)),
                "latency_50hz_at_once": bench_latency(seconds, 50.0, Path(tmp), max_delay_s=0.0),
                "latency_1khz": bench_latency(seconds, 1000.0, Path(tmp))}


def _print_table(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    c = result["costs"]
    table = Table(title=f"telemetry + recorder at 1 kHz, {FRAMES_PER_CYCLE} frames/cycle "
                        f"({c['cycles']} cycles)")
    for col in ("measure", "p50 µs", "p99 µs", "max µs"):
        table.add_column(col, justify="right" if col != "measure" else "left")
    rows = [("offer() (telemetry 50 Hz)", c["offer"]), ("log_state()", c["log_state"]),
            ("log_frame() per frame", c["log_frame"]),
            ("loop lateness, idle process", c["lateness_baseline"]),
            ("Foxglove log_state() (50 Hz, client subscribed)", c["foxglove_log_state"]),
            ("loop lateness, telemetry + recorder + Foxglove", c["lateness_with_telemetry_recorder_foxglove"]),
            (f"latency loop->subscriber @ 50 Hz (wake-ups per {result['latency_50hz']['max_delay_s']:g} s)",
             result["latency_50hz"]),
            ("latency loop->subscriber @ 50 Hz (each sample at once)", result["latency_50hz_at_once"]),
            (f"latency loop->subscriber @ 1 kHz (wake-ups per {result['latency_1khz']['max_delay_s']:g} s)",
             result["latency_1khz"])]
    for name, s in rows:
        if s is None:
            table.add_row(name, "-", "-", "not installed (spray-hil[foxglove])")
            continue
        table.add_row(name, f"{s['p50_us']:.1f}", f"{s['p99_us']:.1f}", f"{s['max_us']:.1f}")
    console = Console()
    console.print(table)
    console.print(f"MCAP: {c['mcap_bytes_per_minute'] / 1e6:.2f} MB per minute "
                  f"(zstd, 128 KiB chunks); recorder drops: {c['recorder_dropped']}; "
                  f"telemetry drops @1 kHz: {result['latency_1khz']['dropped']}")


def main(argv: list[str] | None = None) -> int:
    from spray_hil.cli.common import DURATION_S, Parser, bounded_help

    parser = Parser(prog="spray-hil bench telemetry", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=DURATION_S, default=5.0,
                        help=bounded_help("seconds per measurement (default 5)", DURATION_S))
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    result = run_benchmark(args.seconds)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_table(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
