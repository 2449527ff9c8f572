"""What a real-time controller cycle costs with all its work between the system calls in one compiled call.

A measurement for a design, not a second controller: ``spray-hil bench hil`` measures the shipped
loop. Against the real rig (attached hub + virtual drives, real time) the real driver
(:class:`~spray_hil.drivers.can_drive.CanDrivePair` on the ``sprayhub`` link) starts the drives —
faults cleared, SYNC exchanges, the controller reset on their counts, enabled — and then, for
``--duration`` seconds at ``--rate``, each period is:

    sleep to the deadline (the loop's sleep_until)
    recv_into: the link's records received while it slept (one system call)
    one numba call: both feedbacks decoded and checked (id, DLC, CRC, echo), counts unwrapped,
        the real compiled controller cycle (controller_kernel.controller_cycle, the same bits as
        the shipped loop's), both commands (alive counter, session, CRC) and SYNC encoded into
        the transmit records, the cycle's numbers into a ring of rows
    send: commands and SYNC in one write (one system call)
    every 20 cycles: the ring's rows since the last time in one pipe write to a reader process
        (as the flight recorder's batch is)

The process's CPU (``os.times``, every thread) is taken over the steady part of the run, beside
the same run's floor (``spray_hil.bench.floor``: the bare loop, and the bare loop with a unix
round trip to an echo process, both at the rate). Left out against the shipped loop: the safety
checks (drive states, stall, estimate), the streaming books, telemetry, and the Python fallback a
frame other than the two feedbacks would take (here skipped and counted): a lower bound, which is
what a design needs. Prints one JSON object.

    python tools/bench_fused_cycle.py [--rate 1000] [--duration 20] [--config asr] [--scenario straight]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from typing import Any

import numpy as np

from spray_hil.raw_codec_kernel import HUB_RECORD

REC = HUB_RECORD[0]  # the hub's binary link record (virtual_bus/fastlink.py)
ROW = 48  # numbers per ring row: the controller's flat output (42) and the feedback's
RING = 4096
BATCH = 20


def _kernel() -> Any:
    """The fused cycle, compiled: decode, controller_cycle, encode, ring row. Returns the bytes to send,
    or −(missing feedbacks' mask) when a feedback is missing (only the SYNC encoded: it is sent alone)."""
    import numba

    from spray_hil.controller_kernel import OUT_HELD, OUT_LATCHED, OUT_OFF, controller_cycle, register_helpers
    from spray_hil.protocol import ALIVE_MODULUS, SYNC_MODULUS
    from spray_hil.raw_codec_kernel import (
        FB_COUNTS,
        FB_CURRENT_RAW,
        FB_ECHO,
        FB_FRESH,
        FB_STATE,
        HUB_RECORD,
        N_FB_FIELDS,
        feedback_of_record,
        put_command,
        put_sync,
        register_kernels,
        voltage_raw,
    )

    register_helpers()
    register_kernels()
    cycle = controller_cycle
    size, data_at, stamp_at = HUB_RECORD
    enabled = 1  # DriveState.ENABLED

    def fused(rx: Any, n: int, echo: int, st: Any, table: Any, cs: Any, cp: Any, seg: Any, tab: Any, out: Any,
              tx: Any, ring: Any, row: int, t_ns: float, stamp_wall: int, late: float, next_late: float) -> int:
        # st: 0,1 feedback ids; 2,3 their CRC after id; 4,5 command ids; 6,7 their CRC; 8 sync id;
        # 9 sync CRC; 10,11 alive; 12,13 session; 14,15 last raw counts; 16,17 unwrapped counts;
        # 18 counts width; 19 voltage raw limit; 20 frames skipped (the real loop's Python path)
        got = 0
        d = np.zeros(2, np.int64)
        cur = np.zeros(2, np.float64)
        f = np.zeros(N_FB_FIELDS, np.int64)
        for i in range(n // size):
            node = feedback_of_record(rx, i * size, data_at, st[0], st[1], st[2], st[3], table, st[18], f)
            if node < 0 or f[FB_ECHO] != echo:
                st[20] += 1
                continue
            m = 1 << st[18]
            delta = (f[FB_COUNTS] - st[14 + node]) % m
            if delta >= m >> 1:
                delta -= m
            st[14 + node] = f[FB_COUNTS]
            st[16 + node] += delta
            d[node] = OUT_OFF if f[FB_STATE] != enabled else (OUT_LATCHED if f[FB_FRESH] else OUT_HELD)
            cur[node] = f[FB_CURRENT_RAW] * 0.01
            got |= 1 << node
        put_sync(tx, 2 * size, data_at, stamp_at, st[8], st[9], table, (echo + 1) % SYNC_MODULUS, stamp_wall)
        if got != 3:  # the SYNC is encoded: the loop sends it alone
            return -(3 & ~got)
        cycle(cs, cp, seg, tab, out, t_ns, float(st[16]), float(st[17]), True, d[0], d[1], late, next_late)
        for node in range(2):
            alive = (st[10 + node] + 1) % ALIVE_MODULUS
            if not put_command(tx, node * size, data_at, stamp_at, st[4 + node], st[6 + node], table,
                               voltage_raw(out[node], st[19]), True, alive, st[12 + node], stamp_wall):
                return -4  # refused: the real loop's reference codec would say why
            st[10 + node] = alive
        r = ring[row % ring.shape[0]]
        for j in range(out.shape[0]):
            r[j] = out[j]
        r[42], r[43], r[44], r[45], r[46], r[47] = st[16], st[17], cur[0], cur[1], d[0], d[1]
        return 3 * size

    return numba.njit(cache=False)(fused)


def _steady_cpu(window: dict[str, Any]) -> float:
    a, b, n = window["first"], window["last"], window["cycles"]
    return ((b[0] - a[0]) + (b[1] - a[1])) / n * 1e6


def fused_run(rate: float, duration: float, config: str, scenario: str) -> dict[str, Any]:
    import can

    from spray_hil.config import load_config_file
    from spray_hil.controller_kernel import CompiledController
    from spray_hil.crc import _CRC8H2F, crc_after_id
    from spray_hil.drivers.can_drive import CanDrivePair
    from spray_hil.protocol import voltage_raw_limit
    from spray_hil.raw_codec_kernel import put_sync
    from spray_hil.runtime import rig
    from spray_hil.runtime.loop_run import sleep_until
    from spray_hil.trajectories import make_trajectory

    common = ["--config", config, "--rate", str(rate)]
    with rig.hub_and_drives("realtime", ["--scenario", scenario, *common], attached=True) as (_h, _d, port):
        cfg = load_config_file(rig.config_with_hil(config, hil={"loop": {"time_mode": "realtime"}}))
        cfg = cfg.model_copy(update={"controller": cfg.controller.model_copy(update={"rate_hz": rate})})
        hil, proto = cfg.hil, cfg.hil.protocol
        period = cfg.controller.period_ns
        bus = can.Bus(interface="sprayhub", channel="can0", host="127.0.0.1", port=port)
        pair = CanDrivePair(bus, proto, owns_bus=True, heartbeat_period_ns=hil.drive_logic.heartbeat_period_ns)
        traj = make_trajectory(scenario, cfg.scenario)  # type: ignore[arg-type]
        ctrl = CompiledController(cfg, traj, traj.initial_pose)
        fused = _kernel()
        # compiled now, on throw-away copies, not in the run's first period
        fused(np.zeros(REC, np.uint8), 0, 0, np.zeros(21, np.int64), np.array(_CRC8H2F, np.int64), ctrl._cs.copy(), ctrl._cp,
              ctrl._segments, ctrl._table, ctrl._out.copy(), np.zeros(3 * REC, np.uint8), np.zeros((2, ROW)), 0, 0.0, 0, 0.0, 0.0)
        try:
            pair.clear_fault()
            t0 = time.monotonic_ns()
            for i in range(500):  # the path warm, as the loop's warm-up
                sleep_until(t0 + i * period)
                try:
                    pair.cycle(None, 0, period // 2)
                except Exception:  # noqa: BLE001 - a lost answer in the warm-up is fine
                    continue
            fb = pair.cycle(None, 0, 100 * period)
            ctrl.reset(fb.counts)
            pair.enable()
            n0, n1 = proto.node_ids
            st = np.zeros(21, np.int64)
            st[0], st[1] = proto.feedback_id(n0), proto.feedback_id(n1)
            st[2], st[3] = crc_after_id(int(st[0])), crc_after_id(int(st[1]))
            st[4], st[5] = proto.command_id(n0), proto.command_id(n1)
            st[6], st[7] = crc_after_id(int(st[4])), crc_after_id(int(st[5]))
            st[8], st[9] = proto.sync_id, crc_after_id(proto.sync_id)
            st[10], st[11] = pair._alive[n0], pair._alive[n1]
            st[12], st[13] = pair._sessions[n0], pair._sessions[n1]
            st[14], st[15] = fb.raw_counts
            st[16], st[17] = fb.counts
            st[18], st[19] = proto.counts_width_bits, voltage_raw_limit(proto)
            table = np.array(_CRC8H2F, np.int64)
            rx = np.zeros(64 * REC, np.uint8)
            tx = np.zeros(3 * REC, np.uint8)
            ring = np.zeros((RING, ROW), np.float64)
            rxv, txv = memoryview(rx), memoryview(tx)
            sock: socket.socket = bus._sock  # type: ignore[attr-defined]
            while True:  # what the driver left unread (heartbeats): not the run's
                try:
                    if not sock.recv(65536):
                        break
                except BlockingIOError:
                    break
            reader = subprocess.Popen(["cat"], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL)
            assert reader.stdin is not None
            pipe = reader.stdin.fileno()
            # the first SYNC of the run (cycle 0's): its answers are collected at the next deadline
            cs, cp, seg, tab, out = ctrl._cs, ctrl._cp, ctrl._segments, ctrl._table, ctrl._out
            k_total = int(duration * rate)
            missed = pending = 0
            window: dict[str, Any] = {}
            warm = int(2 * rate)
            first = np.zeros(REC, np.uint8)
            put_sync(first, 0, HUB_RECORD[1], HUB_RECORD[2], proto.sync_id, int(st[9]), table, 0, time.time_ns())
            sock.send(first.tobytes())
            start = time.monotonic_ns()
            last_flush = 0
            for k in range(k_total):
                deadline = start + (k + 1) * period
                sleep_until(deadline)
                if k == warm:
                    window["first"] = os.times()
                try:
                    got = sock.recv_into(rxv[pending:], len(rx) - pending)
                except BlockingIOError:
                    got = 0
                n = pending + got
                usable = n - n % REC
                sent = fused(rx, usable, k % 256, st, table, cs, cp, seg, tab, out, tx, ring, k,
                             float(k * period), time.time_ns(), 0.0, 0.0)
                pending = n - usable
                if pending:
                    rx[:pending] = rx[usable:n]
                if sent > 0:
                    sock.send(txv)
                else:
                    missed += 1  # the spike coasts nothing: the SYNC still goes out
                    sock.send(txv[2 * REC:])
                if k - last_flush >= BATCH:
                    os.write(pipe, ring[last_flush % RING:k % RING].tobytes() if k % RING > last_flush % RING else b"")
                    last_flush = k
                if k == k_total - 1:
                    window["last"], window["cycles"] = os.times(), k_total - 1 - warm
            reader.stdin.close()
            reader.wait()
            pair.disable()
        finally:
            pair.close()
    return {"cpu_us_per_cycle": _steady_cpu(window), "cycles": k_total, "missed": missed, "skipped_frames": int(st[20]),
            # the controller really tracked: the pose error over the ring's last rows (FLAT_POSE_ERR)
            "pose_error_rms_m": float(np.sqrt(np.mean(ring[:, 5] ** 2 + ring[:, 6] ** 2)))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--config", default="asr")
    ap.add_argument("--scenario", default="straight", choices=("straight", "circle", "curve", "rows"))
    args = ap.parse_args(argv)
    if args.rate <= 0 or args.duration < 5:
        ap.error("--rate must be > 0 and --duration >= 5")
    from spray_hil.bench import floor

    bare = floor.bare_loop(args.rate, min(args.duration, 10.0))
    trip = floor.round_trip(args.rate, min(args.duration, 10.0))
    fused = fused_run(args.rate, args.duration, args.config, args.scenario)
    print(json.dumps({"rate_hz": args.rate, "duration_s": args.duration, "fused": fused,
                      "floor_bare_cpu_us_per_cycle": bare.get("cpu_us_per_cycle"),
                      "floor_round_trip_cpu_us_per_cycle": trip["cpu_us_per_cycle"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
