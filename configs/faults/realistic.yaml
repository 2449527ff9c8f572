# A healthy socketcand link and CAN bus at a realistic level of imperfection:
# ~0.1 % lost frames, tens of microseconds of jitter, very rare duplicates
# (a retransmission after an error only the sender saw) and an occasional
# protocol error frame. Times are seconds since the hub started.
description: realistic socketcand link, ~0.1% drops, small jitter, rare duplicates
seed: 20240601
latency:
  - constant_s: 0.0001            # gateway / TCP hop
    jitter: {kind: exponential, mean_s: 0.00005}
drop:
  - probability: 0.001
duplicate:
  - probability: 0.0001
error_frames:
  - rate_hz: 0.05                 # one protocol error every ~20 s
    error_class: protocol
