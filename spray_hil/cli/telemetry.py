"""``spray-hil telemetry``: watch a running controller's live state over Zenoh.

Shows a refreshing table (one column per robot), or prints one JSON line per
LoopState message with ``--json``. The table's "age at viewer" row is this
machine's wall clock minus the sample's Zenoh timestamp (the wall-clock time the
controller's loop handed the state over; :mod:`spray_hil.runtime.telemetry`):
the loop -> viewer latency when both clocks agree. ``--query status|config|schema`` asks the
controller's queryables once and prints each reply as a JSON line.

Exit status: 0 done, 1 bad arguments/config, 2 nothing arrived within
``--timeout`` (or ``--count`` not reached), 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from spray_hil.cli.common import COUNT, TIMEOUT_S, Parser, bounded_help
from spray_hil.errors import ConfigError, FrameError
from spray_hil.state import LoopState, from_json_dict

if TYPE_CHECKING:
    import zenoh

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
_INBOX_SIZE = 10_000
EXIT_OK, EXIT_ERROR, EXIT_TIMEOUT, EXIT_INTERRUPTED = 0, 1, 2, 130


class _Parser(Parser):
    error_status = EXIT_ERROR  # this command's documented status for bad arguments


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="spray-hil telemetry", description=__doc__.split("\n\n")[0])
    p.add_argument("--robot", default=None, help="robot name (default: every robot)")
    p.add_argument("--prefix", default="spray_hil", help="key prefix (default: spray_hil)")
    p.add_argument("--json", action="store_true", help="one JSON line per message instead of a table")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"Zenoh endpoint to connect to, repeatable (default {DEFAULT_CONNECT})")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="your own Zenoh json5 config (then used as is; --connect still applies)")
    p.add_argument("--count", type=COUNT, default=None, metavar="N", help=bounded_help("exit after N messages", COUNT))
    p.add_argument("--timeout", type=TIMEOUT_S, default=None, metavar="S",
                   help=bounded_help("exit with status 2 if no message arrives for S seconds", TIMEOUT_S))
    p.add_argument("--query", choices=("status", "config", "schema"), default=None,
                   help="ask a queryable once, print the replies as JSON lines, exit")
    return p


def _session(args: argparse.Namespace) -> zenoh.Session:
    from spray_hil.runtime.telemetry import open_session, zenoh_config

    connect = args.connect or ([] if args.zenoh_config else [DEFAULT_CONNECT])
    config = zenoh_config(mode="peer", listen=(), connect=connect, config_file=args.zenoh_config)
    if args.zenoh_config is not None and args.connect:
        config.insert_json5("connect/endpoints", json.dumps(args.connect))
    return open_session(config, "spray-hil telemetry")


def _key(args: argparse.Namespace, leaf: str) -> str:
    return f"{args.prefix}/{args.robot or '*'}/{leaf}"


Received = tuple[bytes, int | None, int]  # payload, Zenoh timestamp (Unix ns), received (Unix ns)


def _receive(session: zenoh.Session, key: str, timeout_s: float | None) -> Iterator[Received | None]:
    """Yield (payload, stamp, received) per sample; yield None when ``timeout_s`` passed without one."""
    from spray_hil.runtime.telemetry import sample_unix_ns

    # The Zenoh callback only enqueues; the main thread waits in short slices so
    # that Ctrl-C is handled promptly.
    inbox: queue.Queue[Received] = queue.Queue(maxsize=_INBOX_SIZE)

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            inbox.put_nowait((sample.payload.to_bytes(), sample_unix_ns(sample), time.time_ns()))
        except queue.Full:
            pass  # a slow terminal loses samples rather than memory

    subscriber = session.declare_subscriber(key, on_sample)
    try:
        last = time.monotonic()
        while True:
            try:
                payload = inbox.get(timeout=0.1)
            except queue.Empty:
                if timeout_s is not None and time.monotonic() - last >= timeout_s:
                    yield None
                    return
                continue
            last = time.monotonic()
            yield payload
    finally:
        subscriber.undeclare()


def _decode(payload: bytes, err: TextIO) -> tuple[dict[str, Any], LoopState] | None:
    try:
        d = json.loads(payload)
        return d, from_json_dict(d)
    except (ValueError, FrameError) as exc:
        print(f"spray-hil telemetry: skipped a malformed state message: {exc}", file=err)
        return None


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:+.4f}"
    return str(value)


def _age(ages_ns: dict[str, int | None], robot: str) -> str:
    age = ages_ns.get(robot)
    return "-" if age is None else f"{age / 1e6:.1f}"


def _table(latest: dict[str, LoopState], counts: dict[str, int],
           ages_ns: dict[str, int | None] | None = None) -> Any:
    from rich.table import Table

    table = Table(title="spray-hil telemetry", expand=False)
    table.add_column("field")
    robots = sorted(latest)
    for robot in robots:
        table.add_column(robot, justify="right")
    rows: list[tuple[str, Any]] = [
        ("messages", lambda s, r: counts[r]),
        ("age at viewer [ms]", lambda s, r: _age(ages_ns or {}, r)),
        ("t [s]", lambda s, r: f"{s.t_ns / 1e9:.3f}"),
        ("cycle", lambda s, r: s.cycle),
        ("controller / scenario", lambda s, r: f"{s.controller} / {s.scenario}"),
        ("pose x, y [m], θ [rad]", lambda s, r: f"{s.x_m:+.3f} {s.y_m:+.3f} {s.theta_rad:+.3f}"),
        ("ref  x, y [m], θ [rad]",
         lambda s, r: f"{s.ref_x_m:+.3f} {s.ref_y_m:+.3f} {s.ref_theta_rad:+.3f}"),
        ("position error [m]", lambda s, r: _fmt(s.position_error_m)),
    ]
    for side in ("left", "right"):
        rows += [
            (f"{side} U [V] / I [A]",
             lambda s, r, w=side: f"{getattr(s, w).voltage_v:+.2f} / {getattr(s, w).current_a:+.2f}"),
            (f"{side} wheel ω [rad/s]", lambda s, r, w=side: _fmt(getattr(s, w).wheel_speed_rad_s)),
            (f"{side} error [rad] / s", lambda s, r, w=side:
             f"{getattr(s, w).error_rad:+.4f} / {getattr(s, w).sliding_s:+.3f}"),
            (f"{side} drive", lambda s, r, w=side:
             f"{getattr(s, w).drive_state} flags=0x{getattr(s, w).fault_flags:X}"),
        ]
    rows += [
        ("period / jitter [µs]", lambda s, r: f"{s.period_ns / 1e3:.0f} / {s.jitter_ns / 1e3:+.0f}"),
        ("latency / compute [µs]",
         lambda s, r: f"{s.latency_ns / 1e3:.0f} / {s.compute_ns / 1e3:.0f}"),
        ("overruns", lambda s, r: s.overruns),
        ("safe state", lambda s, r: "[bold red]YES[/]" if s.safe_state else "no"),
        ("fault", lambda s, r: f"[bold red]{s.fault}[/]" if s.fault else "-"),
    ]
    for label, cell in rows:
        table.add_row(label, *(str(cell(latest[r], r)) for r in robots))
    return table


def _watch(args: argparse.Namespace, session: zenoh.Session, out: TextIO, err: TextIO) -> int:
    key = _key(args, "state")
    received = 0
    latest: dict[str, LoopState] = {}
    counts: dict[str, int] = {}
    ages_ns: dict[str, int | None] = {}
    live = None
    if not args.json:
        from rich.console import Console
        from rich.live import Live

        live = Live(_table(latest, counts), console=Console(file=out), refresh_per_second=10)
        live.start()
    try:
        for item in _receive(session, key, args.timeout):
            if item is None:
                what = f"after {received} message(s)" if received else "at all"
                print(f"spray-hil telemetry: no state on {key} for {args.timeout:g} s ({what}); "
                      "is the controller running with telemetry enabled, and is --connect "
                      "its listen endpoint?", file=err)
                return EXIT_TIMEOUT
            payload, stamp_ns, received_ns = item
            decoded = _decode(payload, err)
            if decoded is None:
                continue
            d, state = decoded
            received += 1
            if args.json:
                out.write(json.dumps(d, separators=(",", ":")) + "\n")
                out.flush()
            else:
                latest[state.robot] = state
                counts[state.robot] = counts.get(state.robot, 0) + 1
                ages_ns[state.robot] = None if stamp_ns is None else received_ns - stamp_ns
                assert live is not None
                live.update(_table(latest, counts, ages_ns))
            if args.count is not None and received >= args.count:
                return EXIT_OK
    finally:
        if live is not None:
            live.stop()
    return EXIT_OK  # pragma: no cover - _receive only ends via timeout


def _query(args: argparse.Namespace, session: zenoh.Session, out: TextIO, err: TextIO) -> int:
    key = _key(args, "schema/*" if args.query == "schema" else args.query)
    deadline = time.monotonic() + (args.timeout if args.timeout is not None else 10.0)
    # The peer link may still be coming up: ask again until a reply or the deadline.
    while True:
        replies = 0
        for reply in session.get(key, timeout=1.0):
            if reply.ok is not None:
                text = reply.ok.payload.to_string()
                out.write(json.dumps({"key": str(reply.ok.key_expr), "value": json.loads(text)},
                                     separators=(",", ":")) + "\n")
            else:
                assert reply.err is not None
                out.write(json.dumps({"key": key, "error": reply.err.payload.to_string()}) + "\n")
            replies += 1
        out.flush()
        if replies:
            return EXIT_OK
        if time.monotonic() >= deadline:
            print(f"spray-hil telemetry: no reply from {key}", file=err)
            return EXIT_TIMEOUT


def main(argv: list[str] | None = None, *, out: TextIO | None = None,
         err: TextIO | None = None) -> int:
    out = out or sys.stdout
    err = err or sys.stderr
    args = build_parser().parse_args(argv)
    from spray_hil.runtime.telemetry import validate_robot_name

    try:
        if args.robot is not None:
            validate_robot_name(args.robot)
        if args.count is not None and args.count < 1:
            raise ConfigError(f"--count must be >= 1, got {args.count}")
        if args.timeout is not None and not args.timeout > 0:
            raise ConfigError(f"--timeout must be > 0 seconds, got {args.timeout}")
        session = _session(args)
    except ConfigError as exc:
        print(f"spray-hil telemetry: error: {exc}", file=err)
        return EXIT_ERROR
    try:
        if args.query is not None:
            return _query(args, session, out, err)
        return _watch(args, session, out, err)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK  # e.g. piped into `head`
    finally:
        session.close()


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    # listed in `spray-hil --help`; spray_hil.cli.main hands `telemetry ARGS` to main() before parsing
    sub.add_parser("telemetry", help=__doc__.splitlines()[0].split(": ", 1)[1], add_help=False)


if __name__ == "__main__":
    raise SystemExit(main())
