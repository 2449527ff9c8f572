"""Flight record and telemetry: ``spray-hil replay`` of a demo's log prints exactly the metrics the demo printed."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

from spray_hil.runtime.rig import free_port, last_json

from e2e_rig import CLI, ROOT

DURATION_S = 2.0


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) and math.isnan(b):
            return True
        # the loop streams its sums (RMS, total variation) cycle by cycle, the replay sums the
        # recorded arrays: the same terms in another order (spray_hil/streaming.py: < 1e-9 relative)
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0)
    return a == b


def test_replay_of_a_demo_log_gives_the_metrics_the_demo_printed(tmp_path: Path) -> None:
    out_dir = tmp_path / "demo"
    demo = subprocess.run([*CLI, "demo", "--time-mode", "lockstep", "--duration", str(DURATION_S), "--json",
                           "--out", str(out_dir), "--telemetry-port", str(free_port())],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert demo.returncode == 0, demo.stderr[-2000:]
    printed = last_json(demo.stdout)
    assert printed["fault"] == "" and printed["processes"]["controller_exit"] == 0
    log_path = out_dir / "demo.mcap"
    assert printed["log"] == str(log_path)
    replay = subprocess.run([*CLI, "replay", str(log_path), "--json"], capture_output=True, text=True,
                            timeout=120, cwd=ROOT)
    assert replay.returncode == 0, replay.stderr[-2000:]
    replayed = json.loads(replay.stdout.strip().splitlines()[-1])

    # the demo's summary holds the loop's metrics next to timing, bus and process information;
    # the replay's holds the recomputed metrics next to log counts
    keys = {k for k, v in replayed.items() if k not in ("states", "frames", "faults", "truncated")
            and not isinstance(v, (dict, list))}
    assert {"rms_position_error_m", "final_position_error_m", "max_position_error_m",
            "peak_voltage_v"} <= keys
    different = {k: (printed.get(k), replayed[k]) for k in keys if not _same(printed.get(k), replayed[k])}
    assert not different, different
    assert replayed["states"] == printed["timing"]["cycles"] == round(DURATION_S * 500)
    assert replayed["truncated"] is False and replayed["faults"] == []
    assert replayed["frames"] > 3 * replayed["states"]  # a real bus run: commands, SYNCs, feedback
