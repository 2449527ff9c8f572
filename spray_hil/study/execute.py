"""Running a study: in this process, on a local process pool, or on a Dask cluster.

The work is cut into chunks of consecutive sample indices; a chunk draws its samples
and runs every controller on each (:func:`run_chunk`, a plain top-level function, so
any engine can ship it). Local runs use :class:`concurrent.futures.ProcessPoolExecutor`
(``spawn``: a worker imports the package and loads the compiled kernel from numba's
cache); ``scheduler="tcp://HOST:PORT"`` submits the same chunks to a
``distributed`` scheduler (the optional extra ``dask``). Outcomes are put back in
sample order before anything is computed from them, so the engine and the number of
workers change the wall time only.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import re
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from spray_hil.config import Config, ScenarioName
from spray_hil.errors import ConfigError
from spray_hil.simulator import cycles_for
from spray_hil.study.runs import FailureRules, SampleOutcome, nominal_controller, run_sample
from spray_hil.study.sampling import Sample, StudyRanges, draw_sample
from spray_hil.study.stats import summarize

ProgressFn = Callable[[int, int], None]
_SCHEDULER = re.compile(r"^tcp://[A-Za-z0-9.\-]+:\d{1,5}$")


class StudyError(ConfigError):
    """A study that cannot run as asked (bad scheduler address, missing extra, unreachable cluster)."""


@dataclass(frozen=True)
class StudyResult:
    config_name: str
    scenario: str
    seed: int
    controllers: tuple[str, ...]
    samples: tuple[Sample, ...]
    outcomes: tuple[SampleOutcome, ...]  # sorted by (sample index, controller order)
    wall_s: float
    engine: str
    simulated_s_per_run: float
    summaries: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def runs(self) -> int:
        return len(self.outcomes)


def run_chunk(
    cfg: Config, scenario: ScenarioName, controllers: Sequence[str], seed: int, indices: Sequence[int],
    ranges: StudyRanges, rules: FailureRules, duration_s: float | None,
) -> list[tuple[Sample, list[SampleOutcome]]]:
    """Draw samples ``indices`` and run every controller on each."""
    ctrls = {kind: nominal_controller(cfg, scenario, kind) for kind in controllers}
    out = []
    for i in indices:
        sample = draw_sample(seed, i, ranges)
        out.append((sample, [run_sample(cfg, scenario, k, sample, rules, duration_s, ctrls[k]) for k in controllers]))
    return out


def _chunks(n: int, size: int) -> list[list[int]]:
    return [list(range(a, min(n, a + size))) for a in range(0, n, size)]


def check_scheduler(address: str) -> str:
    if not _SCHEDULER.match(address):
        raise StudyError(f"--scheduler: expected tcp://HOST:PORT, got {address!r}")
    return address


def run_study(
    cfg: Config, scenario: ScenarioName, samples: int, seed: int, controllers: Sequence[str],
    workers: int | None = None, scheduler: str | None = None, ranges: StudyRanges = StudyRanges(),
    rules: FailureRules = FailureRules(), duration_s: float | None = None, progress: ProgressFn | None = None,
    chunk_size: int | None = None,
) -> StudyResult:
    """The study: ``samples`` draws, every controller on each; ``workers`` local processes
    (None: every core; 1: this process) or the Dask scheduler at ``scheduler``."""
    if samples < 1:
        raise StudyError(f"--samples: at least 1, got {samples}")
    controllers = tuple(controllers)
    n_workers = (os.cpu_count() or 1) if workers is None else workers
    size = chunk_size or max(1, min(32, samples // (4 * max(1, n_workers))))
    chunks = _chunks(samples, size)
    args = (cfg, scenario, controllers, seed)
    tail = (ranges, rules, duration_s)
    done: list[tuple[Sample, list[SampleOutcome]]] = []
    t0 = time.perf_counter()

    def collect(results: Iterable[list[tuple[Sample, list[SampleOutcome]]]]) -> None:
        for part in results:
            done.extend(part)
            if progress is not None:
                progress(len(done), samples)

    if scheduler is not None:
        engine = f"dask {check_scheduler(scheduler)}"
        collect(_on_dask(scheduler, [(*args, c, *tail) for c in chunks]))
    elif n_workers == 1:
        engine = "local, 1 process"
        collect(run_chunk(*args, c, *tail) for c in chunks)
    else:
        engine = f"local, {n_workers} processes"
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
            futures = [pool.submit(run_chunk, *args, c, *tail) for c in chunks]
            collect(f.result() for f in concurrent.futures.as_completed(futures))
    wall = time.perf_counter() - t0
    done.sort(key=lambda pair: pair[0].index)
    outcomes = tuple(o for _s, outs in done for o in outs)
    result = StudyResult(
        cfg.robot.name, scenario, seed, controllers, tuple(s for s, _o in done), outcomes, wall, engine,
        cycles_for(cfg, duration_s) * cfg.controller.period_ns * 1e-9,
    )
    result.summaries.update({k: summarize(outcomes, k) for k in controllers})
    return result


def _on_dask(address: str, tasks: list[tuple[Any, ...]]) -> Iterable[list[tuple[Sample, list[SampleOutcome]]]]:
    try:
        from distributed import Client, as_completed
    except ImportError as exc:
        raise StudyError("--scheduler needs the optional extra 'dask' (pip install 'spray-hil[dask]')") from exc
    try:
        client = Client(address, timeout=10)
    except (OSError, TimeoutError) as exc:
        raise StudyError(f"--scheduler: cannot reach the Dask scheduler at {address}: {exc}") from exc
    with client:
        futures = [client.submit(run_chunk, *t, pure=False) for t in tasks]
        for fut in as_completed(futures):
            yield fut.result()
