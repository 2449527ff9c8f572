"""What one Monte-Carlo sample varies, and from which ranges (docs/montecarlo.md).

Every range is relative to the configuration's own value, uniform:

- each wheel's motor, independently: Ra, La, Kt, Ke and the viscous damping B, each
  × U[1 − r, 1 + r] with r = ``motor_rel`` (±20 %); the rotor inertia × U[1 − r, 1 + r]
  once for both rotors (the plant's inertia matrix carries one rotor inertia);
- body mass × U[1 − m, 1 + m], m = ``body_mass_rel`` (±20 %);
- tank fill: U[``tank_fill_min``, ``tank_fill_max``] of the capacity (empty to full);
- soil roughness: the scenario's ``rough_soil_std_n_m`` × U[``soil_min``, ``soil_max``] (0 to 2×);
- the disturbance seed (white noise and the soil field): a fresh 32-bit seed per sample.

The controller keeps the nominal model: it is the robot that varies, not what the
controller believes. A configuration without a body, tank or soil (``paper``) varies
only what it has. The draws of sample i come from numpy's PCG64 seeded with
(study seed, i), so sample i is the same whichever worker draws it and whatever N is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field, model_validator

from spray_hil.config import Config, DisturbanceConfig, MotorConfig, ScenarioName
from spray_hil.config_base import Frozen

# the motor constants drawn per wheel, in the order of Sample.motor_factors
MOTOR_FIELDS = ("resistance_ohm", "inductance_h", "torque_constant_n_m_per_a", "back_emf_v_s_per_rad",
                "viscous_damping_n_m_s_per_rad")
_STREAM = 0x4D43  # "MC": keeps these draws apart from any other use of the same seed


class StudyRanges(Frozen):
    """The sampling ranges (module docstring); defaults are the study's documented ranges."""

    motor_rel: float = Field(0.2, ge=0, lt=1, description="± share of each wheel's Ra, La, Kt, Ke, B")
    rotor_inertia_rel: float = Field(0.2, ge=0, lt=1, description="± share of the rotor inertia (both rotors)")
    body_mass_rel: float = Field(0.2, ge=0, lt=1, description="± share of the body mass")
    tank_fill_min: float = Field(0.0, ge=0, le=1, description="least tank fill, share of capacity")
    tank_fill_max: float = Field(1.0, ge=0, le=1, description="largest tank fill, share of capacity")
    soil_min: float = Field(0.0, ge=0, le=10, description="least soil roughness, × the scenario's")
    soil_max: float = Field(2.0, ge=0, le=10, description="largest soil roughness, × the scenario's")

    @model_validator(mode="after")
    def _ordered(self) -> "StudyRanges":
        if self.tank_fill_min > self.tank_fill_max:
            raise ValueError(f"tank_fill_min={self.tank_fill_min} exceeds tank_fill_max={self.tank_fill_max}")
        if self.soil_min > self.soil_max:
            raise ValueError(f"soil_min={self.soil_min} exceeds soil_max={self.soil_max}")
        return self


@dataclass(frozen=True, slots=True)
class Sample:
    """One drawn robot: factors on the configuration's values, and the disturbance seed."""

    index: int
    motor_factors: tuple[tuple[float, ...], tuple[float, ...]]  # (left, right), MOTOR_FIELDS order
    rotor_inertia_factor: float
    body_mass_factor: float
    tank_fill: float  # share of capacity
    soil_factor: float
    disturbance_seed: int


def draw_sample(seed: int, index: int, ranges: StudyRanges) -> Sample:
    """Sample ``index`` of the study with ``seed`` (depends on nothing else)."""
    rng = np.random.default_rng([seed, _STREAM, index])
    m = ranges.motor_rel
    motors = rng.uniform(1.0 - m, 1.0 + m, size=(2, len(MOTOR_FIELDS)))
    j = rng.uniform(1.0 - ranges.rotor_inertia_rel, 1.0 + ranges.rotor_inertia_rel)
    mass = rng.uniform(1.0 - ranges.body_mass_rel, 1.0 + ranges.body_mass_rel)
    fill = rng.uniform(ranges.tank_fill_min, ranges.tank_fill_max)
    soil = rng.uniform(ranges.soil_min, ranges.soil_max)
    dseed = int(rng.integers(0, 2**32))
    return Sample(
        index, (tuple(motors[0].tolist()), tuple(motors[1].tolist())), float(j), float(mass), float(fill), float(soil), dseed
    )


def sample_motor(motor: MotorConfig, factors: tuple[float, ...], inertia_factor: float) -> MotorConfig:
    update = {name: getattr(motor, name) * f for name, f in zip(MOTOR_FIELDS, factors)}
    update["rotor_inertia_kg_m2"] = motor.rotor_inertia_kg_m2 * inertia_factor
    return motor.model_copy(update=update)


def sampled_plant(
    cfg: Config, scenario: ScenarioName, sample: Sample
) -> tuple[Config, DisturbanceConfig, tuple[MotorConfig, MotorConfig]]:
    """(plant config, disturbance, (left, right) motors) of a sample; the controller keeps ``cfg``."""
    robot = cfg.robot
    tank = robot.tank
    robot = robot.model_copy(update={
        "body_mass_kg": robot.body_mass_kg * sample.body_mass_factor,
        "tank": tank.model_copy(update={"initial_l": tank.capacity_l * sample.tank_fill}) if tank is not None else None,
    })
    motor = cfg.motor.model_copy(update={"rotor_inertia_kg_m2": cfg.motor.rotor_inertia_kg_m2 * sample.rotor_inertia_factor})
    plant_cfg = cfg.model_copy(update={"robot": robot, "motor": motor})
    nominal = cfg.disturbance_for(scenario)
    dist = nominal.model_copy(update={"rough_soil_std_n_m": nominal.rough_soil_std_n_m * sample.soil_factor, "motor_mismatch": 0.0})
    left, right = (sample_motor(cfg.motor, f, sample.rotor_inertia_factor) for f in sample.motor_factors)
    return plant_cfg, dist, (left, right)
