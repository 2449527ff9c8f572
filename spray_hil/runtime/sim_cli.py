"""``spray-hil sim``, ``compare``, ``analyze`` and ``bench sim``: the offline side of the CLI."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from spray_hil.config import Config, resolve_config
from spray_hil.simulator import SimResult, cycles_for, simulate

SCENARIOS = ("straight", "circle", "curve", "rows")
CONTROLLERS = ("ssmc", "smc", "fuzzy", "pid")
# a run this long (control cycles) is worth a progress bar; shorter ones finish in ~2 s
_PROGRESS_MIN_CYCLES = 8000

METRIC_COLUMNS = (
    ("settling_time_s", "settle [s]", "{:.2f}"),
    ("path_settling_time_s", "path settle [s]", "{:.2f}"),
    ("rms_position_error_m", "rms pos err [mm]", "{:.2f}", 1e3),
    ("max_position_error_m", "max pos err [mm]", "{:.1f}", 1e3),
    ("rms_heading_error_rad", "rms θ err [mrad]", "{:.1f}", 1e3),
    ("control_total_variation_v_per_s", "TV [V/s]", "{:.1f}"),
    ("peak_voltage_v", "peak |u| [V]", "{:.1f}"),
    ("peak_current_a", "peak |i| [A]", "{:.2f}"),
)


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return value


def seed_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"seed must be in [0, 2^32), got {value}")
    return value


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="YAML config, or a built-in name: asr (default), paper")
    p.add_argument("--seed", type=seed_int, help="disturbance seed (overrides the config)")
    p.add_argument("--duration", type=positive_float, metavar="S", help="run length in seconds")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def load(args: argparse.Namespace) -> Config:
    cfg = resolve_config(args.config)
    if getattr(args, "seed", None) is not None:
        cfg = cfg.model_copy(update={"seed": args.seed})
    return cfg


@contextmanager
def progress_for(total_cycles: int, label: str, enabled: bool) -> Iterator[Callable[[int, int], None] | None]:
    if not enabled or total_cycles < _PROGRESS_MIN_CYCLES:
        yield None
        return
    console = Console(stderr=True)
    with Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
        TimeRemainingColumn(), console=console, transient=True,
    ) as prog:
        task = prog.add_task(label, total=total_cycles)
        yield lambda k, n: prog.update(task, completed=k)


def result_json(res: SimResult, cfg: Config, figures: Sequence[Path] = ()) -> dict[str, Any]:
    out: dict[str, Any] = {"scenario": res.scenario, "controller": res.controller}
    out.update(res.metrics)
    out["figures"] = [str(f) for f in figures]
    out["config"] = cfg.model_dump(mode="json")
    return out


def metrics_table(rows: Sequence[dict[str, Any]], title: str) -> Table:
    table = Table(title=title)
    table.add_column("controller")
    for col in METRIC_COLUMNS:
        table.add_column(col[1], justify="right")
    for row in rows:
        cells = []
        for col in METRIC_COLUMNS:
            v = row.get(col[0])
            scale = col[3] if len(col) > 3 else 1.0
            cells.append("—" if v is None or (isinstance(v, float) and math.isnan(v)) else col[2].format(v * scale))
        table.add_row(row["controller"], *cells)
    return table


def run_one(cfg: Config, scenario: str, duration: float | None, label: str, show_progress: bool) -> SimResult:
    n = cycles_for(cfg, duration)
    with progress_for(n, label, show_progress) as prog:
        return simulate(cfg, scenario, duration, prog)  # type: ignore[arg-type]


def cmd_sim(args: argparse.Namespace) -> int:
    from spray_hil.runtime.figures import plot_run

    cfg = load(args).with_controller(args.controller)
    res = run_one(cfg, args.scenario, args.duration, f"{args.scenario}/{args.controller}", not args.json)
    out_dir = Path(args.out)
    files = plot_run(res.trace, f"{args.scenario} / {args.controller}", out_dir)
    if args.log:
        from spray_hil.runtime.replay import write_sim_log

        write_sim_log(Path(args.log), res, cfg)
    if args.json:
        print(json.dumps(result_json(res, cfg, files)))
    else:
        console = Console()
        console.print(metrics_table([result_json(res, cfg)], f"{args.scenario} — {cfg.robot.name} — tolerance {cfg.scenario.settle_tolerance_m * 100:.0f} cm"))
        console.print(f"figures: {', '.join(str(f) for f in files)}")
    return 0


def compare(cfg: Config, scenario: str, duration: float | None, show_progress: bool, controllers: Sequence[str] = CONTROLLERS) -> list[SimResult]:
    return [run_one(cfg.with_controller(k), scenario, duration, f"{scenario}/{k}", show_progress) for k in controllers]  # type: ignore[arg-type]


def cmd_compare(args: argparse.Namespace) -> int:
    from spray_hil.runtime.figures import plot_compare

    cfg = load(args)
    results = compare(cfg, args.scenario, args.duration, not args.json)
    files = plot_compare([(r.controller, r.trace) for r in results], args.scenario, Path(args.out))
    rows = [result_json(r, cfg.with_controller(r.controller)) for r in results]
    if args.json:
        for row in rows:
            row["figures"] = [str(f) for f in files]
        print(json.dumps(rows))
    else:
        console = Console()
        console.print(metrics_table(rows, f"{args.scenario} — {cfg.robot.name} — tolerance {cfg.scenario.settle_tolerance_m * 100:.0f} cm"))
        console.print(f"figures: {', '.join(str(f) for f in files)}")
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from spray_hil.analysis import analyze

    cfg = load(args)
    rates = args.rate or [cfg.controller.rate_hz]
    results = analyze(cfg, rates)
    if args.json:
        print(json.dumps([
            {"label": e.label, "rate_hz": e.rate_hz, "spectral_radius": e.spectral_radius, "stable": e.stable,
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
            f"{e.rate_hz:g}", e.label, f"{e.spectral_radius:.6g}", "yes" if e.stable else "[bold red]NO[/]",
            ", ".join(f"{z.real:.4g}{z.imag:+.3g}j" for z in dom),
        )
    console.print(table)
    return 0


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from spray_hil.runtime.bench_sim import bench_sim

    return bench_sim(load(args), args.json)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("sim", help="run one closed loop offline; metrics table and figures")
    p.add_argument("--scenario", choices=SCENARIOS, default="straight")
    p.add_argument("--controller", choices=CONTROLLERS + ("ssmc-literal",), default="ssmc")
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
    p.add_argument("--rate", type=positive_float, action="append", metavar="HZ", help="control rate(s) to analyse")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_analyze)

