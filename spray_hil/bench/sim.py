"""``spray-hil bench sim``: how fast the offline simulator runs, and how exact it is.

Speed: :func:`spray_hil.simulator.simulate` runs a 20 s straight-line scenario
with the smooth sliding mode controller at 1 kHz; the wall-clock time (best and
median of 3) gives "× real time".

Exactness: the same plant as a continuous ODE — armature and mechanics with the
same inertia matrix, the same power stage (current limit around the back EMF),
rolling resistance and Coulomb friction, the pose by the unicycle kinematics —
integrated by :func:`scipy.integrate.solve_ivp` with tight tolerances, in closed
loop with the same :class:`~spray_hil.controller.TrackingController` as
sampled-data control: at every t_k = k·T the controller gets the encoder counts
of the ODE state and its output is held over [t_{k+1}, t_{k+2}) (the same
one-period command delay as :func:`~spray_hil.simulator.simulate`). Both run a
copy of the configuration without disturbances and with the tank still (no
slosh, no drain), so they model the same physics; what differs is that the fast
plant integrates the linear part exactly (ZOH) and holds the load torques and
the current-limit clamp over each physics substep, the reference evaluates them
continuously. The report gives both speeds, their ratio and the difference of
the two trajectories. Nothing here asserts a time: it measures and reports.

Every law: the same 20 s run for each of ``ssmc``, ``smc``, ``pid`` and ``fuzzy`` (all
in the compiled offline loop, :mod:`spray_hil.offline_kernel`), best of REPEATS.
Study throughput: a small Monte-Carlo study (:mod:`spray_hil.study`, every core, every
law, STUDY_SAMPLES_PER_CORE samples per core) gives runs × simulated seconds per wall
second, process start-up and each run's set-up (plant matrices, metrics) included.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.integrate
from numpy.typing import NDArray
from rich.console import Console
from rich.table import Table

from spray_hil.config import Config, DisturbanceConfig, ScenarioName
from spray_hil.controller import TrackingController
from spray_hil.errors import ConfigError, SprayHilError
from spray_hil.kinematics import forward_kinematics, unicycle_rates
from spray_hil.metrics import RunTrace
from spray_hil.plant import (
    DriveConstants,
    drive_command_v,
    drive_train_matrices,
    mismatched_motor,
    rolling_resistance_n_m,
)
from spray_hil.plant_kernel import compiled_advance, power_stage_v, shaft_load_n_m
from spray_hil.simulator import cycles_for, simulate
from spray_hil.trajectories import make_trajectory

BENCH_SCENARIO: ScenarioName = "straight"
BENCH_DURATION_S = 20.0
BENCH_RATE_HZ = 1000
REPEATS = 3
# LSODA switches to BDF for the electrical pole; these tolerances put its error far below the ZOH plant's
REF_METHOD, REF_RTOL, REF_ATOL = "LSODA", 1e-9, 1e-11
LAWS = ("ssmc", "smc", "pid", "fuzzy")
STUDY_SAMPLES_PER_CORE = 6


def comparison_config(cfg: Config, scenario: ScenarioName = BENCH_SCENARIO, rate_hz: int = BENCH_RATE_HZ) -> Config:
    """``cfg`` with the SSMC controller at ``rate_hz`` and no disturbance in ``scenario`` (tank still)."""
    quiet = {**cfg.scenario.disturbance, scenario: DisturbanceConfig(slosh=False, drain=False)}
    scen = cfg.scenario.model_copy(update={"disturbance": quiet})
    ctrl = cfg.controller.model_copy(update={"kind": "ssmc", "rate_hz": rate_hz})
    return cfg.model_copy(update={"scenario": scen, "controller": ctrl})


def bench_config(cfg: Config, rate_hz: int = BENCH_RATE_HZ) -> Config:
    """``cfg`` with the SSMC controller at ``rate_hz`` (the scenario's disturbances kept)."""
    return cfg.model_copy(update={"controller": cfg.controller.model_copy(update={"kind": "ssmc", "rate_hz": rate_hz})})


class ContinuousPlant:
    """The drive train, loads and pose of :class:`~spray_hil.plant.RobotPlant` as one ODE.

    State y = [θL, θR, ωL, ωR, iL, iR, x, y, θ]. Only for a disturbance-free
    scenario with a still tank: the loads are rolling resistance and Coulomb friction.
    """

    def __init__(self, cfg: Config, disturbance: DisturbanceConfig) -> None:
        d = disturbance
        if d.white_noise_paper_units or d.sine_paper_units or d.rough_soil_std_n_m or d.constant_load_n_m or (
            cfg.robot.tank is not None and (d.slosh or d.drain)
        ):
            raise ConfigError(
                "ContinuousPlant: models the plant without disturbances and with a still tank only; "
                f"got {d.model_dump()} (use comparison_config)"
            )
        motors = (cfg.motor, mismatched_motor(cfg.motor, disturbance.motor_mismatch))
        liquid = cfg.robot.tank.initial_l if cfg.robot.tank is not None else None
        self.a, self.b = drive_train_matrices(cfg, motors, liquid, False)
        self.k = DriveConstants.of(cfg, motors)
        self.rolling_n_m = rolling_resistance_n_m(cfg, liquid or 0.0)
        self.n = cfg.drive.gear_ratio
        self.r, self.half_track = cfg.robot.wheel_radius_m, cfg.robot.half_track_m
        self.counts_per_rad = cfg.drive.encoder_counts_per_rev / (2.0 * math.pi)
        self.resolution_v, self.supply_v = cfg.drive.command_resolution_v, cfg.drive.supply_voltage_v
        self.calls = 0

    def rhs(self, command_v: tuple[float, float]) -> Callable[[float, NDArray[np.float64]], NDArray[np.float64]]:
        k, a, b = self.k, self.a, self.b
        ul_cmd, ur_cmd = command_v

        def f(_t: float, y: NDArray[np.float64]) -> NDArray[np.float64]:
            self.calls += 1
            wl, wr = float(y[2]), float(y[3])
            u = np.array([
                power_stage_v(ul_cmd, k.back_emf_v_s_per_rad[0], wl, k.headroom_v[0]),
                power_stage_v(ur_cmd, k.back_emf_v_s_per_rad[1], wr, k.headroom_v[1]),
                shaft_load_n_m(0.0, self.rolling_n_m, wl, k.smoothing_rad_s, k.wheel_to_motor, k.coulomb_n_m),
                shaft_load_n_m(0.0, self.rolling_n_m, wr, k.smoothing_rad_s, k.wheel_to_motor, k.coulomb_n_m),
            ])
            v, w = forward_kinematics(wl / self.n, wr / self.n, self.r, self.half_track)
            return np.concatenate([a @ y[:6] + b @ u, unicycle_rates(float(y[8]), v, w)])

        return f

    def counts(self, y: NDArray[np.float64]) -> tuple[int, int]:
        return math.floor(float(y[0]) * self.counts_per_rad), math.floor(float(y[1]) * self.counts_per_rad)


@dataclass(frozen=True)
class ReferenceRun:
    t_s: NDArray[np.float64]
    pose: NDArray[np.float64]  # (n, 3) at t_k
    voltage_v: NDArray[np.float64]  # (n, 2) sent in cycle k
    rhs_calls: int
    wall_s: float


def reference_simulate(
    cfg: Config, scenario: ScenarioName, duration_s: float, method: str = REF_METHOD, rtol: float = REF_RTOL, atol: float = REF_ATOL,
) -> ReferenceRun:
    """Closed loop of the controller and :class:`ContinuousPlant`, in the order of :func:`simulate`."""
    start = time.perf_counter()
    traj = make_trajectory(scenario, cfg.scenario)
    plant = ContinuousPlant(cfg, cfg.disturbance_for(scenario))
    period_ns = cfg.controller.period_ns
    period_s = period_ns * 1e-9
    p0 = traj.initial_pose
    y = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, p0.x_m, p0.y_m, p0.theta_rad])
    ctrl = TrackingController(cfg, traj, p0)
    ctrl.reset(plant.counts(y))
    n = cycles_for(cfg, duration_s)
    t_out, pose, volts = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 2))
    u_active = (0.0, 0.0)
    for k in range(n):
        t_ns = k * period_ns
        out = ctrl.step(t_ns, plant.counts(y))
        t_out[k], pose[k], volts[k] = t_ns * 1e-9, y[6:9], out.voltage_v
        held = (drive_command_v(u_active[0], plant.resolution_v, plant.supply_v),
                drive_command_v(u_active[1], plant.resolution_v, plant.supply_v))
        t0 = t_ns * 1e-9
        sol = scipy.integrate.solve_ivp(plant.rhs(held), (t0, t0 + period_s), y, method=method, rtol=rtol, atol=atol)
        if not sol.success:
            raise SprayHilError(f"reference_simulate: solve_ivp ({method}) failed at t = {t0:.6f} s: {sol.message}")
        y = sol.y[:, -1]
        u_active = out.voltage_v
    return ReferenceRun(t_out, pose, volts, plant.calls, time.perf_counter() - start)


def trajectory_difference(trace: RunTrace, ref: ReferenceRun) -> dict[str, float]:
    """Position difference (max, RMS; mm), heading difference (max; mrad) and voltage difference (max; V)."""
    n = min(trace.t_s.size, ref.t_s.size)
    d = np.hypot(trace.pose[:n, 0] - ref.pose[:n, 0], trace.pose[:n, 1] - ref.pose[:n, 1])
    return {
        "max_position_mm": float(np.max(d) * 1e3),
        "rms_position_mm": float(np.sqrt(np.mean(d * d)) * 1e3),
        "max_heading_mrad": float(np.max(np.abs(trace.pose[:n, 2] - ref.pose[:n, 2])) * 1e3),
        "max_voltage_v": float(np.max(np.abs(trace.voltage_v[:n] - ref.voltage_v[:n]))),
    }


def _time_simulate(cfg: Config, duration_s: float) -> tuple[list[float], RunTrace]:
    """Wall-clock seconds of REPEATS runs, and the trace of the last."""
    walls: list[float] = []
    while True:
        t0 = time.perf_counter()
        trace = simulate(cfg, BENCH_SCENARIO, duration_s).trace
        walls.append(time.perf_counter() - t0)
        if len(walls) == REPEATS:
            return walls, trace


def time_laws(cfg: Config, duration_s: float) -> dict[str, float]:
    """× real time (best of REPEATS) of one run of each law at the benchmark's rate."""
    out = {}
    for kind in LAWS:
        c = cfg.model_copy(update={"controller": cfg.controller.model_copy(update={"kind": kind, "rate_hz": BENCH_RATE_HZ})})
        simulate(c, BENCH_SCENARIO, 0.05)
        walls = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            simulate(c, BENCH_SCENARIO, duration_s)
            walls.append(time.perf_counter() - t0)
        out[kind] = duration_s / min(walls)
    return out


def study_throughput(cfg: Config, duration_s: float) -> dict[str, Any]:
    """A small study on every core: runs, wall time, runs per second, simulated seconds per wall second."""
    import os

    from spray_hil.study import run_study

    bench = cfg.model_copy(update={"controller": cfg.controller.model_copy(update={"rate_hz": BENCH_RATE_HZ})})
    cores = os.cpu_count() or 1
    r = run_study(bench, BENCH_SCENARIO, STUDY_SAMPLES_PER_CORE * cores, cfg.seed, LAWS, duration_s=duration_s)
    return {
        "samples": len(r.samples), "controllers": list(LAWS), "runs": r.runs, "workers": cores, "engine": r.engine,
        "wall_s": r.wall_s, "runs_per_s": r.runs / r.wall_s,
        "simulated_s_per_wall_s": r.runs * r.simulated_s_per_run / r.wall_s,
    }


def run_bench(cfg: Config, duration_s: float = BENCH_DURATION_S) -> dict[str, Any]:
    """Every figure of the benchmark, as a dict (see :func:`bench_sim`)."""
    t0 = time.perf_counter()
    jit = compiled_advance() is not None
    warmup_s = time.perf_counter() - t0
    full = bench_config(cfg)
    quiet = comparison_config(cfg)
    simulate(full, BENCH_SCENARIO, 0.05)  # imports and first-call costs out of the timing
    full_walls, _ = _time_simulate(full, duration_s)
    quiet_walls, trace = _time_simulate(quiet, duration_s)
    ref = reference_simulate(quiet, BENCH_SCENARIO, duration_s)
    n = cycles_for(quiet, duration_s)
    return {
        "scenario": BENCH_SCENARIO, "controller": "ssmc", "rate_hz": BENCH_RATE_HZ, "duration_s": duration_s,
        "substeps": cfg.physics.substeps, "jit": jit, "jit_build_s": warmup_s if jit else None,
        "simulator": {
            "disturbed": {"wall_s": full_walls, "best_x_realtime": duration_s / min(full_walls),
                          "median_x_realtime": duration_s / statistics.median(full_walls)},
            "undisturbed": {"wall_s": quiet_walls, "best_x_realtime": duration_s / min(quiet_walls),
                            "median_x_realtime": duration_s / statistics.median(quiet_walls)},
            "us_per_cycle_median": statistics.median(full_walls) / n * 1e6,
        },
        "reference": {"method": REF_METHOD, "rtol": REF_RTOL, "atol": REF_ATOL, "wall_s": ref.wall_s,
                      "x_realtime": duration_s / ref.wall_s, "rhs_calls": ref.rhs_calls},
        "speed_ratio": ref.wall_s / statistics.median(quiet_walls),
        "difference": trajectory_difference(trace, ref),
        "laws_best_x_realtime": time_laws(full, duration_s),
        "study": study_throughput(cfg, duration_s),
    }


def bench_sim(cfg: Config, as_json: bool) -> int:
    """Run the benchmark and print a table (or one JSON object with ``as_json``)."""
    console = Console(stderr=True)
    if not as_json:
        console.print(f"bench sim: {BENCH_DURATION_S:g} s {BENCH_SCENARIO}, ssmc at {BENCH_RATE_HZ} Hz; the solve_ivp reference takes a while …")
    r = run_bench(cfg)
    if as_json:
        print(json.dumps(r))
        return 0
    sim, ref, diff = r["simulator"], r["reference"], r["difference"]
    n = int(round(r["duration_s"] * r["rate_hz"]))
    table = Table(title=f"{r['duration_s']:g} s {r['scenario']}, ssmc at {r['rate_hz']} Hz, {r['substeps']} physics substeps")
    for col in ("run", "wall (s)", "× real time", "µs / cycle"):
        table.add_column(col, justify="right")
    for name, key in (("simulate, disturbed", "disturbed"), ("simulate, undisturbed", "undisturbed")):
        walls = sim[key]["wall_s"]
        table.add_row(name, f"{min(walls):.2f} / {statistics.median(walls):.2f}",
                      f"{sim[key]['best_x_realtime']:.1f} / {sim[key]['median_x_realtime']:.1f}",
                      f"{min(walls) / n * 1e6:.0f} / {statistics.median(walls) / n * 1e6:.0f}")
    table.add_row("solve_ivp reference", f"{ref['wall_s']:.2f}", f"{ref['x_realtime']:.2f}", f"{ref['wall_s'] / n * 1e6:.0f}")
    out = Console()
    out.print(table)
    jit = f"numba inner loop (build {r['jit_build_s']:.2f} s, not timed)" if r["jit"] else "pure Python (numba not installed)"
    out.print(
        f"simulate: best / median of {REPEATS}, {jit}; one shared machine, noisy.\n"
        f"reference: {ref['method']} rtol {ref['rtol']:g} atol {ref['atol']:g}, {ref['rhs_calls']} RHS calls, "
        f"undisturbed; {r['speed_ratio']:.0f}× the simulator's wall time.\n"
        f"simulator − reference (undisturbed): position max {diff['max_position_mm']:.3f} mm, RMS {diff['rms_position_mm']:.3f} mm; "
        f"heading max {diff['max_heading_mrad']:.3f} mrad; voltage max {diff['max_voltage_v']:.3f} V"
    )
    laws = ", ".join(f"{k} {v:.0f}×" for k, v in r["laws_best_x_realtime"].items())
    st = r["study"]
    out.print(
        f"every law, one run (best of {REPEATS}): {laws} real time\n"
        f"study: {st['runs']} runs ({st['samples']} samples × {len(st['controllers'])} laws, {st['engine']}) in "
        f"{st['wall_s']:.1f} s: {st['runs_per_s']:.1f} runs/s, {st['simulated_s_per_wall_s']:.0f} simulated s per wall s"
    )
    return 0
