"""What every ``spray-hil`` command shares: the parser class, bounded numeric arguments, choices, tables.

Every numeric argument has a range, shown in its ``--help``; a value outside it ends as one line,
``spray-hil run: error: --port: 70000 is outside 0..65535``, never a pydantic dump or a traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

if TYPE_CHECKING:
    from rich.table import Table

    from spray_hil.config import Config
    from spray_hil.simulator import SimResult

SCENARIOS = ("straight", "circle", "curve", "rows")
CONTROLLERS = ("ssmc", "smc", "fuzzy", "pid")
TIME_MODES = ("realtime", "lockstep")
# a run this long (control cycles) is worth a progress bar; shorter ones finish in ~2 s
_PROGRESS_MIN_CYCLES = 8000


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors for bad option values (``PROG: error: --opt: why``)."""

    error_status = 2

    def error(self, message: str) -> NoReturn:
        if message.startswith("argument "):
            # "argument --port: 70000 is outside …" names the option; the usage adds nothing
            self.exit(self.error_status, f"{self.prog}: error: {message.removeprefix('argument ')}\n")
        self.print_usage(sys.stderr)
        self.exit(self.error_status, f"{self.prog}: error: {message}\n")


@dataclass(frozen=True)
class Bounded:
    """An argparse ``type``: an int or a finite float within [lo, hi] (``lo_open``: lo excluded)."""

    integer: bool
    lo: float
    hi: float
    lo_open: bool = False

    @property
    def range_text(self) -> str:
        lo = f"{self.lo:g}" if not self.integer else str(int(self.lo))
        hi = f"{self.hi:g}" if not self.integer else str(int(self.hi))
        return f"({lo}, {hi}]" if self.lo_open else f"{lo}..{hi}"

    def __call__(self, text: str) -> int | float:
        try:
            value: int | float = int(text) if self.integer else float(text)
        except ValueError:
            kind = "an integer" if self.integer else "a number"
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
        ok = math.isfinite(value) and (value > self.lo if self.lo_open else value >= self.lo) and value <= self.hi
        if not ok:
            raise argparse.ArgumentTypeError(f"{text} is outside {self.range_text}")
        return value


# the ranges of every numeric argument (README's command table; each --help shows its own)
PORT = Bounded(True, 0, 65535)
SEED = Bounded(True, 0, 2**32 - 1)
RATE_HZ = Bounded(False, 1.0, 10_000.0)
# as the config's scenario.duration_s: an offline run keeps its whole trace in memory
DURATION_S = Bounded(False, 0.0, 3600.0, lo_open=True)
# the real-time loop holds fixed-size buffers only (spray_hil/streaming.py): a week is a bound on
# typing, not on memory; 0 is "until stopped" for ``run``
RUN_DURATION_S = Bounded(False, 0.0, 7 * 86_400.0)
DEMO_DURATION_S = Bounded(False, 0.0, 7 * 86_400.0, lo_open=True)
SERVE_DURATION_S = Bounded(False, 0.0, 7 * 86_400.0, lo_open=True)
TIMEOUT_S = Bounded(False, 0.0, 86_400.0, lo_open=True)
COUNT = Bounded(True, 1, 10**9)


def bounded_help(text: str, kind: Bounded) -> str:
    """``text`` with the argument's range appended (argparse's ``%`` is escaped)."""
    return f"{text} — range {kind.range_text}".replace("%", "%%")


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="YAML config, or a built-in name: asr (default), paper")
    p.add_argument("--seed", type=SEED, help=bounded_help("disturbance seed (overrides the config)", SEED))
    p.add_argument("--duration", type=DURATION_S, metavar="S", help=bounded_help("run length in seconds", DURATION_S))
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def load(args: argparse.Namespace) -> Config:
    from spray_hil.config import resolve_config

    cfg = resolve_config(args.config)
    if getattr(args, "seed", None) is not None:
        cfg = cfg.model_copy(update={"seed": args.seed})
    return cfg


@contextmanager
def progress_for(total_cycles: int, label: str, enabled: bool) -> Iterator[Callable[[int, int], None] | None]:
    if not enabled or total_cycles < _PROGRESS_MIN_CYCLES:
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    console = Console(stderr=True)
    with Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
        TimeRemainingColumn(), console=console, transient=True,
    ) as prog:
        task = prog.add_task(label, total=total_cycles)
        yield lambda k, n: prog.update(task, completed=k)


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


def result_json(res: SimResult, cfg: Config, figures: Sequence[Path] = ()) -> dict[str, Any]:
    out: dict[str, Any] = {"scenario": res.scenario, "controller": res.controller}
    out.update(res.metrics)
    out["figures"] = [str(f) for f in figures]
    out["config"] = cfg.model_dump(mode="json")
    return out


def command_unit(cfg: Config | None) -> str:
    """The unit of the controller's output: V for a voltage drive, A for ``drive.command: current``."""
    return "A" if cfg is not None and cfg.drive.command == "current" else "V"


def metrics_table(rows: Sequence[dict[str, Any]], title: str, unit: str = "V") -> Table:
    """``unit``: of the command (:func:`command_unit`); the effort columns are labelled with it."""
    from rich.table import Table

    table = Table(title=title)
    table.add_column("controller")
    for col in METRIC_COLUMNS:
        label = col[1].replace("[V/s]", f"[{unit}/s]") if col[0] == "control_total_variation_v_per_s" else (
            col[1].replace("[V]", f"[{unit}]") if col[0] == "peak_voltage_v" else col[1])
        table.add_column(label, justify="right")
    for row in rows:
        cells = []
        for col in METRIC_COLUMNS:
            v = row.get(col[0])
            scale = col[3] if len(col) > 3 else 1.0
            cells.append("—" if v is None or (isinstance(v, float) and math.isnan(v)) else col[2].format(v * scale))
        table.add_row(row["controller"], *cells)
    return table


def print_error(prog: str, message: str) -> None:
    """One line on stderr: ``PROG: error: MESSAGE`` (only its first line if it has several)."""
    first = message.strip().splitlines()[0] if message.strip() else message
    print(f"{prog}: error: {first}", file=sys.stderr)
