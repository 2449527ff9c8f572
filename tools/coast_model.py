"""What the controller's model should assume while the loop coasts: an offline experiment.

When the real-time loop coasts a period (a stall of its process of a period or more:
``ControlLoop._coast``), no SYNC goes out, so the drives latch nothing and hold the output they
latched last. The loop's controller steps its model meanwhile. Two ways to drive that model:

- ``commanded`` (what the loop does): as if each coasted command had been applied;
- ``held``: with what the drives really hold (``DriveOutput.HELD``), the exact plant input.

This runs the real-time semantics offline, deterministically — the plant holds its latched voltage
through each coasted period, the controller steps on no counts — with coasts at random periods (a
seed), singly or in bursts, and prints the second-half RMS position error (as the demo's metric)
and the control total variation for both. ``--share`` instead coasts that share of the periods
(after the first second) in bursts of 1–6 and reports the largest estimated motor speed, or when
the estimate diverged (past 10^5 rad/s). Not part of ``make test``; docs/performance.md has the
figures.

    python tools/coast_model.py [--scenario straight|circle] [--duration 12] [--seeds 3 4]
    python tools/coast_model.py --scenario circle --duration 20 --seeds 1 2 --share 0.2 0.4 0.6

``--observer-band`` tries a model change in the observer (the shipped one has none): the drive's
power stage keeps its applied voltage within Ke·ω ± Ra·I_max of the back EMF (its current limit,
``plant_kernel.power_stage_v``; ±3.45 V around it for the asr motor), which the controller's model of
eq. 17 does not know. ``u`` bounds the model's voltage input to that band around the estimated
speed's EMF; ``u+d`` bounds the input plus the estimated input disturbance. Experiment only.
"""

from __future__ import annotations

import argparse
import math
import random
from collections.abc import Callable, Iterator

from spray_hil.config import load_builtin_config
from spray_hil.controller import ControlOutput, DriveOutput, TrackingController
from spray_hil.plant import RobotPlant
from spray_hil.trajectories import Trajectory, make_trajectory

_LATCHED = (DriveOutput.LATCHED, DriveOutput.LATCHED)
_HELD = (DriveOutput.HELD, DriveOutput.HELD)


def _periods(model: str, scenario: str, duration_s: float,
             coasted_of: Callable[[int], set[int]]) -> Iterator[tuple[int, int, float, ControlOutput, RobotPlant, Trajectory]]:
    """The real-time semantics, one period at a time: ``(k, n, t_s, out, plant, trajectory)`` before the plant steps.

    ``coasted_of(n)`` picks the coasted periods of a run of ``n``; ``model`` is what the controller
    steps its model on through them (``commanded`` or ``held``).
    """
    cfg = load_builtin_config("asr")
    traj = make_trajectory(scenario, cfg.scenario)  # type: ignore[arg-type]
    period_ns = cfg.controller.period_ns
    plant = RobotPlant(cfg, cfg.disturbance_for(scenario), traj.initial_pose, period_ns * 1e-9)  # type: ignore[arg-type]
    ctrl = TrackingController(cfg, traj, traj.initial_pose)
    ctrl.reset(plant.encoder_counts())
    n = int(duration_s * cfg.controller.rate_hz)
    coasted = coasted_of(n)
    during_coast = _HELD if model == "held" else None
    applied: tuple[float, float] = (0.0, 0.0)
    command: tuple[float, float] | None = None
    for k in range(n):
        if k in coasted:  # no SYNC: the drives keep what they latched
            out = ctrl.step(k * period_ns, None, during_coast)
        else:  # SYNC k latches the command computed in the cycle before
            if command is not None:
                applied = command
            out = ctrl.step(k * period_ns, plant.encoder_counts(), _LATCHED)
        command = out.voltage_v
        yield k, n, k * period_ns * 1e-9, out, plant, traj
        plant.step(*applied)


def run(model: str, scenario: str, duration_s: float, coasts: int, burst: int, seed: int) -> tuple[float, float]:
    """(second-half RMS position error [m], control total variation [V/s]) of one run."""
    def coasted_of(n: int) -> set[int]:
        coasted: set[int] = set()
        for start in random.Random(seed).sample(range(20, n - burst), coasts):
            coasted.update(range(start, start + burst))
        return coasted

    sq, tv, last, half = 0.0, 0.0, None, 0
    for k, n, t_s, out, plant, traj in _periods(model, scenario, duration_s, coasted_of):
        if k >= n // 2:
            p, r = plant.pose, traj.sample(t_s)
            sq += (p.x_m - r.x_m) ** 2 + (p.y_m - r.y_m) ** 2
            half += 1
        if last is not None:
            tv += abs(out.voltage_v[0] - last[0]) + abs(out.voltage_v[1] - last[1])
        last = out.voltage_v
    return math.sqrt(sq / max(half, 1)), tv / duration_s


def _bursts(n: int, share: float, rng: random.Random, longest: int = 6) -> set[int]:
    """Coasted periods in bursts of 1..``longest``, about ``share`` of them, after the first 500."""
    coasted: set[int] = set()
    k = 500
    while k < n:
        if rng.random() < share / longest * 2:
            burst = rng.randint(1, longest)
            coasted.update(range(k, k + burst))
            k += burst + 1
        else:
            k += 1
    return coasted


def diverges(model: str, scenario: str, duration_s: float, share: float, seed: int) -> str:
    """The largest estimated motor speed of a run with ``share`` of its periods coasted, or when it diverged."""
    picked: list[set[int]] = []

    def coasted_of(n: int) -> set[int]:
        picked.append(_bursts(n, share, random.Random(seed)))
        return picked[0]

    worst, n = 0.0, 1
    for _k, n, t_s, out, _plant, _traj in _periods(model, scenario, duration_s, coasted_of):
        worst = max(worst, abs(out.left.estimate.speed_rad_s), abs(out.right.estimate.speed_rad_s))
        if not worst < 1e5:
            return f"diverged at {t_s:.2f} s ({len(picked[0]) / n:.0%} coasted)"
    return f"peak estimate {worst:.0f} rad/s ({len(picked[0]) / n:.0%} coasted)"


def band_observer(kind: str) -> None:
    """Patch the observer's propagation (the Python controller's) with a power-stage band on its input."""
    import spray_hil.observer as observer

    cfg = load_builtin_config("asr")
    ke, band = cfg.motor.back_emf_v_s_per_rad, cfg.motor.resistance_ohm * cfg.drive.current_limit_a
    plain = observer.observer_propagate

    def banded(fg: tuple[float, ...], z0: float, z1: float, z2: float, z3: float, u: float) -> tuple[float, float, float, float]:
        emf = ke * z1
        if kind == "u":
            u = min(max(u, emf - band), emf + band)
        else:  # the input plus the disturbance (which enters where the voltage does) within the band
            u = min(max(u, emf - band - z3), emf + band - z3)
        return plain(fg, z0, z1, z2, z3, u)

    observer.observer_propagate = banded  # observer_update and WheelObserver look it up per call


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="straight", choices=("straight", "circle"))
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 4])
    ap.add_argument("--share", type=float, nargs="+", default=None,
                    help="coast this share of the periods in bursts of 1-6 and report divergence")
    ap.add_argument("--observer-band", choices=("none", "u", "u+d"), default="none",
                    help="an experimental power-stage band on the observer's input (module docstring)")
    args = ap.parse_args(argv)
    if args.observer_band != "none":
        band_observer(args.observer_band)
    if not 2.0 <= args.duration <= 600.0:
        ap.error("--duration must be in [2, 600] s")
    if args.share is not None:
        if not all(0.0 < v < 1.0 for v in args.share):
            ap.error("--share values must be in (0, 1)")
        for share in args.share:
            for seed in args.seeds:
                cells = [f"{model}: {diverges(model, args.scenario, args.duration, share, seed)}"
                         for model in ("commanded", "held")]
                print(f"share {share:.2f}, seed {seed}:  " + "  |  ".join(cells))
        return 0
    print(f"{args.scenario}, {args.duration:g} s, SSMC at the asr config's rate; coasted periods × burst length")
    for coasts, burst in ((0, 1), (100, 1), (600, 1), (300, 4), (150, 10)):
        for seed in args.seeds:
            cells = []
            for model in ("commanded", "held"):
                rms, tv = run(model, args.scenario, args.duration, coasts, burst, seed)
                cells.append(f"{model}: {rms * 1e3:6.3f} mm, {tv:6.1f} V/s")
            print(f"{coasts:4d} × {burst:2d}, seed {seed}:  " + "  |  ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
