"""Greenhouse disturbances as physical load torques at the wheel axles (docs/design.md §3.7).

The paper adds "dt = 100·randn" (straight line) and "dt = 1000·sin(2πt)" (circle)
without units or an injection point. spray-hil reads them as load torques at the
wheel axles: one paper unit is ``paper_unit_n_m`` N·m (default 1 mN·m), so the
straight-line noise is 0.1 N·m rms per wheel (≈ 2 N of force at r = 0.05 m, about
15 % of the motor's continuous torque after the 33:1 gearbox) and the circle's
sinusoid 1 N·m peak. Rough soil is a spatially coloured torque that depends on
the distance each wheel has rolled, so the same field is met at the same place
whatever the speed. Sloshing and draining live in :mod:`spray_hil.tank`.

Every signal is a pure function of (seed, time, distance): reproducible whatever
the call pattern, which is what lets a lockstep HIL run reproduce the offline
simulator bit for bit. The time part (white noise, sine, constant) and the
distance part (soil) are separate so that the plant can evaluate the time part
ahead of its inner loop; :func:`soil_sum` is float-only for the same reason.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from spray_hil.config import DisturbanceConfig

WHITE_BLOCK = 1024
SOIL_MODES = 24  # a multiple of 8: soil_sum adds in numpy's pairwise order (8 lanes)


def soil_sum(modes: Sequence[float], first: int, travel_m: float) -> float:
    """Σ cos(k_i·s + φ_i) over SOIL_MODES modes; ``modes`` is flat (k, φ, k, φ, ...) from ``first``.

    Summed in eight interleaved partial sums combined pairwise — numpy's
    pairwise order for such a length — so the value does not depend on how
    the field is evaluated (numpy, plain Python or compiled).
    """
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
    cos = math.cos
    for i in range(first, first + 2 * SOIL_MODES, 16):
        s0 += cos(modes[i] * travel_m + modes[i + 1])
        s1 += cos(modes[i + 2] * travel_m + modes[i + 3])
        s2 += cos(modes[i + 4] * travel_m + modes[i + 5])
        s3 += cos(modes[i + 6] * travel_m + modes[i + 7])
        s4 += cos(modes[i + 8] * travel_m + modes[i + 9])
        s5 += cos(modes[i + 10] * travel_m + modes[i + 11])
        s6 += cos(modes[i + 12] * travel_m + modes[i + 13])
        s7 += cos(modes[i + 14] * travel_m + modes[i + 15])
    return ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7))


def white_slot(t_s: float, period_s: float) -> tuple[int, int]:
    """(block, row) of the seeded white noise held at time t (blocks of WHITE_BLOCK rows)."""
    index = int(math.floor(t_s / period_s))
    return index // WHITE_BLOCK, index % WHITE_BLOCK


def time_torques(
    t_s: float, white_left_n_m: float, white_right_n_m: float, constant_n_m: float, sine_amp_n_m: float, sine_w_rad_s: float
) -> tuple[float, float]:
    """The part of the wheel torques that depends on time only: white noise, sine, constant."""
    common = constant_n_m
    if sine_amp_n_m != 0.0:
        common += sine_amp_n_m * math.sin(sine_w_rad_s * t_s)
    return white_left_n_m + common, white_right_n_m + common


class Disturbances:
    """Seeded load-torque generator for both wheels."""

    def __init__(self, cfg: DisturbanceConfig, seed: int) -> None:
        self._cfg = cfg
        self._seed = seed
        self._block_index = -1
        self._block: list[float] = []
        self.white_std_n_m = cfg.white_noise_paper_units * cfg.paper_unit_n_m
        self.white_period_s = cfg.white_noise_period_s
        self.constant_n_m = cfg.constant_load_n_m
        self.sine_amp_n_m = cfg.sine_paper_units * cfg.paper_unit_n_m
        self.sine_w_rad_s = 2.0 * math.pi * cfg.sine_frequency_hz
        rng = np.random.default_rng([seed, 0x501])
        # spectral synthesis: random spatial frequencies from a Gaussian spectrum of width 1/ℓ
        soil_k = np.abs(rng.normal(0.0, 1.0 / cfg.rough_soil_correlation_m, size=(2, SOIL_MODES)))
        soil_phase = rng.uniform(0.0, 2.0 * math.pi, size=(2, SOIL_MODES))
        # flat (k, φ) pairs: the left wheel's modes, then the right wheel's
        self.soil_modes: tuple[float, ...] = tuple(np.stack([soil_k, soil_phase], axis=-1).ravel().tolist())
        self.soil_amp_n_m = cfg.rough_soil_std_n_m * math.sqrt(2.0 / SOIL_MODES)

    @property
    def config(self) -> DisturbanceConfig:
        return self._cfg

    def white_block(self, block: int) -> list[float]:
        """Unit white noise of one block, flat (left, right, left, ...); the last block is kept."""
        if block != self._block_index:
            self._block = self.draw_white_block(block)
            self._block_index = block
        return self._block

    def draw_white_block(self, block: int) -> list[float]:
        """The numbers of block ``block`` (a pure function of the seed and the index; nothing is kept)."""
        rng = np.random.default_rng([self._seed, 0x3A1, block])
        values: list[float] = rng.standard_normal((WHITE_BLOCK, 2)).ravel().tolist()
        return values

    def _white(self, t_s: float) -> tuple[float, float]:
        if self.white_std_n_m == 0.0:
            return 0.0, 0.0
        block, row = white_slot(t_s, self.white_period_s)
        noise = self.white_block(block)
        return self.white_std_n_m * noise[2 * row], self.white_std_n_m * noise[2 * row + 1]

    def soil_n_m(self, wheel: int, travel_m: float) -> float:
        """Rough-soil torque at ``wheel`` (0 left, 1 right) after rolling ``travel_m``."""
        if self.soil_amp_n_m == 0.0:
            return 0.0
        return self.soil_amp_n_m * soil_sum(self.soil_modes, wheel * 2 * SOIL_MODES, travel_m)

    def wheel_torques_n_m(self, t_s: float, travel_left_m: float, travel_right_m: float) -> tuple[float, float]:
        """Load torques opposing the wheels (positive brakes forward motion), N·m at the axle."""
        tl, tr = time_torques(t_s, *self._white(t_s), self.constant_n_m, self.sine_amp_n_m, self.sine_w_rad_s)
        return tl + self.soil_n_m(0, travel_left_m), tr + self.soil_n_m(1, travel_right_m)
