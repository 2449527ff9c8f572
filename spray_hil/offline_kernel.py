"""The offline closed loop as one compiled kernel: controller, plant and disturbances, no Python per cycle.

:func:`spray_hil.simulator.simulate` spends most of a cycle in the interpreter:
building the controller's value objects, calling methods, crossing into the
plant's compiled inner loop. :func:`run_cycles` runs whole stretches of the
loop in one numba call instead. It is not a second controller: its controller
cycle is :func:`spray_hil.controller_kernel.controller_cycle`, which composes the
same plain-float functions that :class:`~spray_hil.controller.TrackingController`
calls every period (and which the HIL loop's compiled controller calls too), and
its plant is the plant's own :func:`spray_hil.plant_kernel._advance`, in the
order of the simulator's loop (docs/design.md §1). Compiled without fast-math
or FMA contraction, with the libm transcendentals CPython calls, it gives the
same bits as the Python loop, so a lockstep HIL run still equals the offline
simulator bit for bit, with either controller.

What stays in Python: building the controller and the plant (their constants
come from the same constructors), the plant's :meth:`~spray_hil.plant.RobotPlant.refresh`
(a new matrix exponential when the tank has drained 0.25 L, the next seeded
white-noise block), progress callbacks, and the path errors and metrics after
the run. The kernel returns to Python for each of those and resumes where it
stopped (cycle k, physics substep j).

Covered: every law of the comparison (``ssmc``, ``smc``, ``pid``, ``fuzzy``) on every
scenario. The baselines' integrator, its anti-windup memory and the PID's derivative
filter are floats of the controller state; the fuzzy surface is the same lookup table
(:func:`spray_hil.fuzzy.surface`) as an array, interpolated by the same
:func:`~spray_hil.fuzzy.lookup`. Only the demonstration-only ``ssmc-literal`` runs in
the Python loop (:func:`supports` says which). The kernel also counts the cycles whose
law output was not finite (:func:`run_offline_counted`), what the controller reports as
the fault "non-finite control output".
"""

from __future__ import annotations

import functools
import math
import types
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from spray_hil.controller import TrackingController
from spray_hil.controller_kernel import (
    _COUNTS_PER_RAD, _PERIOD_NS, _RESOLUTION, _SLIDING, _SUBSTEPS, _SUPPLY, _T, _TP0, _TP1, _TP2, _TRAJ, _U, _ULAST_L,
    _ULAST_R, _WHEEL_L, _WHEEL_R, HELPERS as _CONTROLLER_HELPERS, N_OUT, OUT_LATCHED, controller_constants,
    controller_cycle, reference_of, register_helpers,
)
# the state layout (tests read the baselines' slots) and supports() are also read from here
from spray_hil.controller_kernel import _I_L, _I_R, _NONFINITE, _RATE_F_L, _RATE_F_R, N_PAR, N_STATE, supports  # noqa: F401
from spray_hil.plant import RobotPlant, command_quantized
from spray_hil.plant_kernel import _CMD_L, _CMD_R, _PTH, _PX, _PY, _advance, _fingerprint

TRACE_COLUMNS = 16  # the layout of spray_hil.simulator.TraceRecorder: t, pose, ref, path, u, i, s, ω


def run_cycles(
    k: int, j: int, resume: bool, stop: int, cs: Any, cp: Any, segments: Any, table: Any, x: Any, aux: Any, par: Any,
    soil: Any, white: Any, trace: Any,
) -> tuple[int, int, bool]:
    """Cycles k … stop−1 of the offline loop; ``resume``: cycle k's controller has run, its plant step is at substep j.

    Returns (k, j, refresh): (stop, 0, False) when done, or the cycle and substep at
    which the plant needs :meth:`~spray_hil.plant.RobotPlant.refresh` before resuming.
    ``cs`` is the controller state, ``cp`` its constants (layout in
    :mod:`spray_hil.controller_kernel`), ``table`` the fuzzy surface (unused by the other
    laws), ``trace`` the (n, TRACE_COLUMNS) buffer. Lists (pure Python) or float64 arrays (compiled).
    """
    t_ahead, period_ns = cp[_T], int(cp[_PERIOD_NS])
    traj, tp0, tp1, tp2 = int(cp[_TRAJ]), cp[_TP0], cp[_TP1], cp[_TP2]
    resolution, supply, counts_per_rad, substeps = cp[_RESOLUTION], cp[_SUPPLY], cp[_COUNTS_PER_RAD], int(cp[_SUBSTEPS])
    out = np.zeros(N_OUT)  # the controller cycle's ControlOutput floats
    while k < stop:
        if not resume:
            # --- controller cycle k: TrackingController.step with the plant's counts, every drive as commanded ---
            t_ns = k * period_ns
            c_l = math.floor(x[0] * counts_per_rad)
            c_r = math.floor(x[1] * counts_per_rad)
            controller_cycle(cs, cp, segments, table, out, t_ns, c_l, c_r, True, OUT_LATCHED, OUT_LATCHED, 0.0, 0.0)
            # --- the simulator's trace row, then the plant gets the command of cycle k−1 ---
            t_s = t_ns * 1e-9
            rt = reference_of(t_s, traj, tp0, tp1, tp2, segments)
            row = trace[k]
            row[0], row[1], row[2], row[3] = t_s, aux[_PX], aux[_PY], aux[_PTH]
            row[4], row[5], row[6], row[7] = rt[1], rt[2], rt[3], 0.0
            row[8], row[9], row[10], row[11] = out[_U], out[_U + 1], x[4], x[5]
            row[12], row[13], row[14], row[15] = out[_WHEEL_L + _SLIDING], out[_WHEEL_R + _SLIDING], x[2], x[3]
            aux[_CMD_L] = command_quantized(cs[_ULAST_L], resolution, supply)
            aux[_CMD_R] = command_quantized(cs[_ULAST_R], resolution, supply)
        resume = False
        j = _advance(x, aux, par, soil, white, j, substeps)
        if j < substeps:
            return k, j, True
        j = 0
        k += 1
    return k, 0, False


_HELPERS: tuple[Callable[..., Any], ...] = (*_CONTROLLER_HELPERS, controller_cycle, command_quantized, _advance)


@functools.cache
def compiled_run_cycles() -> Callable[..., tuple[int, int, bool]] | None:
    """numba build of :func:`run_cycles` (same source and bits, built once per process), or None without numba."""
    if not register_helpers():  # the controller cycle's and the plant's helpers
        return None
    import numba  # type: ignore[import-not-found,import-untyped,unused-ignore]
    from numba.extending import register_jitable  # type: ignore[import-not-found,import-untyped,unused-ignore]

    for helper in (command_quantized, _advance):
        register_jitable(helper)
    kernel = types.FunctionType(run_cycles.__code__, run_cycles.__globals__, run_cycles.__name__)
    kernel.__qualname__ = f"run_cycles_{_fingerprint((run_cycles, *_HELPERS))}"
    compiled: Callable[..., tuple[int, int, bool]] = numba.njit(cache=True, fastmath=False, error_model="python")(kernel)
    return compiled


def kernel_constants(
    ctrl: TrackingController, plant: RobotPlant, trajectory: object
) -> tuple[list[float], list[float], list[float], list[float]]:
    """(controller state, controller constants, rows segment table, fuzzy surface) of a controller and a plant, as lists."""
    if not supports(ctrl.kind, trajectory, ctrl.cfg.drive.command):
        raise ValueError(f"offline kernel: controller {ctrl.kind!r} on {type(trajectory).__name__} with drive.command "
                         f"{ctrl.cfg.drive.command!r} runs in the Python loop")
    cs, cp, segments, table = controller_constants(ctrl, trajectory)
    cp[_RESOLUTION], cp[_SUPPLY], cp[_COUNTS_PER_RAD] = plant.command_limits
    cp[_SUBSTEPS] = float(plant.substeps)
    return cs, cp, segments, table


def run_offline(
    ctrl: TrackingController, plant: RobotPlant, trajectory: object, n: int,
    progress: Callable[[int, int], None] | None = None, compiled: bool = True,
) -> NDArray[np.float64]:
    """n cycles of the simulator's loop; returns the (n, TRACE_COLUMNS) trace, rows as TraceRecorder's.

    ``compiled=False`` runs the same source in pure Python (slow; for tests). The
    plant must then be built with ``jit=False``, otherwise with the compiled inner loop.
    """
    return run_offline_counted(ctrl, plant, trajectory, n, progress, compiled)[0]


def run_offline_counted(
    ctrl: TrackingController, plant: RobotPlant, trajectory: object, n: int,
    progress: Callable[[int, int], None] | None = None, compiled: bool = True,
) -> tuple[NDArray[np.float64], int]:
    """:func:`run_offline` and the number of cycles whose law output was not finite (sent as 0 V)."""
    kernel = compiled_run_cycles() if compiled else run_cycles
    if kernel is None:
        raise ValueError("offline kernel: numba is not installed (pip install numba), use the Python loop")
    if plant.jit != compiled:
        raise ValueError(f"offline kernel: compiled={compiled} needs a plant built with jit={compiled}")
    cs_l, cp_l, seg_l, table_l = kernel_constants(ctrl, plant, trajectory)
    store: Callable[[list[float]], Any] = (lambda v: np.array(v, np.float64)) if compiled else list
    cs, cp, segments, table = store(cs_l), store(cp_l), store(seg_l), store(table_l)
    trace = np.full((max(n, 1), TRACE_COLUMNS), np.nan)
    x, aux = plant.kernel_state()
    every = max(1, n // 100)
    k = j = 0
    resume = False
    while k < n:
        # the Python loop reports after cycles 0, every, 2·every, …: stop just after each
        stop = min(n, (k + every - 1) // every * every + 1) if progress is not None else n
        par, soil, white = plant.kernel_tables()
        k, j, resume = kernel(k, j, resume, stop, cs, cp, segments, table, x, aux, par, soil, white, trace)
        if resume:
            plant.refresh()
        elif progress is not None and (k - 1) % every == 0:
            progress(k - 1, n)
    plant.kernel_done(x)
    return trace[:n], int(cs[_NONFINITE])
