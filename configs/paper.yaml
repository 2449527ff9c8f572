# The paper's own simulation setup (§4), as far as its figures let us read it.
#
# Reading (see docs/results.md, "Two configurations"):
# - drive constants: the paper's motor (its §4 list), unchanged;
# - gearing: the paper treats wheel and motor as coaxial (§3.1, §3.2), so its
#   simulation has NO 33:1 reduction (gear_ratio 1): with 33:1 the robot tops out at
#   0.54 m/s and cannot reach y = 1 from P(0) = [0, 0, π/3] in 1.5 s;
# - body: eq. 11/17 is the whole plant in the paper — no robot mass, no tank, no
#   rolling resistance — so the body terms are zero;
# - voltage range: the paper states none; its figures need a few volts at most with
#   the coaxial reading, we allow a 32 V supply (the protocol carries ±32.767 V) and a current limit that never binds;
# - encoder: not stated; a fine 16-bit encoder (65536 counts/rev) so quantization
#   plays no part, as in a continuous-time MATLAB run.
robot:
  name: paper-asr
  wheel_radius_m: 0.05
  half_track_m: 0.2
  body_mass_kg: 0.0
  body_yaw_inertia_kg_m2: 0.0
  wheel_inertia_kg_m2: 0.0
  rolling_resistance_coeff: 0.0
  tank: null
motor:
  resistance_ohm: 0.628
  inductance_h: 1.0e-4
  torque_constant_n_m_per_a: 0.0255
  back_emf_v_s_per_rad: 0.067
  rotor_inertia_kg_m2: 6.2e-5
  viscous_damping_n_m_s_per_rad: 6.59e-6
  coulomb_friction_n_m: 0.0
drive:
  gear_ratio: 1.0
  encoder_counts_per_rev: 65536
  supply_voltage_v: 32.0
  current_limit_a: 200.0
controller:
  kind: ssmc
  rate_hz: 1000
  # kappa = 1000 1/s: the bare motor is so light that a 0.1 V residual moves it
  # centimetres at 1 Hz; fast reaching keeps s near zero (see docs/results.md)
  ssmc: {c1: 6.5, c2: 25.0, gamma: 0.95, reaching_rate_per_s: 1000.0}
  guidance: {lookahead_m: 0.15}
  # baselines tuned by tools/tune_baselines.py on scenarios outside the comparison (docs/tuning.md)
  pid: {kp_v_per_rad: 31.6, ki_v_per_rad_s: 1955.0, kd_v_s_per_rad: 0.2584, derivative_filter_hz: 100.0}
  fuzzy: {error_scale_rad: 8.245, rate_scale_rad_s: 41.96, integral_gain_v_per_rad_s: 61.8, output_scale_v: 30.4, feedforward: false}
  smc: {c1: 6.5, c2: 25.0, beta_v: 0.06868}
scenario:
  duration_s: 10.0
  straight_speed_m_s: 0.3
  circle_radius_m: 1.0
  circle_speed_m_s: 0.3
  curve_time_scale: 0.06
  settle_tolerance_m: 0.05
  disturbance:
    # "dt = 100·randn(1,1)": white load torque, 1 paper unit = 0.1 mN·m at the bare motor shaft
    straight: {white_noise_paper_units: 100.0, paper_unit_n_m: 0.0001, slosh: false, drain: false}
    # "dt = 1000·sin(2πt)"
    circle: {sine_paper_units: 1000.0, sine_frequency_hz: 1.0, paper_unit_n_m: 0.0001, slosh: false, drain: false}
    curve: {sine_paper_units: 1000.0, sine_frequency_hz: 1.0, paper_unit_n_m: 0.0001, slosh: false, drain: false}
    rows: {white_noise_paper_units: 100.0, paper_unit_n_m: 0.0001, slosh: false, drain: false}
seed: 1
