"""The benchmarks' flooding client (spray_hil/bench/flood.py) on a real hub, and ``bench hil --flood``."""

from __future__ import annotations

import time

import can
import pytest

from spray_hil.bench.flood import FLOOD_ID, Flooder
from spray_hil.bench.hil import bench_once
from spray_hil.cycle_kernel import compiled_lane_cycle
from spray_hil.runtime import rig


def test_the_flooder_fills_the_emulated_wire_and_stops_cleanly() -> None:
    hub, port = rig.start_hub("--emulate-bitrate")
    with hub, can.Bus(interface="sprayhub", channel=rig.CHANNEL, host=rig.LOOPBACK, port=port) as sniffer:
        flooder = Flooder(port, batch=32).start()
        seen, deadline = 0, time.monotonic() + 10.0
        while seen < 500 and time.monotonic() < deadline:
            seen += sum(w == FLOOD_ID for w, *_ in sniffer.recv_raw(0.5))  # type: ignore[attr-defined]
        flooder.close()
        flooder.close()  # safe twice
        sent = flooder.frames_sent
        time.sleep(0.2)
        assert flooder.frames_sent == sent  # stopped
    assert seen >= 500 and sent >= seen
    assert flooder.error is None and flooder.summary()["id"] == "0x7F0"


def test_a_flooder_refuses_what_cannot_be_sent() -> None:
    for kwargs in ({"can_id": 0x800}, {"batch": 0}, {"pace_s": -1.0}):
        with pytest.raises(ValueError, match="Flooder"):
            Flooder(1, **kwargs)  # type: ignore[arg-type]


def test_bench_hil_with_a_flood_reports_the_flood_beside_the_loop(tmp_path) -> None:
    source = rig.config_with_hil("asr", rig.RELAXED_HIL, out_dir=tmp_path)
    out = bench_once(str(source), 500.0, 2.0, emulate_bitrate=True, flood=True, out_dir=tmp_path)
    flood = out["flood"]
    assert flood["ended_by"] is None and flood["frames_sent"] > 1000  # it flooded throughout
    assert out["cycles"] is not None and out["cycles"] > 0 and out["emulate_bitrate"]
    # the overruns' parts are reported beside them: the coasted late wake-ups are a part of the overruns
    assert "late_skips" not in out and out["stale_commands"] >= 0 and out["late_samples"] >= 0
    # a flood on another id never reaches the controller (the hub filters): its plain cycles stay compiled
    if compiled_lane_cycle() is not None:
        assert 0 < out["compiled_cycles"] <= out["cycles"]
    assert out["safety_stop"] is None, out["safety_stop"]
    assert out["frames_routed"] > flood["frames_sent"] // 2  # the wire carried the flood too
    # the drives' physics beside the loop: a SYNC per cycle at least (the warm-up's too); the plant
    # keeps to the wall clock (free-running between late SYNCs), so about a period per cycle
    drives = out["drives"]
    assert drives["syncs"] >= out["cycles"] and drives["physics_steps"] >= 0.9 * out["cycles"]
    assert drives["late_syncs"] >= 0 and drives["free_run_undone"] >= 0
    # and, from the drives' process, its latest SYNC and what that process did meanwhile
    stall = drives["stall"]
    assert stall["verdict"] in ("none", "busy", "collecting garbage", "not running")
    assert stall["worst_sync_lag_us"] >= 0 and stall["gap_us"] >= 0 and stall["gap_cpu_us"] >= 0
    assert stall["gc"]["collections"] >= 0
