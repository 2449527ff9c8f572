"""PNG figures of runs: the paper's figures 6–11 for one run, 14–15 for a comparison."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a window: CI and robots have no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from spray_hil.metrics import RunTrace, wrap  # noqa: E402

_STYLE = {"ssmc": "C0", "ssmc-paper": "C9", "smc": "C3", "fuzzy": "C2", "pid": "C1", "ssmc-literal": "C4"}


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_run(trace: RunTrace, title: str, out_dir: Path, unit: str = "V") -> list[Path]:
    """Trajectory (Fig. 6/10), x/y/θ tracking (Figs. 7–9), errors (Fig. 11), commands.

    ``unit``: of the controller's output (V, or A for a current-commanded drive).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    t, p, r = trace.t_s, trace.pose, trace.reference
    files = []

    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(r[:, 0], r[:, 1], "k--", lw=1.2, label="reference")
    ax.plot(p[:, 0], p[:, 1], "C0", lw=1.5, label="robot")
    ax.plot(p[0, 0], p[0, 1], "C0o")
    ax.set(xlabel="x [m]", ylabel="y [m]", title=f"{title}: trajectory")
    ax.axis("equal")
    ax.grid(True, alpha=0.3)
    ax.legend()
    files.append(_save(fig, out_dir / "trajectory.png"))

    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for i, (name, unit) in enumerate((("x", "m"), ("y", "m"), ("θ", "rad"))):
        axes[i].plot(t, r[:, i], "k--", lw=1.2, label="reference")
        axes[i].plot(t, p[:, i], "C0", lw=1.2, label="robot")
        axes[i].set_ylabel(f"{name} [{unit}]")
        axes[i].grid(True, alpha=0.3)
    axes[0].legend(loc="best")
    axes[0].set_title(f"{title}: x, y, θ tracking")
    axes[-1].set_xlabel("t [s]")
    files.append(_save(fig, out_dir / "tracking.png"))

    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    errs = (r[:, 0] - p[:, 0], r[:, 1] - p[:, 1], wrap(r[:, 2] - p[:, 2]))
    for i, (name, unit) in enumerate((("x error", "m"), ("y error", "m"), ("θ error", "rad"))):
        axes[i].plot(t, errs[i], "C3", lw=1.0)
        axes[i].set_ylabel(f"{name} [{unit}]")
        axes[i].grid(True, alpha=0.3)
    axes[0].set_title(f"{title}: tracking errors")
    axes[-1].set_xlabel("t [s]")
    files.append(_save(fig, out_dir / "errors.png"))

    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    axes[0].plot(t, trace.voltage_v[:, 0], lw=0.8, label="left")
    axes[0].plot(t, trace.voltage_v[:, 1], lw=0.8, label="right")
    axes[0].set_ylabel("voltage [V]" if unit == "V" else f"command [{unit}]")
    axes[0].legend()
    axes[1].plot(t, trace.current_a[:, 0], lw=0.8, label="left")
    axes[1].plot(t, trace.current_a[:, 1], lw=0.8, label="right")
    axes[1].set_ylabel("current [A]")
    axes[1].set_xlabel("t [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
    axes[0].set_title(f"{title}: drive voltages and currents")
    files.append(_save(fig, out_dir / "voltages.png"))
    return files


def plot_compare(traces: Sequence[tuple[str, RunTrace]], title: str, out_dir: Path, unit: str = "V") -> list[Path]:
    """Overlays of all controllers (the paper's Figs. 14 and 15, plus errors and voltages)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    ref = traces[0][1].reference
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.2, label="reference")
    for name, tr in traces:
        ax.plot(tr.pose[:, 0], tr.pose[:, 1], color=_STYLE.get(name), lw=1.2, label=name)
    ax.set(xlabel="x [m]", ylabel="y [m]", title=f"{title}: trajectories")
    ax.axis("equal")
    ax.grid(True, alpha=0.3)
    ax.legend()
    files.append(_save(fig, out_dir / "compare_trajectory.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, tr in traces:
        err = np.hypot(tr.pose[:, 0] - tr.reference[:, 0], tr.pose[:, 1] - tr.reference[:, 1])
        ax.semilogy(tr.t_s, np.maximum(err, 1e-5), color=_STYLE.get(name), lw=1.0, label=name)
    ax.set(xlabel="t [s]", ylabel="position error [m]", title=f"{title}: position error")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    files.append(_save(fig, out_dir / "compare_errors.png"))

    fig, axes = plt.subplots(len(traces), 1, figsize=(7, 1.8 * len(traces) + 0.6), sharex=True, squeeze=False)
    for ax, (name, tr) in zip(axes[:, 0], traces):
        ax.plot(tr.t_s, tr.voltage_v[:, 0], color=_STYLE.get(name), lw=0.6)
        ax.set_ylabel(f"{name}\nu_left [{unit}]")
        ax.grid(True, alpha=0.3)
    axes[0, 0].set_title(f"{title}: left drive {'voltage' if unit == 'V' else 'command'} (chattering)")
    axes[-1, 0].set_xlabel("t [s]")
    files.append(_save(fig, out_dir / "compare_voltage.png"))
    return files
