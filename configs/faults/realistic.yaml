# A healthy socketcand link and CAN bus at a realistic level of imperfection:
# ~0.1 % lost frames, very rare duplicates (a retransmission after an error only
# the sender saw) and an occasional protocol error frame. Times are seconds since
# the hub started. No extra latency: the TCP hop through the hub already adds
# 0.2-1 ms, and the hub's asyncio timers wait in whole milliseconds, so a
# sub-millisecond delay would be emulated as ~1 ms (harsh.yaml has real delays).
description: realistic socketcand link, ~0.1% drops, rare duplicates, rare error frames
seed: 20240601
drop:
  - probability: 0.001
duplicate:
  - probability: 0.0001
error_frames:
  - rate_hz: 0.05                 # one protocol error every ~20 s
    error_class: protocol
