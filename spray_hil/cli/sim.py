"""``spray-hil sim``, ``compare`` and ``analyze``: the offline side of the CLI."""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

from rich.console import Console
from rich.table import Table

from spray_hil.cli.common import (
    CONTROLLERS,
    RATE_HZ,
    SCENARIOS,
    add_common,
    bounded_help,
    load,
    command_unit,
    metrics_table,
    progress_for,
    result_json,
)
from spray_hil.config import COMPARED_LAWS, Config
from spray_hil.simulator import SimResult, cycles_for, simulate


def run_one(cfg: Config, scenario: str, duration: float | None, label: str, show_progress: bool) -> SimResult:
    n = cycles_for(cfg, duration)
    with progress_for(n, label, show_progress) as prog:
        return simulate(cfg, scenario, duration, prog)  # type: ignore[arg-type]


def cmd_sim(args: argparse.Namespace) -> int:
    from spray_hil.cli.figures import plot_run

    cfg = load(args).with_law(args.controller)
    res = run_one(cfg, args.scenario, args.duration, f"{args.scenario}/{args.controller}", not args.json)
    res = dataclasses.replace(res, controller=args.controller)  # ssmc-paper runs as kind ssmc: keep the law's name
    out_dir = Path(args.out)
    files = plot_run(res.trace, f"{args.scenario} / {args.controller}", out_dir, command_unit(cfg))
    if args.log:
        from spray_hil.cli.replay import write_sim_log

        write_sim_log(Path(args.log), res, cfg)
    if args.json:
        print(json.dumps(result_json(res, cfg, files)))
    else:
        console = Console()
        console.print(metrics_table([result_json(res, cfg)], f"{args.scenario} — {cfg.robot.name} — tolerance {cfg.scenario.settle_tolerance_m * 100:.0f} cm", command_unit(cfg)))
        console.print(f"figures: {', '.join(str(f) for f in files)}")
    return 0


def compare(
    cfg: Config, scenario: str, duration: float | None, show_progress: bool, controllers: Sequence[str] = COMPARED_LAWS
) -> list[SimResult]:
    """Every law of the comparison (``ssmc-paper`` included: the ssmc law on the paper's surface), labelled by law."""
    return [
        dataclasses.replace(run_one(cfg.with_law(k), scenario, duration, f"{scenario}/{k}", show_progress), controller=k)  # type: ignore[arg-type]
        for k in controllers
    ]


def cmd_compare(args: argparse.Namespace) -> int:
    from spray_hil.cli.figures import plot_compare

    cfg = load(args)
    results = compare(cfg, args.scenario, args.duration, not args.json)
    files = plot_compare([(r.controller, r.trace) for r in results], args.scenario, Path(args.out), command_unit(cfg))
    rows = [result_json(r, cfg.with_law(r.controller)) for r in results]  # type: ignore[arg-type]
    if args.json:
        for row in rows:
            row["figures"] = [str(f) for f in files]
        print(json.dumps(rows))
    else:
        console = Console()
        console.print(metrics_table(rows, f"{args.scenario} — {cfg.robot.name} — tolerance {cfg.scenario.settle_tolerance_m * 100:.0f} cm", command_unit(cfg)))
        console.print(f"figures: {', '.join(str(f) for f in files)}")
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from spray_hil.analysis import analyze

    cfg = load(args)
    rates = args.rate or [cfg.controller.rate_hz]
    results = analyze(cfg, rates)
    if args.json:
        print(json.dumps([
            {"label": e.label, "rate_hz": e.rate_hz, "spectral_radius": e.spectral_radius, "stable": e.stable, "verdict": e.verdict,
             "eigenvalues": [[float(z.real), float(z.imag)] for z in e.eigenvalues]}
            for e in results
        ]))
        return 0
    console = Console()
    table = Table(title=f"discrete closed-loop eigenvalues of one wheel loop — {cfg.robot.name}")
    for col in ("rate [Hz]", "law", "spectral radius", "stable", "dominant eigenvalues"):
        table.add_column(col)
    for e in results:
        dom = sorted(e.eigenvalues, key=abs, reverse=True)[:3]
        table.add_row(
            f"{e.rate_hz:g}", e.label, f"{e.spectral_radius:.6g}", "[bold red]NO[/]" if e.verdict == "NO" else e.verdict,
            ", ".join(f"{z.real:.4g}{z.imag:+.3g}j" for z in dom),
        )
    console.print(table)
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("sim", help="run one closed loop offline; metrics table and figures")
    p.add_argument("--scenario", choices=SCENARIOS, default="straight")
    p.add_argument("--controller", choices=CONTROLLERS + ("ssmc-paper", "ssmc-literal"), default="ssmc",
                   help="ssmc-paper: the ssmc law with the paper's surface (controller.ssmc_paper)")
    p.add_argument("--out", default="out/sim", metavar="DIR", help="where PNG figures go (default out/sim)")
    p.add_argument("--log", metavar="FILE", help="also record the run to an MCAP file")
    add_common(p)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("compare", help="run every controller on one scenario; table and overlay figures")
    p.add_argument("--scenario", choices=SCENARIOS, default="curve")
    p.add_argument("--out", default="out/compare", metavar="DIR")
    add_common(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("analyze", help="eigenvalues of the linearized sampled-data wheel loop")
    p.add_argument("--config", metavar="FILE")
    p.add_argument("--rate", type=RATE_HZ, action="append", metavar="HZ", help=bounded_help("control rate(s) to analyse", RATE_HZ))
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_analyze)

