#!/usr/bin/env python3
"""Honest, runnable tuning of every law: SSMC's surface and reaching rate, and the baselines
(pid, fuzzy, fuzzy with feed-forward, smc's surface and beta), by the same runs, cost, optimizer and budget.

Procedure (docs/tuning.md has the reasoning and the results):

- Tuning runs, NOT the comparison scenarios. For each config: (a) the straight
  line at 2/3 of the config's straight-line speed (disturbance seed + 1000), (b)
  the straight line at 4/3 of it (seed + 2000): a harder approach with the drive
  saturated for longer, and (c) the greenhouse "rows" path shortened to 0.8 m
  rows (a row, a stop, the start of a headland turn) under the sinusoidal load
  of the config's circle scenario at 0.7 Hz instead of 1 Hz (seed + 1000).
  (a) and (b) bracket the comparison speed and test the transient from
  P(0) = [0, 0, π/3]; (c) tests tracking and load rejection from rest.
- Window: each run's cost counts from t0 = 2 s + t_i, t_i the time the robot
  needs, at its no-load top speed v_max, to intercept the reference point of
  the line from P(0) (d/√(v_max² − v²), d = 1 m; 0 for the rows run): the
  approach time the drive physically needs is held against no law. Each run
  lasts t0 + 4 s. ``--cost-start`` / ``--duration`` override (all runs).
- Cost, the same for every law: J = GM · (1 + w·TV). GM is the geometric mean
  over the three runs of max(RMS, 1 mm), RMS the position error (robot to moving
  reference point) over the window: scale-free, so no run can be sacrificed for
  another, and the 1 mm floor stops sub-millimetre polishing of an easy run from
  buying off a worse transient. TV is the mean control total variation [V/s] and
  w = ``--tv-weight`` (1e-3 s/V: 100 V/s counts as 10 % more error — a small
  smoothness price, not a ban on effort).
- Search: a coarse grid around an analytic start point evaluated in parallel,
  then Nelder–Mead in log-parameters from the best grid point, within 100× of
  the start (1000× for smc), with a bounded number of cost evaluations
  (``--budget``); a single-parameter law would get a bounded scalar search. Start points: pid —
  the gains that give it the nominal closed-loop poles of SSMC on the paper's surface
  (:func:`spray_hil.pid.matched_pid_gains`); fuzzy — the same small-signal gains
  mapped to scales (E = U/kp, DE = U/kd, Ki = ki, U = the controller's voltage
  limit); smc — the paper's surface and β = 1 V, searched in (c1, c2, β); ssmc — the paper's surface (c1, c2) and the
  config's reaching rate κ (``controller.ssmc_paper``), searched in (c1, c2, κ).

Prints the per-law table (before / at the start point / tuned), ``ssmc-paper``
(the paper's surface, untuned) as the reference on the same runs, and a YAML snippet per config to paste into
configs/. ``--validate`` also runs the tuned laws and SSMC on the comparison
scenarios (straight, circle, curve), with ssmc-paper beside them, and reports the metrics of
:mod:`spray_hil.metrics` (settling time, RMS after settling).

    .venv/bin/python tools/tune_baselines.py --validate            # both configs, all laws
    .venv/bin/python tools/tune_baselines.py --config paper --laws pid --budget 20
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize

from spray_hil.config import Config, ScenarioName, load_builtin_config, load_config_file, with_overrides
from spray_hil.controller import nominal_wheel_model
from spray_hil.errors import ConfigError, SprayHilError
from spray_hil.fuzzy import surface
from spray_hil.motor import top_speed_m_s
from spray_hil.pid import matched_pid_gains
from spray_hil.simulator import simulate
from spray_hil.trajectories import make_trajectory

LAWS = ("ssmc", "pid", "fuzzy", "fuzzy-ff", "smc")
COMPARISON_SCENARIOS: tuple[ScenarioName, ...] = ("straight", "circle", "curve")
TUNING_SINE_HZ = 0.7  # the comparison runs use 1 Hz
RMS_FLOOR_M = 1e-3  # below a millimetre every law is equally good for spraying
SETTLE_ALLOWANCE_S = 2.0  # granted after the physically necessary approach time
WINDOW_S = 4.0  # length of the cost window
_FAILED = 1e3  # cost of a run that diverged: finite, so Nelder–Mead can move away from it


# ------------------------------------------------------------------ runs and cost


def intercept_time_s(cfg: Config, speed_m_s: float) -> float:
    """Time for the robot at top speed to reach the straight line's moving reference point from P(0)."""
    line = make_trajectory("straight", cfg.scenario)
    p = line.initial_pose
    offset = line.path_distance(p.x_m, p.y_m)
    vmax = top_speed_m_s(cfg)
    if speed_m_s >= vmax:
        raise ConfigError(f"tuning runs: a line at {speed_m_s:.3g} m/s cannot be caught at the top speed {vmax:.3g} m/s")
    return offset / math.sqrt(vmax * vmax - speed_m_s * speed_m_s)


@dataclass(frozen=True)
class Job:
    cfg: Config
    scenario: ScenarioName
    duration_s: float
    cost_start_s: float


@dataclass(frozen=True)
class RunScore:
    rms_m: float  # position error over the cost window
    tv_v_per_s: float
    peak_current_a: float
    settling_time_s: float | None  # spray_hil.metrics definitions, for validation
    rms_after_settling_m: float


_FAILED_RUN = RunScore(_FAILED, _FAILED, _FAILED, None, _FAILED)


def run_job(job: Job) -> RunScore:
    """One simulation → its window RMS, total variation and the standard metrics."""
    try:
        res = simulate(job.cfg, job.scenario, job.duration_s)
    except (ArithmeticError, ValueError, SprayHilError, np.linalg.LinAlgError):
        return _FAILED_RUN
    tr, m = res.trace, res.metrics
    err = np.hypot(tr.pose[:, 0] - tr.reference[:, 0], tr.pose[:, 1] - tr.reference[:, 1])
    window = err[tr.t_s >= job.cost_start_s]
    rms = float(np.sqrt(np.mean(window**2))) if window.size else math.nan
    tv = float(m["control_total_variation_v_per_s"])
    if not (math.isfinite(rms) and math.isfinite(tv)):
        return _FAILED_RUN
    return RunScore(min(rms, _FAILED), tv, float(m["peak_current_a"]), m["settling_time_s"], float(m["rms_position_error_m"]))


def floored_gm_rms(runs: Sequence[RunScore]) -> float:
    """Geometric mean over the runs of max(RMS, RMS_FLOOR_M)."""
    return math.exp(sum(math.log(max(r.rms_m, RMS_FLOOR_M)) for r in runs) / len(runs))


def mean_tv(runs: Sequence[RunScore]) -> float:
    return sum(r.tv_v_per_s for r in runs) / len(runs)


@dataclass(frozen=True)
class Score:
    cost: float
    runs: tuple[RunScore, ...]

    @property
    def gm_m(self) -> float:
        return floored_gm_rms(self.runs)

    @property
    def tv_v_per_s(self) -> float:
        return mean_tv(self.runs)


@dataclass
class Tuner:
    """Evaluates the cost of a law's overrides on one config's tuning runs (memoized)."""

    cfg: Config
    pool: Any
    tv_weight: float
    cost_start_s: float | None = None  # None: per run, see the module docstring
    duration_s: float | None = None
    evaluations: int = 0
    _memo: dict[str, Score] = field(default_factory=dict)

    def windows(self) -> list[tuple[float, float]]:
        """(cost start, duration) of runs (a), (b), (c)."""
        v = self.cfg.scenario.straight_speed_m_s
        out = []
        for approach in (intercept_time_s(self.cfg, v * 2.0 / 3.0), intercept_time_s(self.cfg, v * 4.0 / 3.0), 0.0):
            t0 = SETTLE_ALLOWANCE_S + approach if self.cost_start_s is None else self.cost_start_s
            duration = t0 + WINDOW_S if self.duration_s is None else self.duration_s
            if duration <= t0:
                raise ConfigError(f"tuning window: duration {duration:g} s must exceed the cost start {t0:g} s")
            out.append((t0, duration))
        return out

    def tuning_jobs(self, kind: str, overrides: dict[str, Any]) -> list[Job]:
        """Runs (a), (b), (c) for one law and its controller overrides."""
        sc = self.cfg.scenario
        sine = self.cfg.disturbance_for("circle").model_dump()
        sine["sine_frequency_hz"] = TUNING_SINE_HZ
        plan: tuple[tuple[float, int, ScenarioName], ...] = ((2.0 / 3.0, 1000, "straight"), (4.0 / 3.0, 2000, "straight"), (1.0, 1000, "rows"))
        jobs = []
        for (speed_factor, seed_offset, scenario), (t0, duration) in zip(plan, self.windows()):
            cfg = with_overrides(
                self.cfg.with_controller(kind),  # type: ignore[arg-type]
                {
                    "controller": overrides,
                    "seed": (self.cfg.seed + seed_offset) % 2**32,
                    "scenario": {
                        "straight_speed_m_s": sc.straight_speed_m_s * speed_factor,
                        "rows_length_m": 0.8,
                        "disturbance": {"rows": sine},
                    },
                },
                "tuning overrides",
            )
            jobs.append(Job(cfg, scenario, duration, t0))
        return jobs

    def score_many(self, kind: str, candidates: Sequence[dict[str, Any]]) -> list[Score]:
        keys = [json.dumps([kind, c], sort_keys=True) for c in candidates]
        todo = [i for i, k in enumerate(keys) if k not in self._memo and keys.index(k) == i]
        per_candidate = [self.tuning_jobs(kind, candidates[i]) for i in todo]
        results = self.pool.map(run_job, [j for jobs in per_candidate for j in jobs]) if todo else []
        at = 0
        for i, jobs in zip(todo, per_candidate):
            runs = tuple(results[at : at + len(jobs)])
            at += len(jobs)
            self._memo[keys[i]] = Score(floored_gm_rms(runs) * (1.0 + self.tv_weight * mean_tv(runs)), runs)
            self.evaluations += 1
        return [self._memo[k] for k in keys]


# --------------------------------------------------------------- parametrizations


@dataclass(frozen=True)
class Search:
    """A law's search space: log-parameters ↔ config overrides, with an analytic start."""

    label: str
    kind: str
    names: tuple[str, ...]
    start: tuple[float, ...]  # physical values
    to_overrides: Callable[[Sequence[float]], dict[str, Any]]
    grid: tuple[tuple[float, ...], ...]  # multiplicative factors on the start point
    bound: float = 100.0  # the search stays within start/bound … start·bound


def pid_search(cfg: Config) -> Search:
    kp, ki, kd = matched_pid_gains(nominal_wheel_model(cfg), cfg.controller.model_copy(update={"ssmc": cfg.controller.ssmc_paper}))

    def overrides(v: Sequence[float]) -> dict[str, Any]:
        return {"pid": {"kp_v_per_rad": v[0], "ki_v_per_rad_s": v[1], "kd_v_s_per_rad": v[2]}}

    # bandwidth scaled together (kp ∝ ω², ki ∝ ω³, kd ∝ ω roughly) and the integral alone
    grid = tuple((a * a, a * a * a * b, a) for a in (0.5, 1.0, 2.0) for b in (0.25, 1.0) if (a, b) != (1.0, 1.0))
    return Search("pid", "pid", ("kp_v_per_rad", "ki_v_per_rad_s", "kd_v_s_per_rad"), (kp, ki, kd), overrides, grid)


def fuzzy_search(cfg: Config, feedforward: bool) -> Search:
    kp, ki, kd = matched_pid_gains(nominal_wheel_model(cfg), cfg.controller.model_copy(update={"ssmc": cfg.controller.ssmc_paper}))
    u = nominal_wheel_model(cfg).voltage_limit_v

    def overrides(v: Sequence[float]) -> dict[str, Any]:
        return {
            "fuzzy": {
                "error_scale_rad": v[0], "rate_scale_rad_s": v[1], "integral_gain_v_per_rad_s": v[2],
                "output_scale_v": u, "feedforward": feedforward,
            }
        }

    # both input scales together (overall gain), the rate scale alone, the integral
    grid = tuple((a, a, b) for a in (0.5, 1.0, 2.0) for b in (0.25, 1.0) if (a, b) != (1.0, 1.0)) + ((1.0, 0.5, 1.0), (1.0, 2.0, 1.0))
    return Search(
        "fuzzy-ff" if feedforward else "fuzzy", "fuzzy",
        ("error_scale_rad", "rate_scale_rad_s", "integral_gain_v_per_rad_s"), (u / kp, u / kd, ki), overrides, grid,
    )


def smc_search(cfg: Config) -> Search:
    """sgn-SMC gets its surface searched as SSMC does (c1, c2 from the paper's), and β from 1 V."""
    p = cfg.controller.ssmc_paper

    def overrides(v: Sequence[float]) -> dict[str, Any]:
        return {"smc": {"c1": v[0], "c2": v[1], "beta_v": v[2]}}

    grid = tuple((a, a * a, f) for a in (0.5, 1.0, 2.0) for f in (0.01, 0.1, 1.0) if (a, f) != (1.0, 1.0))
    return Search("smc", "smc", ("c1", "c2", "beta_v"), (p.c1, p.c2, 1.0), overrides, grid, bound=1000.0)


def ssmc_search(cfg: Config) -> Search:
    """From the paper's surface at the config's κ: the surface's bandwidth (c1 ∝ a, c2 ∝ a²,
    ζ kept), κ alone, and the damping (c1 alone)."""
    p = cfg.controller.ssmc_paper

    def overrides(v: Sequence[float]) -> dict[str, Any]:
        return {"ssmc": {"c1": v[0], "c2": v[1], "reaching_rate_per_s": v[2]}}

    grid = tuple((a, a * a, b) for a in (0.5, 1.0, 2.0) for b in (0.25, 1.0, 4.0) if (a, b) != (1.0, 1.0))
    return Search("ssmc", "ssmc", ("c1", "c2", "reaching_rate_per_s"), (p.c1, p.c2, p.reaching_rate_per_s), overrides, grid)


def make_search(label: str, cfg: Config) -> Search:
    if label == "ssmc":
        return ssmc_search(cfg)
    if label == "pid":
        return pid_search(cfg)
    if label in ("fuzzy", "fuzzy-ff"):
        return fuzzy_search(cfg, label == "fuzzy-ff")
    if label == "smc":
        return smc_search(cfg)
    raise ConfigError(f"--laws: unknown baseline {label!r}; known: {', '.join(LAWS)}")


def current_overrides(label: str, cfg: Config) -> dict[str, Any]:
    """The config's own parameters for this law (the 'before' row)."""
    c = cfg.controller
    if label == "pid":
        return {"pid": c.pid.model_dump()}
    if label in ("fuzzy", "fuzzy-ff"):
        return {"fuzzy": {**c.fuzzy.model_dump(), "feedforward": label == "fuzzy-ff"}}
    if label == "ssmc":
        return {"ssmc": c.ssmc.model_dump()}
    return {"smc": c.smc.model_dump()}


@dataclass(frozen=True)
class Outcome:
    label: str
    before: Score
    start: Score
    best: Score
    params: dict[str, float]
    overrides: dict[str, Any]
    evaluations: int
    wall_s: float
    at_bound: tuple[str, ...]  # parameters whose best value sits on the search bound


def tune(search: Search, tuner: Tuner, budget: int, log: Callable[[str], None]) -> Outcome:
    t0 = time.perf_counter()
    n0 = tuner.evaluations
    before = tuner.score_many(search.kind, [current_overrides(search.label, tuner.cfg)])[0]
    start = np.log(np.array(search.start))
    evaluated: list[tuple[dict[str, Any], Score]] = []

    def evaluate(zs: Sequence[np.ndarray]) -> list[Score]:
        overrides = [search.to_overrides([float(math.exp(v)) for v in z]) for z in zs]
        scores = tuner.score_many(search.kind, overrides)
        evaluated.extend(zip(overrides, scores))
        return scores

    # stage 1: coarse grid around the analytic start, in parallel
    points = [start + np.log(np.array(f)) for f in ((1.0,) * len(search.start), *search.grid)]
    scores = evaluate(points)
    best_i = int(np.argmin([s.cost for s in scores]))
    log(f"  {search.label}: grid of {len(points)} -> best cost {scores[best_i].cost:.4g}")
    # stage 2: bounded local search in log space, kept within the search bound of the start point
    lo, hi = start - math.log(search.bound), start + math.log(search.bound)

    def cost(z: np.ndarray) -> float:
        return evaluate([np.clip(z, lo, hi)])[0].cost

    remaining = max(0, budget - (tuner.evaluations - n0))
    if remaining > 0 and len(search.start) == 1:
        centre = float(points[best_i][0])
        scipy.optimize.minimize_scalar(
            lambda z: cost(np.array([z])),
            bounds=(max(lo[0], centre - math.log(3.0)), min(hi[0], centre + math.log(3.0))),
            method="bounded", options={"maxiter": remaining, "xatol": 0.03},
        )
    elif remaining > 0:
        x0 = points[best_i]
        simplex = np.vstack([x0] + [x0 + math.log(1.6) * row for row in np.eye(len(x0))])
        scipy.optimize.minimize(
            cost, x0, method="Nelder-Mead",
            options={"maxfev": remaining, "initial_simplex": simplex, "xatol": 0.02, "fatol": 1e-5},
        )
    best_over, best_score = min(evaluated, key=lambda item: item[1].cost)
    section = next(iter(best_over))
    params = {n: float(best_over[section][n]) for n in search.names}
    at_bound = tuple(
        n for n, z0 in zip(search.names, start) if abs(abs(math.log(params[n]) - z0) - math.log(search.bound)) < 1e-6
    )
    if at_bound:
        log(f"  {search.label}: {', '.join(at_bound)} on the search bound ({search.bound:g}x the start point)")
    log(f"  {search.label}: best cost {best_score.cost:.4g} after {tuner.evaluations - n0} evaluations")
    return Outcome(
        search.label, before, scores[0], best_score, params, best_over, tuner.evaluations - n0,
        time.perf_counter() - t0, at_bound,
    )


# ------------------------------------------------------------------ reporting


def paper_overrides(cfg: Config) -> dict[str, Any]:
    """ssmc-paper: the ssmc law with the paper's surface (``controller.ssmc_paper``)."""
    return {"ssmc": cfg.controller.ssmc_paper.model_dump()}


def reference_score(tuner: Tuner) -> Score:
    """ssmc-paper (the paper's surface, untuned) on the same tuning runs."""
    return tuner.score_many("ssmc", [paper_overrides(tuner.cfg)])[0]


def _runs(score: Score) -> str:
    return " / ".join(f"{r.rms_m * 1e3:.3g}" for r in score.runs)


def table(config_name: str, ssmc: Score, outcomes: Sequence[Outcome]) -> str:
    head = (
        f"### {config_name}\n\n| law | cost before | cost at start point | cost tuned | GM tuned [mm] "
        f"| RMS (a) / (b) / (c) [mm] | TV [V/s] | evaluations | wall [s] |\n|---|---|---|---|---|---|---|---|---|"
    )
    rows = [f"| ssmc-paper (reference, untuned) | {ssmc.cost:.4g} | | | {ssmc.gm_m * 1e3:.3g} | {_runs(ssmc)} | {ssmc.tv_v_per_s:.4g} | | |"]
    for o in outcomes:
        b = o.best
        label = o.label + (f" (bound: {', '.join(o.at_bound)})" if o.at_bound else "")
        rows.append(
            f"| {label} | {o.before.cost:.4g} | {o.start.cost:.4g} | {b.cost:.4g} | {b.gm_m * 1e3:.3g} "
            f"| {_runs(b)} | {b.tv_v_per_s:.4g} | {o.evaluations} | {o.wall_s:.0f} |"
        )
    return "\n".join([head, *rows])


def _flow(section: dict[str, Any]) -> str:
    items = (f"{k}: {str(v).lower() if isinstance(v, bool) else f'{v:.4g}'}" for k, v in section.items())
    return "{" + ", ".join(items) + "}"


def yaml_snippet(config_name: str, outcomes: Sequence[Outcome]) -> str:
    """The tuned parameters as YAML for the config's controller section (fuzzy: the faithful, no-FF law)."""
    by = {o.label: o for o in outcomes}
    lines = [f"# tuned by tools/tune_baselines.py for {config_name}", "controller:"]
    if "ssmc" in by:
        lines.append(f"  ssmc: {_flow(by['ssmc'].overrides['ssmc'])}")
    if "pid" in by:
        lines.append(f"  pid: {_flow({**by['pid'].overrides['pid'], 'derivative_filter_hz': 100.0})}")
    if "fuzzy" in by:
        lines.append(f"  fuzzy: {_flow(by['fuzzy'].overrides['fuzzy'])}")
    if "fuzzy-ff" in by:
        prefix = "  # with feed-forward: fuzzy: " if "fuzzy" in by else "  fuzzy: "
        lines.append(prefix + _flow(by["fuzzy-ff"].overrides["fuzzy"]))
    if "smc" in by:
        lines.append(f"  smc: {_flow(by['smc'].overrides['smc'])}")
    return "\n".join(lines)


def validate(cfg: Config, outcomes: Sequence[Outcome], pool: Any) -> str:
    """Tuned laws and SSMC on the comparison scenarios (config duration and seed), spray_hil.metrics figures."""
    laws: list[tuple[str, str, dict[str, Any]]] = [("ssmc-paper", "ssmc", paper_overrides(cfg))]
    laws += [(o.label, o.label.split("-")[0], o.overrides) for o in outcomes]
    jobs = [
        Job(with_overrides(cfg.with_controller(kind), {"controller": ov}), sc, cfg.scenario.duration_s, 0.0)  # type: ignore[arg-type]
        for _, kind, ov in laws
        for sc in COMPARISON_SCENARIOS
    ]
    res = pool.map(run_job, jobs)
    head = "| law | " + " | ".join(f"{s}: settle [s] / RMS [mm] / TV [V/s] / peak [A]" for s in COMPARISON_SCENARIOS) + " |"
    rows = [head, "|---" * (len(COMPARISON_SCENARIOS) + 1) + "|"]
    n = len(COMPARISON_SCENARIOS)
    for i, (label, _, _) in enumerate(laws):
        cells = [
            f"{'—' if c.settling_time_s is None else f'{c.settling_time_s:.2f}'} / {c.rms_after_settling_m * 1e3:.3g} "
            f"/ {c.tv_v_per_s:.4g} / {c.peak_current_a:.3g}"
            for c in res[i * n : (i + 1) * n]
        ]
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


# ------------------------------------------------------------------------ CLI


def load_named(name: str) -> Config:
    """A built-in config name (paper, asr), a YAML path, or "default" for Config()."""
    if name == "default":
        return Config()
    p = Path(name)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return load_config_file(p)
    return load_builtin_config(name)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", action="append", help="paper, asr, default or a YAML path (repeatable; default: paper and asr)")
    ap.add_argument("--laws", default=",".join(LAWS), help=f"comma-separated subset of {','.join(LAWS)}")
    ap.add_argument("--duration", type=float, help="seconds simulated per tuning run (default: cost start + 4 s)")
    ap.add_argument("--cost-start", type=float, help="cost window start [s] for every run (default: per run, see above)")
    ap.add_argument("--tv-weight", type=float, default=1e-3, help="relative cost per V/s of total variation (default 1e-3)")
    ap.add_argument("--budget", type=int, default=30, help="cost evaluations per law and config (default 30)")
    ap.add_argument("--workers", type=int, default=2, help="simulation processes (default 2)")
    ap.add_argument("--validate", action="store_true", help="also run the tuned laws on the comparison scenarios")
    ap.add_argument("--json", type=Path, help="write all results to this JSON file")
    args = ap.parse_args(argv)
    if args.budget < 1 or args.workers < 1 or args.tv_weight < 0:
        ap.error("--budget and --workers must be >= 1 and --tv-weight >= 0")
    unknown = [x for x in args.laws.split(",") if x.strip() and x.strip() not in LAWS]
    if unknown:
        ap.error(f"--laws: unknown baseline(s) {', '.join(unknown)}; known: {', '.join(LAWS)}")
    return args


def _entry(ssmc: Score, outcomes: Sequence[Outcome], windows: list[tuple[float, float]]) -> dict[str, Any]:
    return {
        "windows_s": windows,
        "ssmc-paper": {"cost": ssmc.cost, "rms_m": [r.rms_m for r in ssmc.runs], "tv_v_per_s": ssmc.tv_v_per_s},
        "laws": {
            o.label: {
                "params": o.params, "overrides": o.overrides, "cost_before": o.before.cost, "cost_start": o.start.cost,
                "cost": o.best.cost, "rms_m": [r.rms_m for r in o.best.runs], "tv_v_per_s": o.best.tv_v_per_s,
                "evaluations": o.evaluations, "wall_s": o.wall_s, "at_bound": list(o.at_bound),
            }
            for o in outcomes
        },
    }


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    names = args.config or ["paper", "asr"]
    labels = [x.strip() for x in args.laws.split(",") if x.strip()]
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    report: dict[str, Any] = {}
    try:
        configs = [(n, load_named(n)) for n in names]
        surface()  # build the fuzzy lookup once, before the workers fork
        with Pool(args.workers) as pool:
            for name, cfg in configs:
                tuner = Tuner(cfg, pool, args.tv_weight, args.cost_start, args.duration)
                windows = tuner.windows()
                log(f"[{name}] tuning {', '.join(labels)}, budget {args.budget} evaluations each; "
                    f"runs (start of cost, duration) [s]: {', '.join(f'({a:.3g}, {b:.3g})' for a, b in windows)}")
                ssmc = reference_score(tuner)
                outcomes = [tune(make_search(label, cfg), tuner, args.budget, log) for label in labels]
                print(table(name, ssmc, outcomes) + "\n")
                print("```yaml\n" + yaml_snippet(name, outcomes) + "\n```\n")
                entry = _entry(ssmc, outcomes, windows)
                if args.validate:
                    log(f"[{name}] validating on {', '.join(COMPARISON_SCENARIOS)}")
                    v = validate(cfg, outcomes, pool)
                    print(f"comparison scenarios ({name}, {cfg.scenario.duration_s:g} s, seed {cfg.seed}; "
                          f"spray_hil.metrics: settling time, RMS position error after settling):\n\n{v}\n")
                    entry["validation"] = v
                report[name] = entry
    except SprayHilError as exc:
        print(f"tune_baselines: {exc}", file=sys.stderr)
        return 2
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
