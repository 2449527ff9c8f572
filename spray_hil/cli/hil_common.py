"""What the commands of the HIL's two processes share: ``drive-sim`` and ``run``/``demo``.

The bus, rate and time-mode options over a config's ``hil:`` section, the real-time settings
of the process, and python-can's socketcand logger kept quiet. Apart from both command
modules (:mod:`spray_hil.cli.drive_sim`, :mod:`spray_hil.cli.hil`) so that neither imports
the other.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from spray_hil.cli.common import PORT, RATE_HZ, TIME_MODES, bounded_help
from spray_hil.config import Config, with_overrides
from spray_hil.hil_config import HilConfig


def transport_overrides(cfg: Config, args: argparse.Namespace) -> Config:
    """The bus, loop and telemetry options over the config's ``hil:``, validated as a file is."""
    options = ("interface", "host", "port", "channel")
    hil: dict[str, Any] = {"transport": {n: getattr(args, n) for n in options if getattr(args, n, None) is not None}}
    if getattr(args, "time_mode", None):
        hil["loop"] = {"time_mode": args.time_mode}
    tel: dict[str, Any] = {}
    if getattr(args, "telemetry_port", None) is not None:
        tel["listen"] = [f"tcp/127.0.0.1:{args.telemetry_port}"]
    if getattr(args, "no_telemetry", False):
        tel["enabled"] = False
    hil["telemetry"] = tel
    labels = {f"hil.transport.{n}": f"--{n}" for n in options}
    labels.update({"hil.loop.time_mode": "--time-mode", "hil.telemetry.listen": "--telemetry-port"})
    return with_overrides(cfg, {"hil": hil}, "command line", labels)


def with_rate(cfg: Config, args: argparse.Namespace) -> Config:
    """``--rate`` over the config's control rate (a bad value is reported as the command line's ``--rate``)."""
    if getattr(args, "rate", None) is None:
        return cfg
    return with_overrides(cfg, {"controller": {"rate_hz": args.rate}}, "command line", {"controller.rate_hz": "--rate"})


def add_bus_args(p: argparse.ArgumentParser) -> None:
    """The options :func:`with_rate` and :func:`transport_overrides` read."""
    p.add_argument("--rate", type=RATE_HZ, metavar="HZ", help=bounded_help("control rate (overrides the config)", RATE_HZ))
    p.add_argument("--interface", choices=("sprayhub", "socketcand", "socketcan", "virtual"), help="python-can interface")
    p.add_argument("--host", help="socketcand host (loopback unless the config allows remote)")
    p.add_argument("--port", type=PORT, help=bounded_help("socketcand port", PORT))
    p.add_argument("--channel", help="CAN channel (can0, vcan0, or the hub's bus name)")
    p.add_argument("--time-mode", choices=TIME_MODES)


def apply_hil_realtime(hil: HilConfig, command: str) -> dict[str, dict[str, str]]:
    """``hil.realtime`` on this process; what the OS refused is said on stderr, and the run goes on."""
    from spray_hil.runtime.realtime import apply_realtime

    if hil.loop.time_mode == "lockstep":
        # a lockstep run keeps no time, it runs flat out: SCHED_FIFO would only starve the machine
        return {"applied": {"realtime": "off (lockstep)"}, "refused": {}}
    report = apply_realtime(hil.realtime)
    if report.refused:
        print(f"spray-hil {command}: real-time settings not applied: "
              + "; ".join(f"{k}: {v}" for k, v in report.refused.items()), file=sys.stderr, flush=True)
    return report.as_dict()
