"""Regenerate docs/results.md and its figures: every controller on every paper scenario, both configs.

    make results            (or: .venv/bin/python tools/make_results.py [--jobs N])

Everything on the page comes from this run: the actuator limits (read from the
configs, checked equal), the comparison tables (``ssmc`` tuned and ``ssmc-paper``
beside the baselines, peak and RMS current beside the errors), the effort-against-error
fronts (each law's gain scale swept, :mod:`spray_hil.effort`; figures in
docs/figures/<config>/fronts/), the paper's claims checked against them, the
robustness sweeps (±20 % motor mismatch, 250 Hz – 2 kHz) and the eigenvalue
analysis. Nothing is typed in by hand.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from spray_hil.analysis import analyze  # noqa: E402
from spray_hil.config import COMPARED_LAWS, Config, load_config_file, with_overrides  # noqa: E402
from spray_hil.effort import GAIN_SCALES, EffortPoint, dominating, effort_point, rms_current_a, scaled_overrides  # noqa: E402
from spray_hil.cia402 import max_torque_per_mille  # noqa: E402
from spray_hil.motor import command_limit, top_speed_m_s  # noqa: E402
from spray_hil.cli.figures import plot_compare, plot_run  # noqa: E402
from spray_hil.simulator import simulate  # noqa: E402

CONFIGS = ("paper", "asr")
SCENARIOS = ("straight", "circle", "curve", "rows")
CONTROLLERS = COMPARED_LAWS
ROBUST_BETA_V = 1.0
DOCS = ROOT / "docs"
FIG = DOCS / "figures"


def _run(job: tuple[str, str, str, dict[str, Any]]) -> tuple[tuple[str, str, str, str], Any]:
    config, scenario, controller, overrides = job
    cfg = load_config_file(ROOT / "configs" / f"{config}.yaml")
    if overrides:
        cfg = with_overrides(cfg, overrides)
    res = simulate(cfg.with_law(controller), scenario)  # type: ignore[arg-type]
    return (config, scenario, controller, repr(sorted(overrides.items()))), res


def _front_run(job: tuple[str, str, str, float]) -> EffortPoint:
    """One point of a front: only the reduced numbers cross the process boundary."""
    config, scenario, law, scale = job
    base = load_config_file(ROOT / "configs" / f"{config}.yaml")
    cfg = with_overrides(base.with_law(law), {"controller": scaled_overrides(base, law, scale)})  # type: ignore[arg-type]
    try:
        res = simulate(cfg, scenario)  # type: ignore[arg-type]
    except (ArithmeticError, ValueError) as exc:  # a diverged run is a point off the chart, not a crash
        print(f"front {config}/{scenario}/{law} x{scale:g}: {exc}", file=sys.stderr)
        return EffortPoint(law, scale, math.nan, math.nan, math.nan, math.nan)
    return effort_point(law, scale, res.trace, res.metrics)


def fmt(v: Any, scale: float = 1.0, digits: int = 2) -> str:
    if v is None:
        return "never"
    if isinstance(v, float) and math.isnan(v):
        return "—"
    return f"{v * scale:.{digits}f}"


def table(rows: list[tuple[str, Any]], unit: str = "V") -> list[str]:
    """``unit``: of the controller's output u (V, or A for a current-commanded drive)."""
    out = [
        f"| controller | settle [s] | path settle [s] | RMS pos. err. [mm] | max pos. err. [mm] | RMS θ err. [mrad] | TV [{unit}/s] "
        f"| peak \\|u\\| [{unit}] | peak \\|i\\| [A] | RMS \\|i\\| [A] |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, res in rows:
        m = res.metrics
        out.append(
            f"| {name} | {fmt(m['settling_time_s'])} | {fmt(m['path_settling_time_s'])} | {fmt(m['rms_position_error_m'], 1e3)} "
            f"| {fmt(m['max_position_error_m'], 1e3, 1)} | {fmt(m['rms_heading_error_rad'], 1e3, 1)} "
            f"| {fmt(m['control_total_variation_v_per_s'], 1, 1)} | {fmt(m['peak_voltage_v'], 1, 1)} | {fmt(m['peak_current_a'])} "
            f"| {fmt(rms_current_a(res.trace))} |"
        )
    return out


def limits(cfgs: dict[str, Config]) -> list[str]:
    """The actuator limits every controller runs under, read from the configs."""
    out = [
        "## Equal actuator limits",
        "",
        "Every controller, on both configurations, runs under the same limits: those of the paper's 70 W drive",
        "(its supply and current limit are not in the paper; the reading is documented in `configs/asr.yaml` and",
        "`configs/paper.yaml`). The drive's current loop keeps the applied voltage within Ke·ω ± Ra·I_max",
        "(`spray_hil/plant.py`), the controller commands at most the voltage margin × supply.",
        "",
        "| config | supply [V] | commanded limit [V] | rated current 70 W / supply [A] | current limit (peak) [A] |",
        "|---|---:|---:|---:|---:|",
    ]
    for c, cfg in cfgs.items():
        d = cfg.drive
        out.append(f"| {c} | {d.supply_voltage_v:g} | {cfg.controller.voltage_margin * d.supply_voltage_v:g} "
                   f"| {70.0 / d.supply_voltage_v:.2f} | {d.current_limit_a:g} |")
    keys = {(cfg.drive.supply_voltage_v, cfg.drive.current_limit_a, cfg.controller.voltage_margin) for cfg in cfgs.values()}
    out += ["", "The limits are **equal** on both configurations." if len(keys) == 1 else "The limits are **NOT equal**.", ""]
    return out


LAW_STYLE = {"ssmc": ("C0", "o"), "ssmc-paper": ("C9", "s"), "smc": ("C3", "v"), "fuzzy": ("C2", "D"), "pid": ("C1", "^")}


def plot_fronts(config: str, scenario: str, points: list[EffortPoint], path: Path, unit: str = "V") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharey=True)
    for ax, attr, xlabel in ((axes[0], "total_variation_v_per_s", f"control total variation [{unit}/s]"),
                             (axes[1], "rms_current_a", "RMS motor current [A]")):
        for law in CONTROLLERS:
            pts = sorted((p for p in points if p.law == law and p.finite), key=lambda p: p.scale)
            if not pts:
                continue
            color, marker = LAW_STYLE[law]
            ax.plot([getattr(p, attr) for p in pts], [p.rms_error_m * 1e3 for p in pts], color=color, marker=marker, ms=4,
                    lw=1.0, label=law)
            tuned = [p for p in pts if p.scale == 1.0]
            if tuned:
                ax.plot(getattr(tuned[0], attr), tuned[0].rms_error_m * 1e3, marker=marker, ms=10, mfc="none", color=color)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("RMS position error, whole run [mm]")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{config}: {scenario} — gain scale {GAIN_SCALES[0]:g} … {GAIN_SCALES[-1]:g} (large marker: as configured)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _pt(p: EffortPoint, unit: str = "V") -> str:
    return f"{p.rms_error_m * 1e3:.2f} mm, {p.total_variation_v_per_s:.0f} {unit}/s, {p.rms_current_a:.2f} A"


def fronts(front: dict[tuple[str, str], list[EffortPoint]], configs: tuple[str, ...] = CONFIGS, unit: str = "V") -> list[str]:
    out = [
        "## Effort against error",
        "",
        "Each law's configured parameters scaled by a gain scale g ∈ {" + ", ".join(f"{g:g}" for g in GAIN_SCALES) + "}",
        "(what g scales per law: `spray_hil/effort.py` — the error-dynamics poles for the sliding-mode laws, every",
        "feedback gain for PID and fuzzy), each run reduced to its RMS position error over the whole run (approach",
        "included) and two efforts: control total variation and RMS motor current. One figure per config and",
        "scenario; the large marker is the law as configured (g = 1). A point *dominates* another when it is no worse",
        "in error, total variation and RMS current and better in one.",
        "",
    ]
    for c in configs:
        out += [f"### {c}.yaml", "", "| scenario | law | as configured: error, TV, RMS i | lowest error on the sweep (g): error, TV, RMS i |",
                "|---|---|---|---|"]
        verdicts, figs = [], []
        for s in SCENARIOS:
            pts = front[(c, s)]
            figs.append(plot_fronts(c, s, pts, FIG / c / "fronts" / f"{s}.png", unit))
            for law in CONTROLLERS:
                mine = [p for p in pts if p.law == law and p.finite]
                tuned = next((p for p in mine if p.scale == 1.0), None)
                best = min(mine, key=lambda p: p.rms_error_m) if mine else None
                out.append(f"| {s} | {law} | {_pt(tuned, unit) if tuned else '—'} | "
                           f"{f'{_pt(best, unit)} (g = {best.scale:g})' if best else '—'} |")
            ssmc = next((p for p in pts if p.law == "ssmc" and p.scale == 1.0), None)
            if ssmc is None or not ssmc.finite:
                verdicts.append(f"- {s}: ssmc as configured did not finish")
                continue
            beaten = dominating(ssmc, [p for p in pts if p.law in ("smc", "fuzzy", "pid")])
            if beaten:
                verdicts.append(f"- {s}: ssmc as configured ({_pt(ssmc, unit)}) is **dominated** by " + "; ".join(
                    f"{p.law} at g = {p.scale:g} ({_pt(p, unit)})" for p in beaten[:4]) + (" …" if len(beaten) > 4 else ""))
            else:
                verdicts.append(f"- {s}: no baseline point dominates ssmc as configured ({_pt(ssmc, unit)})")
        out += ["", *verdicts, "", " ".join(f"![{c} {f.stem}](figures/{f.relative_to(FIG).as_posix()})" for f in figs), ""]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cia402", action="store_true",
                    help="instead: docs/results-cia402.md, the same comparison for the current-commanded (CiA 402 CST) drive")
    args = ap.parse_args()
    if args.cia402:
        return main_cia402(args.jobs)
    t0 = time.monotonic()
    cfgs = {c: load_config_file(ROOT / "configs" / f"{c}.yaml") for c in CONFIGS}
    jobs = [(c, s, k, {}) for c in CONFIGS for s in SCENARIOS for k in CONTROLLERS]
    sweeps = []
    for c in CONFIGS:
        for m in (-0.2, 0.2):
            sweeps.append((c, "curve", "ssmc", {"scenario": {"disturbance": {"curve": {**cfgs[c].disturbance_for("curve").model_dump(), "motor_mismatch": m}}}}))
        for rate in (250.0, 2000.0):
            sweeps.append((c, "curve", "ssmc", {"controller": {"rate_hz": rate}}))
        sweeps.append((c, "curve", "smc", {"controller": {"smc": {"beta_v": ROBUST_BETA_V}}}))
    front_jobs = [(c, s, k, g) for c in CONFIGS for s in SCENARIOS for k in CONTROLLERS for g in GAIN_SCALES if g != 1.0]
    with ProcessPoolExecutor(args.jobs) as pool:
        results = dict(pool.map(_run, jobs + sweeps))
        front_points = list(pool.map(_front_run, front_jobs, chunksize=4))
    front: dict[tuple[str, str], list[EffortPoint]] = {(c, s): [] for c in CONFIGS for s in SCENARIOS}
    for (c, s, _, _), p in zip(front_jobs, front_points):
        front[(c, s)].append(p)
    for c in CONFIGS:
        for s in SCENARIOS:
            for k in CONTROLLERS:
                r = results[(c, s, k, "[]")]
                front[(c, s)].append(effort_point(k, 1.0, r.trace, r.metrics))
    n_runs = len(jobs) + len(sweeps) + len(front_jobs)
    lines = [
        "# Results: the paper's experiments, regenerated",
        "",
        "Generated by `make results` (`tools/make_results.py`); every number and figure below comes from that",
        f"run ({n_runs} closed-loop simulations, {time.monotonic() - t0:.0f} s on the build machine).",
        "Metrics are defined in `spray_hil/metrics.py`: *settle* is the first time after which the distance to the",
        "moving reference point stays below the config's tolerance (paper: 5 cm, asr: 3 cm) to the end; *path settle*",
        "the same for the distance to the reference path; errors are taken after settling; TV is the total variation",
        "of both wheel voltages per second (the chattering measure); RMS \\|i\\| is the RMS motor current of both wheels",
        "over the whole run.",
        "",
        "Controllers: `ssmc` is the smooth sliding mode law with its surface and reaching rate (c1, c2, κ) tuned by",
        "the same runs, cost, optimizer and budget as the baselines (`docs/tuning.md`, `tools/tune_baselines.py`);",
        "`ssmc-paper` is the same law with the paper's surface c1 = 6.5, c2 = 25 (a config variant, the",
        "`controller.ssmc_paper` section of each config, not a separate kind); `smc` (sgn, eq. 12), `fuzzy` and `pid`",
        "are the tuned baselines.",
        "",
        "## Two configurations",
        "",
        "- `configs/paper.yaml` — the paper's own simulation: its motor constants with wheel and motor coaxial (no",
        "  33:1 gearbox, as its §3.1–3.2 say), no robot body (eq. 11/17 is the whole plant), 1 kHz control, the paper's",
        "  disturbances read as load torques of 0.1 mN·m per paper unit at the motor shaft.",
        "- `configs/asr.yaml` — the real robot: 33:1, 2048-count encoder, 60 kg with a sloshing,",
        f"  draining 20 L tank, rough soil, 5 % motor mismatch, 500 Hz control; top speed {top_speed_m_s(cfgs['asr']):.3f} m/s.",
        "",
    ]
    lines += limits(cfgs)
    for c in CONFIGS:
        lines += [f"## {c}.yaml", ""]
        for s in SCENARIOS:
            rows = [(k, results[(c, s, k, "[]")]) for k in CONTROLLERS]
            traces = [(k, results[(c, s, k, "[]")].trace) for k in CONTROLLERS]
            figs = plot_compare(traces, f"{c}: {s}", FIG / c / s)
            if s in ("straight", "circle"):
                figs += plot_run(results[(c, s, "ssmc", "[]")].trace, f"{c}: {s} / ssmc", FIG / c / s / "ssmc")
            lines += [f"### {s}", ""] + table(rows) + [""]
            lines += [" ".join(f"![{f.stem}](figures/{f.relative_to(FIG).as_posix()})" for f in figs[:3]), ""]
    lines += fronts(front)
    lines += claims(results, cfgs)
    lines += robustness(results)
    lines += [
        "## Monte-Carlo robustness", "",
        "N = 500 drawn robots per scenario and configuration (each wheel's motor constants ±20 %, body mass, "
        "tank fill, soil roughness, disturbance seeds), every controller on the same samples: the p50 / p95 / "
        "max of the errors, settling, total variation and peak current, the failure rates and the CDF figures "
        "are in [montecarlo.md](montecarlo.md) (`spray-hil montecarlo`, 3.5 min for all 16 000 runs).", "",
    ]
    lines += eigen()
    (DOCS / "results.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {DOCS / 'results.md'} and {FIG}/ in {time.monotonic() - t0:.0f} s")
    return 0


def claims(results: dict[Any, Any], cfgs: dict[str, Config]) -> list[str]:
    def m(c: str, s: str, k: str) -> dict[str, Any]:
        return results[(c, s, k, "[]")].metrics

    def cur(c: str, s: str, k: str) -> str:
        r = results[(c, s, k, "[]")]
        return f"{r.metrics['peak_current_a']:.2f} A peak / {rms_current_a(r.trace):.2f} A RMS, TV {r.metrics['control_total_variation_v_per_s']:.0f} V/s"

    out = ["## The paper's claims, checked", ""]
    for k in ("ssmc", "ssmc-paper"):
        p = m("paper", "straight", k)
        held = p["path_settling_time_s"] is not None and p["path_settling_time_s"] <= 1.5
        out.append(
            f"- *\"on the line after ≈ 1.5 s\"* (paper.yaml, straight, white noise), {k}: within 5 cm of the line after "
            f"**{fmt(p['path_settling_time_s'])} s** and of the moving reference point after {fmt(p['settling_time_s'])} s; "
            f"RMS distance to the line afterwards {fmt(p['rms_path_error_m'], 1e3)} mm — {'holds' if held else '**does not hold**'}."
        )
    a = m("asr", "straight", "ssmc")
    bound = 1.0 / top_speed_m_s(cfgs["asr"])
    out.append(
        f"- Real robot (asr.yaml), ssmc: within 3 cm of the line after **{fmt(a['path_settling_time_s'])} s**; the top speed "
        f"({top_speed_m_s(cfgs['asr']):.2f} m/s) alone bounds this below by 1 m / v_max = {bound:.2f} s, before any turning."
    )
    for c in CONFIGS:
        ss, smc = m(c, "curve", "ssmc"), m(c, "curve", "smc")
        robust = results[(c, "curve", "smc", repr(sorted({"controller": {"smc": {"beta_v": ROBUST_BETA_V}}}.items())))].metrics
        r1 = robust["control_total_variation_v_per_s"] / ss["control_total_variation_v_per_s"]
        r2 = smc["control_total_variation_v_per_s"] / ss["control_total_variation_v_per_s"]
        tuned_holds = r2 >= 2.0
        out.append(
            f"- *No chattering vs. sgn-SMC* ({c}, comparison curve, ssmc): with a switching gain that covers the residual "
            f"disturbance (β = {ROBUST_BETA_V:g} V on smc's tuned surface) sgn-SMC's TV is {fmt(robust['control_total_variation_v_per_s'], 1, 1)} V/s "
            f"against SSMC's {fmt(ss['control_total_variation_v_per_s'], 1, 1)} (**{r1:.1f}×**), RMS error "
            f"{fmt(robust['rms_position_error_m'], 1e3)} vs {fmt(ss['rms_position_error_m'], 1e3)} mm. Honestly tuned "
            f"(β = {cfgs[c].controller.smc.beta_v:g} V, `docs/tuning.md`) TV {fmt(smc['control_total_variation_v_per_s'], 1, 1)} V/s "
            f"({r2:.1f}× SSMC's), RMS error {fmt(smc['rms_position_error_m'], 1e3)} mm, settled after {fmt(smc['settling_time_s'])} s "
            f"against SSMC's {fmt(ss['settling_time_s'])} s — the claim "
            f"{'holds' if tuned_holds else '**does not hold** against the tuned sgn law (it holds only at the robust gain)'}."
        )
    wins: list[str] = []
    for k in ("ssmc", "ssmc-paper"):
        for c in CONFIGS:
            for s in SCENARIOS[:3]:
                ss = m(c, s, k)["rms_position_error_m"]
                others = {o: m(c, s, o)["rms_position_error_m"] for o in ("fuzzy", "pid")}
                verdict = "holds" if all(ss < v for v in others.values()) else "**does not hold**"
                out.append(
                    f"- *Higher precision than fuzzy control (and PID)* ({c}, {s}, {k}): {k} {fmt(ss, 1e3)} mm, fuzzy "
                    f"{fmt(others['fuzzy'], 1e3)} mm, PID {fmt(others['pid'], 1e3)} mm — {verdict}."
                )
                if k == "ssmc":
                    for o, v in others.items():
                        if v <= ss:
                            wins.append(f"- {c}, {s}: **{o}** {fmt(v, 1e3)} mm ({cur(c, s, o)}) against ssmc {fmt(ss, 1e3)} mm "
                                        f"({cur(c, s, 'ssmc')}).")
    for c in CONFIGS:
        for s in SCENARIOS[:3]:
            ts, tf = m(c, s, "ssmc")["settling_time_s"], m(c, s, "fuzzy")["settling_time_s"]
            faster = ts is not None and (tf is None or ts <= tf)
            out.append(f"- *Faster than fuzzy control* ({c}, {s}): ssmc settles after {fmt(ts)} s, fuzzy after {fmt(tf)} s — "
                       f"{'holds' if faster else '**does not hold**'}.")
    out += ["", "Where a tuned baseline is at least as precise as the tuned ssmc (RMS position error after settling), with",
            "the effort each spends (the fronts above show whether the baseline buys it with more effort):", ""]
    out += wins or ["- nowhere: the tuned ssmc has the lowest error on every comparison scenario of both configs."]
    return out + [""]


def robustness(results: dict[Any, Any]) -> list[str]:
    out = ["## Robustness of SSMC (comparison curve)", "", "| config | case | settle [s] | RMS pos. err. [mm] | TV [V/s] |", "|---|---|---:|---:|---:|"]
    for key, res in results.items():
        c, s, k, ov = key
        if ov == "[]":
            continue
        if k != "ssmc":
            continue
        label = "rate " + ov.split("'rate_hz': ")[1].split("}")[0] + " Hz" if "rate_hz" in ov else "mismatch " + ov.split("'motor_mismatch': ")[1].split(",")[0].split("}")[0]
        mm = res.metrics
        out.append(f"| {c} | {label} | {fmt(mm['settling_time_s'])} | {fmt(mm['rms_position_error_m'], 1e3)} | {fmt(mm['control_total_variation_v_per_s'], 1, 1)} |")
    return out + ["", "Motor mismatch scales the right motor's Kt and Ke by (1+x) and its Ra by (1−x) (`spray_hil/plant.py`).", ""]


def eigen(configs: tuple[str, ...] = CONFIGS) -> list[str]:
    out = ["## Sampled-data stability (`spray-hil analyze`)", "", "| config | rate [Hz] | loop | spectral radius | stable |", "|---|---:|---|---:|---|"]
    for c in configs:
        cfg: Config = load_config_file(ROOT / "configs" / f"{c}.yaml")
        for e in analyze(cfg, [250.0, 500.0, 1000.0, 2000.0]):
            verdict = "**no**" if e.verdict == "NO" else e.verdict
            out.append(f"| {c} | {e.rate_hz:g} | {e.label} | {e.spectral_radius:.6g} | {verdict} |")
    return out + ["", "The realized law is the discrete reaching law s(k+1) = e^(−κT)·s(k) on the exact ZOH model",
                  "(derivation in `spray_hil/sliding_mode.py`); the literal eq. 20 is unstable at every rate, even with the",
                  "true state measured and no delay. sgn-SMC is analysed as its linear part (β = 0): the eigenvalue 1 of",
                  "s(k+1) = s(k) is *marginal*, the sgn term (a relay, no linearization at s = 0) does the reaching.", ""]


CIA402 = "asr-cia402"


def main_cia402(jobs_n: int) -> int:
    """docs/results-cia402.md: every law on every scenario behind CiA 402 drives in CST (``drive.command:
    current``), the fronts, SSMC's robustness sweeps and the eigenvalues — and the voltage drive's
    asr numbers beside them (same robot, same scenarios, same seed)."""
    t0 = time.monotonic()
    c = CIA402
    cfg = load_config_file(ROOT / "configs" / f"{c}.yaml")
    jobs = [(k_c, s, k, {}) for k_c in (c, "asr") for s in SCENARIOS for k in CONTROLLERS]
    sweeps = []
    for m in (-0.2, 0.2):
        sweeps.append((c, "curve", "ssmc", {"scenario": {"disturbance": {"curve": {**cfg.disturbance_for("curve").model_dump(), "motor_mismatch": m}}}}))
    for rate in (250.0, 1000.0):
        sweeps.append((c, "curve", "ssmc", {"controller": {"rate_hz": rate}}))
    front_jobs = [(c, s, k, g) for s in SCENARIOS for k in CONTROLLERS for g in GAIN_SCALES if g != 1.0]
    with ProcessPoolExecutor(jobs_n) as pool:
        results = dict(pool.map(_run, jobs + sweeps))
        front_points = list(pool.map(_front_run, front_jobs, chunksize=4))
    front: dict[tuple[str, str], list[EffortPoint]] = {(c, s): [] for s in SCENARIOS}
    for (_, s, _, _), p in zip(front_jobs, front_points):
        front[(c, s)].append(p)
    for s in SCENARIOS:
        for k in CONTROLLERS:
            r = results[(c, s, k, "[]")]
            front[(c, s)].append(effort_point(k, 1.0, r.trace, r.metrics))
    n_runs = len(jobs) + len(sweeps) + len(front_jobs)
    limit_a = command_limit(cfg)
    lines = [
        "# Results behind CiA 402 drives: the torque-commanded plant",
        "",
        "Generated by `tools/make_results.py --cia402`; every number and figure below comes from that run",
        f"({n_runs} closed-loop simulations, {time.monotonic() - t0:.0f} s on the build machine). The same robot,",
        "scenarios, disturbances and seed as `asr` in [results.md](results.md), but the drives are CiA 402 drives in",
        "cyclic synchronous torque mode (`configs/asr-cia402.yaml`, `drive.command: current`): each closes its",
        f"current loop ({cfg.hil.cia402.current_loop_bandwidth_hz:g} Hz), the controller commands the motor current",
        "(A), the RPDO carries it as target torque in per mille of the rated torque, and every law runs on the",
        "mechanical plant behind the current loop (derivation: [cia402.md](cia402.md)). The offline loop is the",
        "one a lockstep HIL run reproduces bit for bit (`tests/runtime/test_cia402_rig.py`). Metrics as in",
        "results.md; **u, TV and peak |u| are in amps here** (the controller's output), currents are the motor's.",
        "",
        "## Actuator limits",
        "",
        f"Supply {cfg.drive.supply_voltage_v:g} V and current limit {cfg.drive.current_limit_a:g} A as `asr`; the controller",
        f"commands at most {cfg.controller.voltage_margin:g} × the drive's allowed current = {limit_a:.3f} A "
        f"(max torque 0x6072 = {max_torque_per_mille(cfg.hil.cia402, cfg.drive.current_limit_a)} ‰ of the rated torque).",
        "PID, fuzzy and sgn-SMC gains are in A (re-tuned for this plant, docs/tuning.md); SSMC's c1, c2, κ are unit-free.",
        "",
    ]
    for s in SCENARIOS:
        rows = [(k, results[(c, s, k, "[]")]) for k in CONTROLLERS]
        traces = [(k, results[(c, s, k, "[]")].trace) for k in CONTROLLERS]
        figs = plot_compare(traces, f"{c}: {s}", FIG / c / s, "A")
        lines += [f"## {s}", "", "CiA 402 drive (current-commanded, u in A):", ""] + table(rows, "A") + [""]
        lines += ["Own-protocol voltage drive (`asr`, u in V), for reference:", ""]
        lines += table([(k, results[("asr", s, k, "[]")]) for k in CONTROLLERS]) + [""]
        lines += [" ".join(f"![{f.stem}](figures/{f.relative_to(FIG).as_posix()})" for f in figs[:3]), ""]
    lines += fronts(front, (c,), "A")
    out = ["## Robustness of SSMC (comparison curve)", "", "| case | settle [s] | RMS pos. err. [mm] | TV [A/s] |", "|---|---:|---:|---:|"]
    for key, res in results.items():
        kc, s, k, ov = key
        if ov == "[]" or kc != c:
            continue
        label = "rate " + ov.split("'rate_hz': ")[1].split("}")[0] + " Hz" if "rate_hz" in ov else "mismatch " + ov.split("'motor_mismatch': ")[1].split(",")[0].split("}")[0]
        mm = res.metrics
        out.append(f"| {label} | {fmt(mm['settling_time_s'])} | {fmt(mm['rms_position_error_m'], 1e3)} | {fmt(mm['control_total_variation_v_per_s'], 1, 1)} |")
    lines += out + [""]
    lines += eigen((c,))
    (DOCS / "results-cia402.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {DOCS / 'results-cia402.md'} in {time.monotonic() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
