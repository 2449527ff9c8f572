"""Greenhouse disturbances as physical load torques at the wheel axles (design notes §3.7).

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
simulator bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

from spray_hil.config import DisturbanceConfig

_BLOCK = 1024
_SOIL_MODES = 24


class Disturbances:
    """Seeded load-torque generator for both wheels."""

    def __init__(self, cfg: DisturbanceConfig, seed: int) -> None:
        self._cfg = cfg
        self._seed = seed
        self._block_index = -1
        self._block = np.zeros((_BLOCK, 2))
        self._white_std = cfg.white_noise_paper_units * cfg.paper_unit_n_m
        self._sine_amp = cfg.sine_paper_units * cfg.paper_unit_n_m
        rng = np.random.default_rng([seed, 0x501])
        # spectral synthesis: random spatial frequencies from a Gaussian spectrum of width 1/ℓ
        self._soil_k = np.abs(rng.normal(0.0, 1.0 / cfg.rough_soil_correlation_m, size=(2, _SOIL_MODES)))
        self._soil_phase = rng.uniform(0.0, 2.0 * math.pi, size=(2, _SOIL_MODES))
        self._soil_amp = cfg.rough_soil_std_n_m * math.sqrt(2.0 / _SOIL_MODES)

    @property
    def config(self) -> DisturbanceConfig:
        return self._cfg

    def _white(self, t_s: float) -> tuple[float, float]:
        if self._white_std == 0.0:
            return 0.0, 0.0
        index = int(math.floor(t_s / self._cfg.white_noise_period_s))
        block, offset = divmod(index, _BLOCK)
        if block != self._block_index:
            self._block = np.random.default_rng([self._seed, 0x3A1, block]).standard_normal((_BLOCK, 2))
            self._block_index = block
        row = self._block[offset]
        return self._white_std * float(row[0]), self._white_std * float(row[1])

    def _soil(self, wheel: int, travel_m: float) -> float:
        if self._soil_amp == 0.0:
            return 0.0
        return self._soil_amp * float(np.cos(self._soil_k[wheel] * travel_m + self._soil_phase[wheel]).sum())

    def wheel_torques_n_m(self, t_s: float, travel_left_m: float, travel_right_m: float) -> tuple[float, float]:
        """Load torques opposing the wheels (positive brakes forward motion), N·m at the axle."""
        wl, wr = self._white(t_s)
        common = self._cfg.constant_load_n_m
        if self._sine_amp:
            common += self._sine_amp * math.sin(2.0 * math.pi * self._cfg.sine_frequency_hz * t_s)
        return (
            wl + common + self._soil(0, travel_left_m),
            wr + common + self._soil(1, travel_right_m),
        )
