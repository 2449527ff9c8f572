"""``spray-hil montecarlo``: the Monte-Carlo robustness study (:mod:`spray_hil.study`, docs/montecarlo.md)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from spray_hil.cli.common import CONTROLLERS, DURATION_S, SCENARIOS, SEED, Bounded, bounded_help

SAMPLES = Bounded(True, 1, 1_000_000)
WORKERS = Bounded(True, 1, 1024)

_COLUMNS = (
    ("rms_position_error_m", "rms pos err [mm]", 1e3, "{:.2f}"),
    ("settling_time_s", "settle [s]", 1.0, "{:.2f}"),
    ("control_total_variation_v_per_s", "TV [V/s]", 1.0, "{:.1f}"),
    ("peak_current_a", "peak |i| [A]", 1.0, "{:.2f}"),
)


def _cell(v: float, scale: float, fmt: str) -> str:
    if math.isnan(v):
        return "—"
    return "never" if math.isinf(v) else fmt.format(v * scale)


def plot_cdfs(result: Any, out_dir: Path) -> Path:
    """Empirical CDF of each reported metric, one line per controller."""
    import numpy as np

    from spray_hil.cli.figures import _STYLE, _save, plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for ax, (metric, label, scale, _fmt) in zip(axes.ravel(), _COLUMNS):
        for kind in result.controllers:
            v = np.sort([getattr(o, metric) for o in result.outcomes if o.controller == kind]) * scale
            finite = v[np.isfinite(v)]
            ax.step(finite, np.arange(1, finite.size + 1) / max(v.size, 1), where="post", color=_STYLE.get(kind), label=kind)
        ax.set(xlabel=label, ylabel="share of samples", ylim=(0, 1.02))
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend()
    fig.suptitle(f"Monte-Carlo: {result.config_name} / {result.scenario}, N = {len(result.samples)}, seed {result.seed}")
    out_dir.mkdir(parents=True, exist_ok=True)
    return _save(fig, out_dir / f"montecarlo_{result.config_name}_{result.scenario}_cdf.png")


def _header(result: Any) -> dict[str, Any]:
    runs_per_s = result.runs / result.wall_s if result.wall_s > 0 else math.nan
    return {
        "config": result.config_name, "scenario": result.scenario, "seed": result.seed, "samples": len(result.samples),
        "wall_s": result.wall_s, "runs_per_s": runs_per_s, "engine": result.engine,
        "simulated_s_per_wall_s": runs_per_s * result.simulated_s_per_run,
    }


def cmd_montecarlo(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from spray_hil.cli.common import load
    from spray_hil.study import run_study
    from spray_hil.study.execute import check_scheduler
    from spray_hil.study.stats import json_safe

    cfg = load(args)
    if args.scheduler is not None:
        check_scheduler(args.scheduler)
    seed = cfg.seed if args.seed is None else args.seed
    controllers = tuple(args.controllers or CONTROLLERS)
    if args.json or not sys.stderr.isatty():
        result = run_study(cfg, args.scenario, args.samples, seed, controllers, args.workers, args.scheduler,
                           duration_s=args.duration)
    else:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      console=Console(stderr=True), transient=True) as prog:
            task = prog.add_task(f"montecarlo {cfg.robot.name}/{args.scenario}", total=args.samples)
            result = run_study(cfg, args.scenario, args.samples, seed, controllers, args.workers, args.scheduler,
                               duration_s=args.duration, progress=lambda k, n: prog.update(task, completed=k))
    header = _header(result)
    files: list[str] = []
    if args.out:
        out_dir = Path(args.out)
        files.append(str(plot_cdfs(result, out_dir)))
        per_sample = [asdict(o) for o in result.outcomes]
        doc = {**header, "summaries": result.summaries, "samples_drawn": [asdict(s) for s in result.samples], "runs": per_sample}
        path = out_dir / f"montecarlo_{result.config_name}_{result.scenario}.json"
        path.write_text(json.dumps(json_safe(doc)) + "\n", encoding="utf-8")
        files.append(str(path))
    if args.json:
        for kind in controllers:  # one object per controller, one per line
            print(json.dumps(json_safe({**header, **result.summaries[kind], "files": files})))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"Monte-Carlo {header['config']} / {header['scenario']}: N = {header['samples']}, seed {seed} "
                        f"({header['wall_s']:.1f} s, {header['runs_per_s']:.1f} runs/s, {header['engine']})")
    table.add_column("controller")
    for _metric, label, _s, _f in _COLUMNS:
        table.add_column(f"{label} p50 / p95 / max", justify="right")
    table.add_column("failed", justify="right")
    for kind in controllers:
        s = result.summaries[kind]
        cells = [" / ".join(_cell(s[m][q], scale, fmt) for q in ("p50", "p95", "max")) for m, _l, scale, fmt in _COLUMNS]
        why = ", ".join(f"{n} {k}" for k, n in s["failures"].items() if n)
        table.add_row(kind, *cells, f"{100 * s['failure_rate']:.1f} %" + (f" ({why})" if why else ""))
    console = Console()
    console.print(table)
    if files:
        console.print(f"files: {', '.join(files)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("montecarlo", help="Monte-Carlo robustness study: every controller on the same drawn robots")
    p.add_argument("--config", metavar="FILE", help="YAML config, or a built-in name: asr (default), paper")
    p.add_argument("--scenario", choices=SCENARIOS, required=True)
    p.add_argument("--samples", type=SAMPLES, required=True, metavar="N", help=bounded_help("number of drawn robots", SAMPLES))
    p.add_argument("--seed", type=SEED, help=bounded_help("study seed (default: the config's seed)", SEED))
    p.add_argument("--controllers", nargs="+", choices=CONTROLLERS, metavar="C",
                   help=f"controllers to compare (default: all of {', '.join(CONTROLLERS)})")
    p.add_argument("--workers", type=WORKERS, metavar="W", help=bounded_help("local processes (default: every core)", WORKERS))
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this Dask distributed scheduler (extra 'dask')")
    p.add_argument("--duration", type=DURATION_S, metavar="S", help=bounded_help("run length in seconds", DURATION_S))
    p.add_argument("--out", metavar="DIR", help="write the CDF figure and every run's metrics (JSON) here")
    p.add_argument("--json", action="store_true", help="one JSON object per controller, one per line")
    p.set_defaults(func=cmd_montecarlo)
