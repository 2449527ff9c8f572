"""The compiled plain cycle (spray_hil/cycle_kernel.py) against the driver's Python path, bit for bit.

The Python path of a cycle: the answers decoded by the master codec, their counts unwrapped, what
the drives applied, the compiled controller's flat step, both commands and the next SYNC encoded.
:func:`lane_cycle` must give the same commands' bytes, the same controller output and state, and
the same feedback fields, cycle after cycle — as plain Python and compiled — and change nothing
for a cycle that is not plain.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.config import Config, load_builtin_config
from spray_hil.controller_kernel import CompiledController, compiled_controller_cycle
from spray_hil.crc import _CRC8H2F
from spray_hil.cycle_kernel import (
    FO_APPLIED_L,
    FO_APPLIED_R,
    FO_COUNTS_L,
    FO_COUNTS_R,
    FO_CURRENT_L,
    FO_FRESH_L,
    FO_RECEIVED,
    FO_STATE_R,
    LANE_FALLBACK,
    N_FO,
    carried,
    carry,
    compiled_lane_cycle,
    lane_cycle,
    lane_state,
)
from spray_hil.drivers.base import CountUnwrapper
from spray_hil.protocol import DriveState, ProtocolConfig, voltage_raw_limit
from spray_hil.raw_codec import RawDriveCodec, RawMasterCodec
from spray_hil.runtime.loop_run import drive_output
from spray_hil.trajectories import make_trajectory
from spray_hil.virtual_bus.fastlink import RECORD

needs_numba = pytest.mark.skipif(compiled_controller_cycle() is None, reason="numba is not installed: the compiled cycle is optional")
PERIOD_NS = 1_000_000
MONO0, WALL0 = 5_000_000_000, 1_700_000_000_000_000_000
TABLE = np.array(_CRC8H2F, np.int64)


def _kernels() -> list[Any]:
    out = [pytest.param(lane_cycle, id="python")]
    if compiled_controller_cycle() is not None:
        out.append(pytest.param("compiled", id="numba"))
    return out


def _lane_state(proto: ProtocolConfig, alive: tuple[int, int], sessions: tuple[int, int],
                raw: tuple[int, int], counts: tuple[int, int]) -> Any:
    l, r = proto.node_ids
    ls = lane_state((24, 16, 8), (proto.feedback_id(l), proto.feedback_id(r)), (proto.command_id(l), proto.command_id(r)),
                    proto.sync_id, proto.counts_width_bits, voltage_raw_limit(proto), 10**9)
    carry(ls, alive, sessions, raw, counts)
    return ls


def _answers(proto: ProtocolConfig, echo: int, wheels: list[tuple[int, int, DriveState, bool]], stamps: list[int],
             right_first: bool) -> bytes:
    """Both drives' feedback records: per wheel (raw counts, current raw, state, fresh)."""
    drive = RawDriveCodec(proto)
    recs = []
    for node, (counts, current, state, fresh), stamp in zip(proto.node_ids, wheels, stamps):
        ident, payload = drive.feedback(node, echo, counts, current, state, fresh, False)
        recs.append(RECORD.pack(ident, len(payload), stamp, payload))
    return b"".join(reversed(recs) if right_first else recs)


class _PythonPath:
    """The driver's and loop's Python path of the plain cycle, on a compiled controller of its own."""

    def __init__(self, cfg: Config, proto: ProtocolConfig, raw: tuple[int, int]) -> None:
        traj = make_trajectory("circle", cfg.scenario)
        self.ctrl = CompiledController(cfg, traj, traj.initial_pose)
        self.codec = RawMasterCodec(proto)
        self.proto = proto
        self.unwrap = (CountUnwrapper(proto.counts_width_bits), CountUnwrapper(proto.counts_width_bits))
        counts = (self.unwrap[0].update(raw[0]), self.unwrap[1].update(raw[1]))
        self.ctrl.reset(counts)
        self.ctrl.step_flat(0, counts)
        self.alive = [7, 4094]
        self.sessions = (0x1234, 0xBEEF)

    def cycle(self, k: int, data: bytes, late: float, next_late: float) -> tuple[list[float], bytes, list[Any]]:
        fields = {}
        for raw in RECORD.iter_unpack(data):
            f = self.codec.feedback_raw(raw[0], raw[1], raw[3])
            assert f is not None
            fields[f[0]] = f
        l, r = self.proto.node_ids
        fl, fr = fields[l], fields[r]
        counts = (self.unwrap[0].update(fl[2]), self.unwrap[1].update(fr[2]))
        applied = (drive_output(fl[4], fl[5]), drive_output(fr[4], fr[5]))
        out = self.ctrl.step_flat(k * PERIOD_NS, counts, applied, late, next_late)
        recs = []
        for i, node in enumerate((l, r)):
            self.alive[i] = (self.alive[i] + 1) % 4096
            ident, payload = self.codec.command_raw(node, out[i], True, self.alive[i], self.sessions[i])
            recs.append(RECORD.pack(ident, len(payload), 0, payload))
        ident, payload = self.codec.sync_raw((k + 1) % 256)
        recs.append(RECORD.pack(ident, len(payload), 0, payload))
        return out, b"".join(recs), [counts, fl[3], fr[4], fl[5], [int(a) for a in applied]]


wheel = st.tuples(st.integers(-3000, 3000), st.integers(-2048, 2047), st.sampled_from([DriveState.ENABLED, DriveState.DISABLED]),
                  st.booleans())


@needs_numba
@pytest.mark.parametrize("kernel", _kernels())
@given(cycles=st.lists(st.tuples(wheel, wheel, st.booleans(), st.integers(-200_000, 700_000), st.integers(0, 400_000)),
                       min_size=1, max_size=25),
       start=st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)))
@settings(max_examples=30, deadline=None)  # the first example compiles (numba)
def test_the_plain_cycle_is_the_python_paths_bit_for_bit(kernel: Any, cycles: list[Any], start: tuple[int, int]) -> None:
    cfg = load_builtin_config("asr")
    proto = ProtocolConfig()
    fn = compiled_lane_cycle() if kernel == "compiled" else kernel
    py = _PythonPath(cfg, proto, start)
    lane_ctrl = _PythonPath(cfg, proto, start).ctrl  # the same start, stepped by the lane
    cs, cp, seg, tab, out = lane_ctrl.kernel_arrays()
    ls = _lane_state(proto, (py.alive[0], py.alive[1]), py.sessions, start,
                     (py.unwrap[0]._total, py.unwrap[1]._total))
    fo, tx = np.zeros(N_FO, np.int64), np.zeros(72, np.uint8)
    raw = list(start)
    for k, (wl, wr, right_first, late, ahead) in enumerate(cycles, start=1):
        raw = [(raw[0] + wl[0]) % 2**32, (raw[1] + wr[0]) % 2**32]
        wheels = [(raw[0], wl[1], wl[2], wl[3]), (raw[1], wr[1], wr[2], wr[3])]
        data = _answers(proto, k % 256, wheels, [WALL0 - 50_000, WALL0 - 40_000], right_first)
        rx = np.frombuffer(data, np.uint8).copy()
        sent = fn(rx, len(data), ls, TABLE, fo, cs, cp, seg, tab, out, tx, float(k * PERIOD_NS), k % 256, (k + 1) % 256,
                  MONO0, WALL0, MONO0 - 200_000, float(late), float(late + ahead))
        want_out, want_tx, want_fb = py.cycle(k, data, float(late), float(late + ahead))
        assert sent == 72
        assert tx.tobytes() == want_tx, f"cycle {k}: the frames differ"
        assert [struct.pack("<d", v) for v in out.tolist()] == [struct.pack("<d", v) for v in want_out], f"cycle {k}"
        assert (fo[FO_COUNTS_L], fo[FO_COUNTS_R]) == want_fb[0]
        assert fo[FO_CURRENT_L] * 0.01 == want_fb[1] and fo[FO_STATE_R] == want_fb[2] and bool(fo[FO_FRESH_L]) == want_fb[3]
        assert [fo[FO_APPLIED_L], fo[FO_APPLIED_R]] == want_fb[4]
        assert fo[FO_RECEIVED] == MONO0 - 40_000  # the later answer's stamp, on the monotonic clock
        assert carried(ls)[0] == tuple(py.alive)


def _not_plain_cases(proto: ProtocolConfig) -> dict[str, tuple[bytes, int]]:
    """Batches the lane must give back, as (bytes, echo expected)."""
    ok = [(100, 5, DriveState.ENABLED, True), (200, -5, DriveState.ENABLED, True)]
    stamps = [WALL0 - 50_000, WALL0 - 40_000]
    plain = _answers(proto, 3, ok, stamps, False)
    drive = RawDriveCodec(proto)
    hb = RECORD.pack(proto.heartbeat_id(1), 8, WALL0, bytes(8))
    left_only = plain[:24]
    fault = _answers(proto, 3, [ok[0], (200, 0, DriveState.FAULT, False)], stamps, False)
    ident, payload = drive.feedback(1, 3, 100, 5, DriveState.ENABLED, True, False)
    twice_left = RECORD.pack(ident, 8, stamps[0], payload) * 2
    return {
        "a heartbeat with the answers": (plain + hb, 3),
        "one answer": (left_only, 3),
        "the answers to another SYNC": (plain, 4),
        "a drive in FAULT": (fault, 3),
        "an answer stamped before its SYNC": (_answers(proto, 3, ok, [WALL0 - 500_000, WALL0 - 40_000], False), 3),
        "the same drive twice": (twice_left, 3),
        "a bad CRC": (plain[:-1] + bytes((plain[-1] ^ 1,)), 3),
    }


@needs_numba
@pytest.mark.parametrize("kernel", _kernels())
@pytest.mark.parametrize("case", list(_not_plain_cases(ProtocolConfig())))
def test_a_cycle_that_is_not_plain_is_given_back_untouched(kernel: Any, case: str) -> None:
    cfg = load_builtin_config("asr")
    proto = ProtocolConfig()
    fn = compiled_lane_cycle() if kernel == "compiled" else kernel
    data, echo = _not_plain_cases(proto)[case]
    ctrl = _PythonPath(cfg, proto, (90, 190)).ctrl
    cs, cp, seg, tab, out = ctrl.kernel_arrays()
    ls = _lane_state(proto, (7, 9), (1, 2), (90, 190), (90, 190))
    fo, tx = np.zeros(N_FO, np.int64), np.zeros(72, np.uint8)
    before = [a.copy() for a in (cs, out, ls, fo, tx)]
    rx = np.frombuffer(data, np.uint8).copy()
    got = fn(rx, len(data), ls, TABLE, fo, cs, cp, seg, tab, out, tx, float(PERIOD_NS), echo, (echo + 1) % 256, MONO0, WALL0,
             MONO0 - 200_000, 0.0, 0.0)
    assert got == LANE_FALLBACK
    for a, b in zip((cs, out, ls, fo, tx), before):
        assert np.array_equal(a, b)
