# The AS-R robot with CiA 402 servo drives (e.g. maxon EPOS-class) instead of the project's own
# protocol: the same robot, motors and controller; the drives close the current loop and are
# commanded in cyclic synchronous torque (CST) through the canopen library (docs/cia402.md).
# `spray-hil drive-sim --config asr-cia402` serves the virtual CiA 402 twin of these drives.
# The real AS-R spraying robot: the paper's motor constants behind 33:1 gearboxes,
# a 24 V battery, a 5.5 A current limit, a 2048 count/rev motor-shaft encoder,
# a 40 kg robot carrying a 20 L pesticide tank. Default config of spray-hil.
#
# Values the paper does not give (docs/design.md §2), and why:
# - supply 24 V: the usual battery bus of 70 W servo drives; top speed then
#   24 V × 14.89 rad/s/V / 33 × 0.05 m ≈ 0.54 m/s.
# - current limit 5.5 A: 70 W / 24 V ≈ 2.9 A rated (continuous), ~1.9× rated as the peak
#   for acceleration (the drive's inner current loop; it caps motor torque at 0.14 N·m,
#   4.6 N·m at the wheel). configs/paper.yaml uses the same 24 V / 5.5 A, so every
#   controller on both configs runs under equal limits (docs/results.md).
# - encoder 2048 counts/rev after quadrature on the motor shaft (512-line encoder):
#   67 584 counts per wheel turn, 4.6 µm of travel per count.
# - body 40 kg, yaw inertia 2 kg·m², rolling resistance 0.04 on greenhouse soil.
# - tank 20 L of water-like liquid, 1.5 L/min while spraying, 30 % sloshing at 1.2 Hz.
robot:
  name: asr-01
  wheel_radius_m: 0.05
  half_track_m: 0.2
  body_mass_kg: 40.0
  body_yaw_inertia_kg_m2: 2.0
  wheel_inertia_kg_m2: 2.0e-4
  rolling_resistance_coeff: 0.04
  rolling_speed_smoothing_rad_s: 0.5
  tank:
    capacity_l: 20.0
    initial_l: 20.0
    liquid_density_kg_per_l: 1.0
    drain_l_per_min: 1.5
    slosh_mass_fraction: 0.3
    slosh_frequency_hz: 1.2
    slosh_damping_ratio: 0.08
    tank_offset_m: -0.15
motor:
  resistance_ohm: 0.628
  inductance_h: 1.0e-4
  torque_constant_n_m_per_a: 0.0255
  back_emf_v_s_per_rad: 0.067
  rotor_inertia_kg_m2: 6.2e-5
  viscous_damping_n_m_s_per_rad: 6.59e-6
  coulomb_friction_n_m: 0.002
drive:
  gear_ratio: 33.0
  gear_efficiency: 0.9
  encoder_counts_per_rev: 2048
  counter_bits: 32
  supply_voltage_v: 24.0
  current_limit_a: 5.5
  # the drives close the current loop: the controller commands current targets (A), sent as
  # target torque 0x6071 in per mille of the rated torque (docs/cia402.md)
  command: current
controller:
  kind: ssmc
  # 500 Hz: one cycle (2 commands, SYNC, 2 feedbacks) is 535 bits worst case, so
  # 500 Hz loads a 500 kbit/s bus to 54 % and a 1 Mbit/s bus to 27 %; 1 kHz fits
  # only at 1 Mbit/s (54 %), see docs/protocol.md
  rate_hz: 500
  # every law, SSMC included, tuned by tools/tune_baselines.py for this plant on scenarios outside
  # the comparison (docs/tuning.md, "CiA 402 drives"). SSMC: close to the paper's surface
  # (wn = 4.3 rad/s, zeta = 0.91) at about its reaching rate
  ssmc: {c1: 7.718, c2: 18.18, gamma: 0.95, reaching_rate_per_s: 66.19}
  # the paper's surface (c1 = 6.5, c2 = 25: wn = 5 rad/s) at kappa = 60 1/s: the ssmc-paper variant
  ssmc_paper: {c1: 6.5, c2: 25.0, gamma: 0.95, reaching_rate_per_s: 60.0}
  guidance: {lookahead_m: 0.25}
  # The drive is commanded in amps (drive.command: current): every law's output and its gains are
  # in A where the field names say V (kp_v_per_rad is A/rad here, beta_v A, output_scale_v A;
  # docs/cia402.md). SSMC's c1, c2, κ are unit-free through the model. Fuzzy: the voltage drive's
  # scales read in A; the tuner's search from its start point ended worse (cost 0.034 against 0.023)
  pid: {kp_v_per_rad: 11.69, ki_v_per_rad_s: 15.72, kd_v_s_per_rad: 0.6014, derivative_filter_hz: 100.0}
  fuzzy: {error_scale_rad: 4.33, rate_scale_rad_s: 221.2, integral_gain_v_per_rad_s: 43.3, output_scale_v: 22.8, feedforward: false}
  smc: {c1: 8.403, c2: 19.51, beta_v: 0.1227}
scenario:
  duration_s: 12.0
  straight_speed_m_s: 0.3
  circle_radius_m: 1.0
  circle_speed_m_s: 0.3
  curve_time_scale: 0.06
  rows_count: 3
  rows_length_m: 3.0
  rows_spacing_m: 0.8
  rows_speed_m_s: 0.3
  settle_tolerance_m: 0.03
  # The paper's disturbances read as wheel-axle load torques (1 paper unit = 1 mN·m at
  # the wheel: "100·randn" → 0.1 N·m rms, "1000·sin(2πt)" → 1 N·m peak = 20 N of push,
  # a quarter of the rolling resistance), on top of what the greenhouse adds.
  disturbance:
    straight: {white_noise_paper_units: 100.0, paper_unit_n_m: 0.001, rough_soil_std_n_m: 0.1, motor_mismatch: 0.05}
    circle: {sine_paper_units: 1000.0, sine_frequency_hz: 1.0, paper_unit_n_m: 0.001, rough_soil_std_n_m: 0.1, motor_mismatch: 0.05}
    curve: {sine_paper_units: 1000.0, sine_frequency_hz: 1.0, paper_unit_n_m: 0.001, rough_soil_std_n_m: 0.1, motor_mismatch: 0.05}
    rows: {white_noise_paper_units: 100.0, paper_unit_n_m: 0.001, rough_soil_std_n_m: 0.1, motor_mismatch: 0.05}
physics:
  substeps: 2  # 1 ms physics steps at 500 Hz; 4 or 8 change no metric by more than 0.5 %
seed: 1
hil:
  transport:
    bitrate_bps: 1000000
  loop:
    driver: cia402
  cia402:
    node_ids: [1, 2]           # left, right
    master_node_id: 127        # this controller's heartbeat id, watched by the drives (0x1016)
    mode: cst                  # 0x6060 = 10, target torque 0x6071 in per mille of 0x6076
    rated_current_a: 2.9       # 70 W / 24 V; 0x6075. Rated torque 0x6076 is read back from the drive
    # max torque 0x6072 defaults to drive.current_limit_a / rated_current_a (5.5 A: 1897 per mille)
    current_loop_bandwidth_hz: 1000.0   # the virtual drive's current loop (EPOS-class: ~1-2.5 kHz)
    heartbeat_period_ms: 100   # drives' 0x1017
    master_heartbeat_ms: 50
    consumer_timeout_ms: 300   # drives' 0x1016: the controller silent this long → 0x6007 reaction
    abort_connection_option: 3 # 0x6007: quick stop
