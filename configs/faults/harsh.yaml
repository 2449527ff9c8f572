# A bad day on the robot: a loose connector, EMI from the pump motor and an
# overloaded gateway. Every bus-level fault kind is exercised, plus the
# drive-level events the virtual drives act on (nodes 1 = left, 2 = right).
# Times are seconds since the hub (drives: since the simulator) started.
description: harsh bus, 2% drops, jitter spikes on feedback, reordering, a bus-off episode
seed: 7
latency:
  - constant_s: 0.0005
    jitter: {kind: normal, std_s: 0.0005}        # clipped at zero total latency
  - ids: {min: 0x180, max: 0x1FF}                # feedback frames: gateway congestion
    start_s: 5.0
    jitter: {kind: exponential, mean_s: 0.002}
drop:
  - probability: 0.02
  - probability: 0.10                            # connector wiggle on the feedback ids
    ids: {min: 0x180, max: 0x1FF}
    start_s: 20.0
    stop_s: 25.0
duplicate:
  - probability: 0.005
reorder:
  - probability: 0.005
    window: 3
    max_hold_s: 0.01
error_frames:
  - rate_hz: 2.0
    error_class: protocol
  - rate_hz: 0.2
    error_class: ack
bus_off:
  - start_s: 30.0
    duration_s: 0.25
    error_interval_s: 0.05
drive_silent:
  - {node: 1, start_s: 40.0, duration_s: 0.3}
encoder_glitch:
  - {node: 2, at_s: 45.0, jump_counts: 500}
