"""The compiled plain cycle (drivers/cycle_lane.py) in a real-time run: the driver's books and frames as its Python path keeps them.

A real-time ControlLoop in this process against the hub with the virtual drives on its bus (one
child process, the ``sprayhub`` link): the lane takes the plain cycles and gives the others back
(every heartbeat comes with a cycle's answers), so the run interleaves both paths. What the drives
and the bus see must be one coherent stream: every command's alive counter one on from the last,
whatever path sent it, the SYNC counter likewise, no command rejected by a drive, the frames tapped
for the flight log in the order they were sent and read.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can
import pytest

from spray_hil.config import load_config_file
from spray_hil.controller import TrackingController
from spray_hil.controller_kernel import compiled_controller_cycle
from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.cycle_lane import CycleLane
from spray_hil.drivers.transport import TransportConfig
from spray_hil.frames import CanFrame
from spray_hil.protocol import Sync, VoltageCommand, decode
from spray_hil.runtime.loop import ControlLoop
from spray_hil.runtime.rig import config_with_hil, last_json, start_attached
from spray_hil.trajectories import make_trajectory

needs_numba = pytest.mark.skipif(compiled_controller_cycle() is None, reason="numba is not installed: the compiled cycle is optional")
RELAXED = {"loop": {"time_mode": "realtime", "max_stall_s": 0.5, "max_missed_feedback": 200},
           "drive_logic": {"watchdog_timeout_ns": 300_000_000}, "realtime": {"enabled": False}}


def _run(tmp_path: Path, compiled: bool, duration_s: float = 1.5) -> tuple[dict[str, Any], list[Any], dict[str, Any], Any]:
    cfg_path = config_with_hil("asr", {**RELAXED, "loop": {**RELAXED["loop"], "compiled_cycle": compiled}}, tmp_path)
    cfg = load_config_file(cfg_path)
    hil = cfg.hil
    tapped: list[Any] = []
    both, port = start_attached("realtime", config=cfg_path, scenario="circle")
    try:
        transport = TransportConfig(interface="sprayhub", host="127.0.0.1", port=port, channel="can0")
        with CanDrivePair.open(transport=transport, protocol=hil.protocol, on_frames=lambda d, ts, f: tapped.append((d, ts, f)),
                               heartbeat_period_ns=hil.drive_logic.heartbeat_period_ns) as pair:
            loop = ControlLoop(cfg, hil, "circle", pair, duration_s=duration_s, install_signal_handlers=False)
            result = loop.run()
    finally:
        done = both.stop()
    return result.timing, tapped, last_json(done.stdout), hil.protocol


def _commands_and_syncs(tapped: list[Any], proto: Any) -> tuple[dict[int, list[int]], list[int]]:
    alive: dict[int, list[int]] = {}
    syncs: list[int] = []
    for direction, _ts, frames in tapped:
        if direction != "tx":
            continue
        for ident, dlc, _stamp, data in frames:
            msg = decode(CanFrame(ident, bytes(data[:dlc])), proto)
            if isinstance(msg, VoltageCommand):
                alive.setdefault(msg.node_id, []).append(msg.alive)
            elif isinstance(msg, Sync):
                syncs.append(msg.counter)
    return alive, syncs


@needs_numba
def test_a_real_time_run_interleaves_compiled_and_python_cycles_as_one_stream(tmp_path: Path) -> None:
    timing, tapped, drives, proto = _run(tmp_path, compiled=True)
    cycles, compiled = timing["cycles"], timing["compiled_cycles"]
    # most cycles are plain; the heartbeats' (10 a second per drive) and start-up's are not
    assert compiled >= 0.8 * cycles and compiled < cycles
    alive, syncs = _commands_and_syncs(tapped, proto)
    for node, counters in alive.items():
        steps = {(b - a) % 4096 for a, b in zip(counters, counters[1:])}
        assert steps == {1}, f"node {node}: alive counter steps {sorted(steps)}"
    # SYNC k+1 after SYNC k (the warm-up repeats the first), but for periods coasted after a stall;
    # the last one is the safe stop's (the cycle after the run's end)
    run_syncs = syncs[:-1]
    skipped = sum((b - a) % 256 - 1 for a, b in zip(run_syncs, run_syncs[1:]) if b != a)
    assert skipped == timing["overruns"]
    # the drives accepted every command of the run, from either path
    for node in drives["nodes"]:
        assert node["rejected"] == {}, node
        assert node["accepted_commands"] >= cycles - 5
    assert drives["syncs"] == timing["cycles"] + timing["startup_syncs"]
    # each compiled cycle tapped its answers and its frames out, in the order of the bus
    rx = [f for d, _, f in tapped if d == "rx"]
    assert sum(len(f) == 2 for f in rx) >= compiled


@needs_numba
def test_switched_off_every_cycle_runs_in_python(tmp_path: Path) -> None:
    timing, tapped, _drives, proto = _run(tmp_path, compiled=False, duration_s=0.5)
    assert timing["compiled_cycles"] == 0 and timing["cycles"] + timing["overruns"] == 250  # coasted periods are not lost
    alive, _ = _commands_and_syncs(tapped, proto)
    assert all({(b - a) % 4096 for a, b in zip(c, c[1:])} == {1} for c in alive.values())


def test_the_lane_applies_only_to_a_record_link_and_a_compiled_controller(tmp_path: Path) -> None:
    cfg = load_config_file(config_with_hil("asr", RELAXED, tmp_path))
    traj = make_trajectory("straight", cfg.scenario)
    with CanDrivePair(can.Bus(interface="virtual", channel="lane-none"), cfg.hil.protocol) as pair:
        # python-can's virtual bus has no records; a Python controller has no compiled cycle
        assert CycleLane.for_pair(pair, TrackingController(cfg, traj, traj.initial_pose)) is None
        if compiled_controller_cycle() is not None:
            from spray_hil.controller_kernel import CompiledController

            assert CycleLane.for_pair(pair, CompiledController(cfg, traj, traj.initial_pose)) is None
