"""``spray-hil drive-sim``: the virtual drive pair as a CAN endpoint, the drive side of a HIL run.

The drives (:mod:`spray_hil.virtual_bus.drive_sim`, or the CiA 402 pair of
:mod:`spray_hil.virtual_bus.cia402_sim`) on a bus they join, or on the bus of a hub hosted in
this process (``--host-bus``). Apart from :mod:`spray_hil.cli.hil` (the controller's ``run`` and
``demo``) because it is the other process of the loop: what the two share is in
:mod:`spray_hil.cli.hil_common`.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from collections.abc import Callable
from typing import Any

from spray_hil.cli.common import PORT, SCENARIOS, SEED, SERVE_DURATION_S, bounded_help
from spray_hil.cli.hil_common import add_bus_args, apply_hil_realtime, transport_overrides, with_rate
from spray_hil.config import Config, resolve_config
from spray_hil.errors import BusError, ConfigError


def cmd_drive_sim(args: argparse.Namespace) -> int:
    from spray_hil.drivers.can_drive import drive_acceptance_filters
    from spray_hil.drivers.transport import open_bus, quiet_socketcand_logger
    from spray_hil.virtual_bus.drive_sim import VirtualDrives

    quiet_socketcand_logger()
    cfg = with_rate(resolve_config(args.config), args)
    if args.seed is not None:
        cfg = cfg.model_copy(update={"seed": args.seed})
    cfg = transport_overrides(cfg, args)
    hil = cfg.hil
    faults = None
    if args.faults:
        from spray_hil.virtual_bus.faults import load_fault_script

        faults = load_fault_script(args.faults)
    if hil.loop.driver == "cia402":
        return _serve_cia402(cfg, args, faults)
    if args.cia402_modes is not None or args.cia402_fault:
        raise ConfigError("drive-sim: --cia402-modes/--cia402-fault need a config with hil.loop.driver: cia402")
    if args.host_bus:
        if args.reconnect:
            raise ConfigError("drive-sim: --reconnect makes no sense with --host-bus (the bus lives in this process)")
        return _serve_on_own_hub(cfg, args, faults)
    if args.emulate_bitrate or args.tcp_only:
        raise ConfigError("drive-sim: --emulate-bitrate and --tcp-only are settings of the bus: give them with "
                          "--host-bus or to the hub")
    bus = open_bus(hil.transport, drive_acceptance_filters(hil.protocol))
    drives = VirtualDrives(bus, cfg, args.scenario, hil.protocol, hil.drive_logic, hil.loop.time_mode, faults=faults)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: drives.stop())
    realtime = apply_hil_realtime(hil, "drive-sim")
    print(f"drive-sim ready pid={os.getpid()} mode={hil.loop.time_mode} nodes={hil.protocol.node_ids}", flush=True)
    if args.reconnect:
        # a drive outlives its bus: short connect attempts so SIGTERM is honoured promptly
        retry = hil.transport.model_copy(update={"connect_timeout_ns": 50_000_000})
        return _serve_drives(drives, lambda: drives.serve_reconnecting(lambda: open_bus(retry), args.duration),
                             realtime, args.json)
    return _serve_drives(drives, lambda: drives.serve(args.duration), realtime, args.json)


def _serve_on_own_hub(cfg: Config, args: argparse.Namespace, faults: Any) -> int:
    """``drive-sim --host-bus``: the hub in this process, the drives attached to its bus (virtual_bus/attached.py).

    Clients (the controller, sniffers, ``spray-hil bus`` tools) connect to this process as to
    a hub (same handshake, same ready line); the drives skip the hub->drives hop and its
    wake-up. The fault script applies to both, as when hub and drives run apart.
    """
    import threading

    from spray_hil.drivers.can_drive import drive_acceptance_filters
    from spray_hil.virtual_bus.attached import LocalPort
    from spray_hil.virtual_bus.drive_sim import VirtualDrives
    from spray_hil.virtual_bus.fastlink_bus import filter_words
    from spray_hil.virtual_bus.hub import SocketcandHub

    hil = cfg.hil
    t = hil.transport
    if t.interface not in ("sprayhub", "socketcand"):
        raise ConfigError(f"drive-sim --host-bus serves the hub's protocols: --interface must be sprayhub or "
                          f"socketcand, got {t.interface!r}")
    port = LocalPort(t.channel, filters=filter_words(drive_acceptance_filters(hil.protocol)))
    drives = VirtualDrives(port, cfg, args.scenario, hil.protocol, hil.drive_logic, hil.loop.time_mode, faults=faults)
    # before the hub's thread starts: it inherits this thread's scheduling policy and priority
    realtime = apply_hil_realtime(hil, "drive-sim")
    listen = t.port if args.bus_port is None else args.bus_port
    hub = SocketcandHub(t.host, listen, bitrate_bps=t.bitrate_bps,
                        emulate_bitrate=args.emulate_bitrate, faults=faults, channels=[t.channel],
                        local_socket=not args.tcp_only)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    code = 0
    try:
        hub.start()
        hub.attach(port, drives)
        print(hub.ready_line(), flush=True)
        print(f"drive-sim ready pid={os.getpid()} mode={hil.loop.time_mode} nodes={hil.protocol.node_ids} "
              f"bus=attached", flush=True)
        stop.wait(args.duration)
    except BusError as exc:
        print(f"spray-hil drive-sim: {exc}", file=sys.stderr)
        code = 1
    finally:
        hub.close()
        drives.close()
    if port.errors:
        print(f"spray-hil drive-sim: {port.errors} failure(s) of the attached drives (logged above)", file=sys.stderr)
        code = code or 1
    if args.json:
        print(json.dumps({**drives.summary(), "realtime": realtime, "hub": hub.stats()}), flush=True)
    return code


def _serve_drives(drives: Any, serve: Callable[[], None], realtime: dict[str, Any], as_json: bool) -> int:
    """Serve until stopped or the bus dies (exit 1), close, and print the summary JSON if asked."""
    code = 0
    try:
        serve()
    except BusError as exc:
        print(f"spray-hil drive-sim: {exc}", file=sys.stderr)
        code = 1
    finally:
        drives.close()
    if as_json:
        print(json.dumps({**drives.summary(), "realtime": realtime}), flush=True)
    return code


def _serve_cia402(cfg: Config, args: argparse.Namespace, faults: Any) -> int:
    """drive-sim for ``hil.loop.driver: cia402``: the virtual CiA 402 pair (spray_hil.virtual_bus.cia402_sim)."""
    from spray_hil.drivers.transport import open_bus
    from spray_hil.virtual_bus.cia402_sim import VirtualCia402Drives

    hil = cfg.hil
    if args.reconnect:
        raise ConfigError("drive-sim: --reconnect is not available for the cia402 drive family")
    bus = open_bus(hil.transport)
    drives = VirtualCia402Drives(bus, cfg, args.scenario, hil.loop.time_mode, faults=faults,
                                 supported_modes=args.cia402_modes, injected=args.cia402_fault or ())
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: drives.stop())
    realtime = apply_hil_realtime(hil, "drive-sim")
    print(f"drive-sim ready pid={os.getpid()} mode={hil.loop.time_mode} nodes={hil.cia402.node_ids} family=cia402",
          flush=True)
    return _serve_drives(drives, lambda: drives.serve(args.duration), realtime, args.json)


def _modes_arg(text: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer (e.g. 0x200)") from None
    if not 0 <= value <= 0xFFFFFFFF:
        raise argparse.ArgumentTypeError(f"{text} is outside 0..0xFFFFFFFF")
    return value


def _fault_arg(text: str) -> Any:
    from spray_hil.virtual_bus.cia402_sim import InjectedFault

    try:
        node, at_s, code = text.split(":")
        fault = InjectedFault(int(node, 0), float(at_s), int(code, 0))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not NODE:SECONDS:CODE (e.g. 1:2.5:0x2310)") from None
    if not (1 <= fault.node_id <= 127 and 0 <= fault.at_s <= 604800 and 0 < fault.code <= 0xFFFF):
        raise argparse.ArgumentTypeError(f"{text}: node 1..127, seconds 0..604800, code 0x0001..0xFFFF")
    return fault


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("drive-sim", help="the virtual 70 W / 33:1 drive pair on a CAN bus")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--scenario", choices=SCENARIOS, default="straight", help="sets the robot's initial pose and disturbances")
    p.add_argument("--seed", type=SEED, help=bounded_help("disturbance seed (overrides the config)", SEED))
    p.add_argument("--duration", type=SERVE_DURATION_S, metavar="S",
                   help=bounded_help("serve this long in seconds (default: until SIGTERM)", SERVE_DURATION_S))
    p.add_argument("--faults", metavar="FILE|NAME", help="fault script, a file or a built-in name (drive-level faults: silence, encoder glitches)")
    p.add_argument("--reconnect", action="store_true", help="on a lost bus keep running (watchdog, physics) and reconnect")
    p.add_argument("--host-bus", action="store_true",
                   help="host the hub in this process and put the drives on its bus (one hop and one process "
                        "wake-up less per cycle); listens on --host/--port, prints the hub's ready line too")
    p.add_argument("--bus-port", type=PORT, metavar="PORT",
                   help=bounded_help("with --host-bus: the port to listen on (0: the kernel picks; default --port)",
                                     PORT))
    p.add_argument("--emulate-bitrate", action="store_true",
                   help="with --host-bus: serialise frames at the bus bit rate, lowest pending id first")
    p.add_argument("--tcp-only", action="store_true",
                   help="with --host-bus: no local socket beside the TCP port (clients on this machine then use TCP)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on exit")
    p.add_argument("--cia402-modes", type=_modes_arg, metavar="BITS",
                   help="cia402 family: supported drive modes 0x6502 to advertise (default: the EDS's, CST)")
    p.add_argument("--cia402-fault", type=_fault_arg, action="append", metavar="NODE:S:CODE",
                   help="cia402 family: drive fault with EMCY CODE at S seconds after the first frame (repeatable)")
    add_bus_args(p)
    p.set_defaults(func=cmd_drive_sim)
