# The paper's own simulation setup (§4), as far as its figures let us read it.
#
# Reading (see docs/results.md, "Two configurations"):
# - drive constants: the paper's motor (its §4 list), unchanged;
# - gearing: the paper treats wheel and motor as coaxial (§3.1, §3.2), so its
#   simulation has NO 33:1 reduction (gear_ratio 1): with 33:1 the robot tops out at
#   0.54 m/s and cannot reach y = 1 from P(0) = [0, 0, π/3] in 1.5 s;
# - body: eq. 11/17 is the whole plant in the paper — no robot mass, no tank, no
#   rolling resistance — so the body terms are zero;
# - supply and current limit: the paper states none. Every controller of the comparison
#   runs under the SAME limits on both configs (docs/results.md, "Equal actuator limits"),
#   those of the real 70 W drive (configs/asr.yaml): a 24 V supply (the controller may
#   command 0.95 x 24 = 22.8 V) and a 5.5 A current limit. Reading: rated current
#   70 W / 24 V = 2.9 A, peak ~1.9x rated for acceleration = 5.5 A (0.14 N·m at the
#   shaft). An earlier 32 V / 200 A reading let the baselines draw ~50 A, which no
#   70 W drive delivers;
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
  supply_voltage_v: 24.0
  current_limit_a: 5.5
controller:
  kind: ssmc
  rate_hz: 1000
  # every law, SSMC included, tuned by tools/tune_baselines.py on scenarios outside the
  # comparison, under the limits above (docs/tuning.md). SSMC: c2 ended on the search bound
  # (100x the paper's 25): wn = 50 rad/s, zeta = 0.77
  ssmc: {c1: 76.75, c2: 2500.0, gamma: 0.95, reaching_rate_per_s: 178.5}
  # the paper's surface (c1 = 6.5, c2 = 25: wn = 5 rad/s) at kappa = 1000 1/s (the bare motor is so
  # light that a 0.1 V residual moves it centimetres at 1 Hz; fast reaching keeps s near zero):
  # the ssmc-paper variant of the comparison
  ssmc_paper: {c1: 6.5, c2: 25.0, gamma: 0.95, reaching_rate_per_s: 1000.0}
  guidance: {lookahead_m: 0.15}
  pid: {kp_v_per_rad: 102.9, ki_v_per_rad_s: 605.5, kd_v_s_per_rad: 0.4579, derivative_filter_hz: 100.0}
  fuzzy: {error_scale_rad: 6.111, rate_scale_rad_s: 74.45, integral_gain_v_per_rad_s: 64.17, output_scale_v: 22.8, feedforward: false}
  smc: {c1: 26.23, c2: 227.6, beta_v: 0.06984}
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
