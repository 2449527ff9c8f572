"""The plant's inner loop: one control period of physics steps on plain floats, compiled when it can be.

One control period of :class:`spray_hil.plant.RobotPlant` is ``substeps`` physics steps of
plain float arithmetic in :func:`_advance` (no per-step arrays). The angles do not feed back
(columns 0 and 1 of Φ are unit vectors), so the ZOH update is the 4×8 block on
[ωL, ωR, iL, iR, uL, uR, τL, τR] plus the angle increments, summed left to right
in that order: the result is the same on every machine (a BLAS matrix product
may use FMA and another order depending on the CPU). With the plant's ``jit=True`` (the
default when numba is installed) :func:`_advance` is compiled by numba from the
same source and gives the same bits: no fast-math, no FMA contraction, the
libm transcendentals that CPython calls.

Apart from :class:`spray_hil.plant.RobotPlant` because this is the unit numba compiles and
caches: :func:`_advance`, the float functions it inlines (:data:`_HELPERS`), the layout of
the ``aux`` and ``par`` vectors it shares with the plant, and the build (:func:`compiled_advance`,
:func:`jit_available`). :func:`_fingerprint`, the cache key of an inlined helper's code, also
names the compiled controller cycle (:mod:`spray_hil.controller_kernel`) and the offline loop
(:mod:`spray_hil.offline_kernel`), which inline this loop in turn.
"""

from __future__ import annotations

import functools
import hashlib
import math
import types
from collections.abc import Callable
from typing import Any

from spray_hil.disturbances import SOIL_MODES, soil_sum, time_torques, white_slot
from spray_hil.kinematics import odometry_increment, sinc
from spray_hil.tank import slosh_loads, tank_step

_SPRAYING_SPEED_M_S = 0.05
_REDISCRETIZE_LITRES = 0.25

# aux: the plant's float state besides x
(
    _PX, _PY, _PTH, _TRAVEL_L, _TRAVEL_R, _TIME, _V_PREV, _LIQUID, _LONG, _LONG_RATE, _LAT, _LAT_RATE, _UL, _UR, _CMD_L, _CMD_R,
    _WHITE_BLOCK,
) = range(17)
_N_AUX = 17
# par: the model's constants; first the ZOH block, 6 rows × 8 coefficients of [ωL, ωR, iL, iR, uL, uR, τL, τR]:
# the new ωL, ωR, iL, iR, then the increments of θL, θR
_PHI = 0
(
    _ROLLING, _DISCRETIZED_L, _KE_L, _KE_R, _HEAD_L, _HEAD_R, _S0, _COULOMB, _W2M, _R, _B, _N, _NB, _DT,
    _HAS_TANK, _SLOSH, _DRAIN, _DENSITY, _FRACTION, _OMEGA, _TWO_ZETA, _OFFSET, _DRAINED, _NEG_W2, _TWO_ZW,
    _SOIL_AMP, _WHITE_STD, _WHITE_PERIOD, _CONSTANT, _SINE_AMP, _SINE_W,
) = range(48, 79)
_N_PAR = 79


def power_stage_v(command_v: float, back_emf_v_s_per_rad: float, speed_rad_s: float, headroom_v: float) -> float:
    """The voltage the drive applies: its current limit keeps it within Ke·ω ± Ra·I_max."""
    emf = back_emf_v_s_per_rad * speed_rad_s
    return min(max(command_v, emf - headroom_v), emf + headroom_v)


def shaft_load_n_m(
    wheel_load_n_m: float, rolling_n_m: float, speed_rad_s: float, smoothing_rad_s: float, wheel_to_motor: float, coulomb_n_m: float
) -> float:
    """Load torque at a motor shaft: wheel-axle load plus rolling resistance through the gearbox, plus Coulomb friction."""
    return (wheel_load_n_m + rolling_n_m * math.tanh(speed_rad_s / smoothing_rad_s)) * wheel_to_motor + coulomb_n_m * math.tanh(speed_rad_s)


def _advance(x: Any, aux: Any, par: Any, soil: Any, white: Any, first: int, stop: int) -> int:
    """Physics steps ``first``..``stop``−1 of one control period, in place on ``x`` and ``aux``.

    The commanded voltages (after the supply clamp) are in ``aux``; ``soil``
    holds the modes of the rough-soil field, ``white`` the white-noise block
    ``aux[_WHITE_BLOCK]``. Returns the index of the next step: ``stop``, or
    earlier when the caller must first recompute Φ, Γ (the liquid has moved far
    enough from the discretization point) or load the next white-noise block.
    The arguments are lists (pure Python) or float64 arrays (compiled); the code
    reads the same either way.
    """
    f20, f21, f22, f23, f24, f25, f26, f27 = par[0], par[1], par[2], par[3], par[4], par[5], par[6], par[7]
    f30, f31, f32, f33, f34, f35, f36, f37 = par[8], par[9], par[10], par[11], par[12], par[13], par[14], par[15]
    f40, f41, f42, f43, f44, f45, f46, f47 = par[16], par[17], par[18], par[19], par[20], par[21], par[22], par[23]
    f50, f51, f52, f53, f54, f55, f56, f57 = par[24], par[25], par[26], par[27], par[28], par[29], par[30], par[31]
    f00, f01, f02, f03, f04, f05, f06, f07 = par[32], par[33], par[34], par[35], par[36], par[37], par[38], par[39]
    f10, f11, f12, f13, f14, f15, f16, f17 = par[40], par[41], par[42], par[43], par[44], par[45], par[46], par[47]
    rolling, ke_l, ke_r, head_l, head_r = par[_ROLLING], par[_KE_L], par[_KE_R], par[_HEAD_L], par[_HEAD_R]
    s0, coulomb, w2m, r, b, n, nb, dt = par[_S0], par[_COULOMB], par[_W2M], par[_R], par[_B], par[_N], par[_NB], par[_DT]
    has_tank, slosh, drain = par[_HAS_TANK] != 0.0, par[_SLOSH] != 0.0, par[_DRAIN] != 0.0
    density, fraction, omega, two_zeta, offset = par[_DENSITY], par[_FRACTION], par[_OMEGA], par[_TWO_ZETA], par[_OFFSET]
    drained, neg_w2, two_zw, soil_amp, discretized = par[_DRAINED], par[_NEG_W2], par[_TWO_ZW], par[_SOIL_AMP], par[_DISCRETIZED_L]
    white_std, white_period, constant, sine_amp, sine_w = par[_WHITE_STD], par[_WHITE_PERIOD], par[_CONSTANT], par[_SINE_AMP], par[_SINE_W]
    block = aux[_WHITE_BLOCK]
    x0, x1, x2, x3, x4, x5 = x[0], x[1], x[2], x[3], x[4], x[5]
    px, py, pth, trl, trr, t = aux[_PX], aux[_PY], aux[_PTH], aux[_TRAVEL_L], aux[_TRAVEL_R], aux[_TIME]
    v_prev, liq, zl, zlr, za, zar = aux[_V_PREV], aux[_LIQUID], aux[_LONG], aux[_LONG_RATE], aux[_LAT], aux[_LAT_RATE]
    ul, ur, command_l_v, command_r_v = aux[_UL], aux[_UR], aux[_CMD_L], aux[_CMD_R]
    j = first
    while j < stop:
        if has_tank and abs(liq - discretized) > _REDISCRETIZE_LITRES:
            break
        ul = power_stage_v(command_l_v, ke_l, x2, head_l)
        ur = power_stage_v(command_r_v, ke_r, x3, head_r)
        wl = wr = 0.0
        if white_std != 0.0:
            blk, row = white_slot(t, white_period)
            if blk != block:
                break
            wl = white_std * white[2 * row]
            wr = white_std * white[2 * row + 1]
        tl, tr = time_torques(t, wl, wr, constant, sine_amp, sine_w)
        if soil_amp != 0.0:
            tl += soil_amp * soil_sum(soil, 0, trl)
            tr += soil_amp * soil_sum(soil, 2 * SOIL_MODES, trr)
        if has_tank:
            f_long, yaw = slosh_loads(liq * density * fraction if slosh else 0.0, omega, two_zeta, zl, zlr, za, zar, offset)
            # virtual work: F·δs + M·δθ → wheel torques F·r/2 ∓ M·r/(2b); they DRIVE, so subtract
            tl = tl - (0.5 * f_long * r - 0.5 * yaw * r / b)
            tr = tr - (0.5 * f_long * r + 0.5 * yaw * r / b)
        tl = shaft_load_n_m(tl, rolling, x2, s0, w2m, coulomb)
        tr = shaft_load_n_m(tr, rolling, x3, s0, w2m, coulomb)
        d0 = f00 * x2 + f01 * x3 + f02 * x4 + f03 * x5 + f04 * ul + f05 * ur + f06 * tl + f07 * tr
        d1 = f10 * x2 + f11 * x3 + f12 * x4 + f13 * x5 + f14 * ul + f15 * ur + f16 * tl + f17 * tr
        n2 = f20 * x2 + f21 * x3 + f22 * x4 + f23 * x5 + f24 * ul + f25 * ur + f26 * tl + f27 * tr
        n3 = f30 * x2 + f31 * x3 + f32 * x4 + f33 * x5 + f34 * ul + f35 * ur + f36 * tl + f37 * tr
        n4 = f40 * x2 + f41 * x3 + f42 * x4 + f43 * x5 + f44 * ul + f45 * ur + f46 * tl + f47 * tr
        x5 = f50 * x2 + f51 * x3 + f52 * x4 + f53 * x5 + f54 * ul + f55 * ur + f56 * tl + f57 * tr
        x0 += d0
        x1 += d1
        x2, x3, x4 = n2, n3, n4
        dl = d0 / n
        dr = d1 / n
        trl += dl * r
        trr += dr * r
        px, py, pth = odometry_increment(px, py, pth, dl, dr, r, b)
        t += dt
        if has_tank:
            v = 0.5 * r * (x2 + x3) / n
            w = 0.5 * r * (x3 - x2) / nb
            a_long = (v - v_prev) / dt
            v_prev = v
            liq, zl, zlr, za, zar = tank_step(
                liq, zl, zlr, za, zar, a_long, v * w, abs(v) > _SPRAYING_SPEED_M_S, slosh, drain, drained, neg_w2, two_zw, dt
            )
        j += 1
    x[0], x[1], x[2], x[3], x[4], x[5] = x0, x1, x2, x3, x4, x5
    aux[_PX], aux[_PY], aux[_PTH], aux[_TRAVEL_L], aux[_TRAVEL_R], aux[_TIME] = px, py, pth, trl, trr, t
    aux[_V_PREV], aux[_LIQUID], aux[_LONG], aux[_LONG_RATE], aux[_LAT], aux[_LAT_RATE] = v_prev, liq, zl, zlr, za, zar
    aux[_UL], aux[_UR] = ul, ur
    return j


_HELPERS = (
    power_stage_v, shaft_load_n_m, soil_sum, time_torques, white_slot, odometry_increment, sinc, slosh_loads, tank_step,
)


def _fingerprint(funcs: tuple[Callable[..., Any], ...]) -> str:
    """Hash of the code (and module constants) of the functions the compiled loop inlines.

    numba's on-disk cache notices edits to the compiled function's own file only; the
    helpers it inlines live in other modules too, so their fingerprint goes into the
    cached function's name.
    """
    h = hashlib.sha256()

    def add_code(code: types.CodeType) -> None:
        h.update(code.co_code)
        h.update(repr(code.co_names).encode())
        for const in code.co_consts:
            if isinstance(const, types.CodeType):
                add_code(const)
            else:
                h.update(repr(const).encode())

    for f in funcs:
        add_code(f.__code__)
        for name in f.__code__.co_names:
            value = f.__globals__.get(name)
            if isinstance(value, (int, float, str)):
                h.update(f"{name}={value!r}".encode())
    return h.hexdigest()[:16]


def _compile_advance() -> Callable[..., int] | None:
    """numba build of :func:`_advance` (same source and bits), or None without numba."""
    try:
        import numba  # type: ignore[import-not-found,import-untyped,unused-ignore]
        from numba.extending import register_jitable  # type: ignore[import-not-found,import-untyped,unused-ignore]
    except ImportError:
        return None
    for helper in _HELPERS:
        register_jitable(helper)  # inlined when called from compiled code, plain Python otherwise
    kernel = types.FunctionType(_advance.__code__, _advance.__globals__, _advance.__name__)
    kernel.__qualname__ = f"_advance_{_fingerprint((_advance, *_HELPERS))}"
    vec = numba.float64[::1]
    # an explicit signature compiles now (or loads the cache), not in the middle of the first period
    signature = numba.int64(vec, vec, vec, vec, vec, numba.int64, numba.int64)
    compiled: Callable[..., int] = numba.njit(signature, cache=True, fastmath=False, error_model="python")(kernel)
    return compiled


@functools.cache
def compiled_advance() -> Callable[..., int] | None:
    """The compiled inner loop (built once per process), or None when numba is not installed."""
    return _compile_advance()


def jit_available() -> bool:
    """Whether numba is installed (builds the compiled loop on first call)."""
    return compiled_advance() is not None
