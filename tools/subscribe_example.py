"""Minimal spray-hil telemetry subscriber: copy this into your own code.

Needs only `pip install eclipse-zenoh`. Prints robot, time, pose and position
error of every LoopState the controller publishes (see the key table in the
README); stop with Ctrl-C.  Usage: python subscribe_example.py [tcp/127.0.0.1:7447]
"""

import json
import sys
import time

import zenoh

endpoint = sys.argv[1] if len(sys.argv) > 1 else "tcp/127.0.0.1:7447"

config = zenoh.Config()
config.insert_json5("mode", '"peer"')
config.insert_json5("scouting/multicast/enabled", "false")  # loopback only, no multicast
config.insert_json5("listen/endpoints", "[]")  # do not listen on any interface
config.insert_json5("connect/endpoints", json.dumps([endpoint]))


def on_state(sample: zenoh.Sample) -> None:
    s = json.loads(sample.payload.to_bytes())  # schema "spray_hil.LoopState", version 1
    n = {k: float("nan") if v is None else v for k, v in s.items()}  # null = not finite
    print(f"{s['robot']} t={s['t_ns'] / 1e9:9.3f} s  x={n['x_m']:+.3f} m  y={n['y_m']:+.3f} m  "
          f"theta={n['theta_rad']:+.3f} rad  error={n['position_error_m']:.4f} m"
          + (f"  FAULT {s['fault']}" if s["fault"] else ""), flush=True)


try:
    with zenoh.open(config) as session:
        session.declare_subscriber("spray_hil/*/state", on_state)
        for reply in session.get("spray_hil/*/status", timeout=2.0):  # who is there?
            if reply.ok is not None:
                print("status:", reply.ok.payload.to_string())
        while True:
            time.sleep(1.0)
except KeyboardInterrupt:  # Ctrl-C at any point ends cleanly
    pass
