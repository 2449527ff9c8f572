"""The drives' raw batches (fast decoder for commands and SYNC) against the reference decode, in-process.

Two pairs of drives booted alike get the same random traffic (valid cycles, stale sessions, repeated
and skipped alive counters, bad CRCs, flagged and unknown frames, NMT, pauses long enough for the
watchdog): one through :meth:`VirtualDrives.serve_raw_batch`, the other frame by frame through the
reference path (a ``CanFrame`` per frame and :func:`spray_hil.protocol.decode`). They must send the
same frames, byte for byte and in order, and end in the same state.
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spray_hil.config import load_builtin_config
from spray_hil.frames import CanFrame, RawFrame
from spray_hil.protocol import NmtCommand, NmtCommandCode, Sync, VoltageCommand, encode_command, encode_nmt, encode_sync
from spray_hil.virtual_bus import drive_sim
from spray_hil.virtual_bus.drive_sim import VirtualDrives
from spray_hil.virtual_bus.fastlink import frame_of

CFG = load_builtin_config("asr")
P = CFG.hil.protocol


class _Sink:
    """A raw-capable bus that keeps what the drives send."""

    channel_info = "sink"

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []

    def send_raw(self, frames: list[tuple[int, bytes]]) -> None:
        self.sent.extend(frames)

    def recv_raw(self, timeout: float | None) -> list[RawFrame]:
        return []

    def shutdown(self) -> None:
        """Nothing to close."""


def _pair(time_mode: str, monkeypatch: pytest.MonkeyPatch) -> tuple[VirtualDrives, _Sink]:
    monkeypatch.setattr(drive_sim.secrets, "randbits", lambda bits: 0x1234)
    monkeypatch.setattr(drive_sim, "supports_raw", lambda bus: True)
    bus = _Sink()
    return VirtualDrives(bus, CFG, "straight", P, CFG.hil.drive_logic, time_mode), bus  # type: ignore[arg-type]


def _raw(frame: CanFrame, flags: int = 0) -> RawFrame:
    return (frame.arbitration_id | flags, len(frame.data), 0, frame.data.ljust(8, b"\x5A"))


@st.composite
def _batch(draw: st.DrawFn, drives: VirtualDrives, k: int) -> list[RawFrame]:
    """One wake-up's frames, built on the drives' current sessions."""
    out: list[RawFrame] = []
    for _ in range(draw(st.integers(0, 5))):
        what = draw(st.sampled_from(["cmd", "cmd", "cmd", "sync", "sync", "enable", "clear", "disable", "estop",
                                     "stale", "badcrc", "flagged", "junk", "shortsync"]))
        node = draw(st.sampled_from(drives.nodes))
        session = node.session
        alive = (k + draw(st.sampled_from([0, 0, 0, 1, 2, 5, 4000]))) % 4096
        volts = draw(st.integers(-24_000, 24_000)) * 0.001
        if what == "cmd":
            out.append(_raw(encode_command(VoltageCommand(node.node_id, volts, draw(st.booleans()), alive, session), P)))
        elif what == "sync":
            out.append(_raw(encode_sync(Sync(draw(st.integers(0, 255))), P)))
        elif what in ("enable", "clear", "disable", "estop"):
            code = {"enable": NmtCommandCode.ENABLE, "clear": NmtCommandCode.CLEAR_FAULT,
                    "disable": NmtCommandCode.DISABLE, "estop": NmtCommandCode.ESTOP}[what]
            out.append(_raw(encode_nmt(NmtCommand(code, draw(st.sampled_from([0, node.node_id])), session), P)))
        elif what == "stale":
            out.append(_raw(encode_command(VoltageCommand(node.node_id, volts, True, alive, (session + 1) % 65536), P)))
        elif what == "badcrc":
            f = encode_command(VoltageCommand(node.node_id, volts, True, alive, session), P)
            out.append(_raw(CanFrame(f.arbitration_id, f.data[:-1] + bytes((f.data[-1] ^ 0x10,)))))
        elif what == "flagged":
            f = encode_command(VoltageCommand(node.node_id, volts, True, alive, session), P)
            out.append(_raw(f, draw(st.sampled_from([0x8000_0000, 0x4000_0000, 0x2000_0000]))))
        elif what == "shortsync":
            f = encode_sync(Sync(k % 256), P)
            out.append((f.arbitration_id, 1, 0, f.data.ljust(8, b"\0")))
        else:
            out.append((draw(st.integers(0, 0x7FF)), draw(st.integers(0, 8)), 0, draw(st.binary(min_size=8, max_size=8))))
    return out


def _reference_batch(drives: VirtualDrives, frames: list[RawFrame], now_ns: int) -> None:
    """The batch as the reference path takes it: a CanFrame per frame, protocol.decode, one flush."""
    for id_word, dlc, _ts, data in frames:
        try:
            frame = frame_of(id_word, dlc, now_ns, data)
        except Exception:  # noqa: BLE001 - counted as the fast path counts it
            drives.stats.rejected["undecodable"] = drives.stats.rejected.get("undecodable", 0) + 1
            continue
        drives._step_frame(frame, now_ns)
    drives._flush()


@pytest.mark.parametrize("time_mode", ["lockstep", "realtime"])
@given(data=st.data())
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_raw_batches_act_as_the_reference_decode(time_mode: str, data: st.DataObject,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    fast, fast_bus = _pair(time_mode, monkeypatch)
    ref, ref_bus = _pair(time_mode, monkeypatch)
    now = 1_000_000_000
    enable = [_raw(encode_nmt(NmtCommand(NmtCommandCode.ENABLE, n.node_id, n.session), P)) for n in fast.nodes]
    fast.serve_raw_batch(enable, now)
    _reference_batch(ref, enable, now)
    for k in range(data.draw(st.integers(5, 60))):
        now += data.draw(st.sampled_from([0, 400_000, 1_000_000, 2_000_000, 2_000_000, 2_000_000, 3_100_000,
                                          80_000_000, 150_000_000]))
        batch = data.draw(_batch(fast, k))
        fast.serve_raw_batch(batch, now)
        _reference_batch(ref, batch, now)
        fast.housekeeping_if_due(now)
        ref.housekeeping_if_due(now)
        assert fast_bus.sent == ref_bus.sent
    a, b = fast.summary(), ref.summary()
    # the stall watch measures this process (its CPU clock, its collections), not the drives' behaviour
    a.pop("stall"), b.pop("stall")
    assert a == b
    assert fast.plant.x.tolist() == ref.plant.x.tolist()


def test_a_cycle_takes_the_fast_decoder(monkeypatch: pytest.MonkeyPatch) -> None:
    """The cycle's commands and SYNC never build a CanFrame (what the fast path is for)."""
    drives, bus = _pair("lockstep", monkeypatch)
    now = 1_000_000_000
    drives.serve_raw_batch([_raw(encode_nmt(NmtCommand(NmtCommandCode.ENABLE, n.node_id, n.session), P))
                            for n in drives.nodes], now)
    built: list[object] = []
    monkeypatch.setattr(drive_sim, "CanFrame", lambda *a, **k: built.append(a))
    for k in range(5):
        now += 2_000_000
        drives.serve_raw_batch([_raw(encode_command(VoltageCommand(n.node_id, 2.0, True, k + 1, n.session), P))
                                for n in drives.nodes] + [_raw(encode_sync(Sync(k), P))], now)
    assert built == []
    assert [n.state.name for n in drives.nodes] == ["ENABLED", "ENABLED"]
    assert drives.nodes[0].output_voltage_v == pytest.approx(2.0)
    assert sum(1 for ident, _ in bus.sent if ident in (P.feedback_id(1), P.feedback_id(2))) == 10
