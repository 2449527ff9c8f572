"""Encoder counter wraparound across processes: a narrow counter, started near its wrap, changes nothing.

The drives (lockstep, so the run is reproducible) report counts reduced to a
``counts_width_bits`` register; an ``encoder_glitch`` at t = 0 puts the start
just below the wrap. The controller's driver unwraps; its voltages must match
the offline simulator's (which sees unbounded counts) — bit for bit when the
start offset is 0 — and its odometry must move by no more than the robot can
in one period, through every wrap.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import TransportConfig
from spray_hil.config import load_config_file
from spray_hil.frames import CanFrame
from spray_hil.protocol import Feedback, FrameRejected, decode
from spray_hil.runtime.loop import ControlLoop
from spray_hil.simulator import simulate

from spray_hil.runtime.rig import Child, config_with_hil, start_drives, start_hub

DURATION_S = 1.5


@pytest.mark.parametrize(("width", "below_wrap"), [(16, 0), (16, 40), (12, 40)])
def test_counter_wrap_gives_no_jump_in_the_estimate(width: int, below_wrap: int, tmp_path: Path) -> None:
    hub, port = start_hub()
    children: list[Child] = [hub]
    try:
        cfg_path = config_with_hil("asr", out_dir=tmp_path, hil={"loop": {"time_mode": "lockstep"},
                                                      "protocol": {"counts_width_bits": width}})
        extra: list[str] = []
        if below_wrap:
            script = tmp_path / "offset.yaml"
            jump = (1 << width) - below_wrap
            script.write_text(f"encoder_glitch:\n  - {{node: 1, at_s: 0, jump_counts: {jump}}}\n"
                              f"  - {{node: 2, at_s: 0, jump_counts: {jump}}}\n")
            extra = ["--faults", str(script)]
        children.append(start_drives(port, "lockstep", *extra, config=cfg_path, scenario="straight"))
        cfg = load_config_file(cfg_path)
        hil = cfg.hil
        raw: list[tuple[int, int]] = []

        def tap(direction: str, frame: CanFrame) -> None:
            if direction == "rx":
                try:
                    msg = decode(frame, hil.protocol)
                except FrameRejected:
                    return
                if isinstance(msg, Feedback):
                    raw.append((msg.node_id, msg.counts_raw))

        transport = TransportConfig(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
        with CanDrivePair.open(transport=transport, protocol=hil.protocol, on_frame=tap) as pair:
            res = ControlLoop(cfg, hil, "straight", pair, duration_s=DURATION_S, keep_history=True,
                              install_signal_handlers=False).run()
    finally:
        for child in reversed(children):
            child.kill()
    modulus = 1 << width
    wraps = {n: sum(1 for (a, b) in zip(seq, seq[1:]) if abs(b - a) > modulus // 2)
             for n in (1, 2) for seq in [[c for node, c in raw if node == n]]}
    assert all(w >= 1 for w in wraps.values()), wraps  # the motion did cross the wrap, on both wheels
    u_hil = np.array(res.commands)
    sim = simulate(cfg, "straight", DURATION_S)
    assert u_hil.shape == sim.trace.voltage_v.shape and np.abs(u_hil).max() > 1.0
    if below_wrap == 0:
        assert np.array_equal(u_hil, sim.trace.voltage_v)
    else:  # another absolute start count: the same arithmetic up to rounding
        assert np.allclose(u_hil, sim.trace.voltage_v, rtol=0, atol=1e-6), np.abs(u_hil - sim.trace.voltage_v).max()
    counts = np.array(res.counts)
    assert np.abs(np.diff(counts, axis=0)).max() < modulus // 8  # unwrapped: no register-sized steps
    pose = res.trace.pose
    step_m = np.hypot(np.diff(pose[:, 0]), np.diff(pose[:, 1]))
    top_speed_m_s = 0.6  # ≈ 0.54 m/s at 24 V, 33:1 (docs/design.md §2)
    assert step_m.max() <= top_speed_m_s * cfg.controller.period_ns * 1e-9
    assert np.abs(np.diff(pose[:, 2])).max() < 0.05
    print(f"width {width}, start {below_wrap} below the wrap: wraps {wraps}, "
          f"max |u_hil − u_offline| = {np.abs(u_hil - sim.trace.voltage_v).max():.3g} V")
