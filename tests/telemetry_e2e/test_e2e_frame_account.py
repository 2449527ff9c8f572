"""The counting rule of ``tools/soak.py`` (log vs hub) catches every way a log can be wrong."""

from __future__ import annotations

import math

from spray_hil.bench.soak import account_frames, slope_kib_per_min
from spray_hil.frames import CanFrame
from spray_hil.protocol import ProtocolConfig

PROTOCOL = ProtocolConfig()


def _bus(cycles: int) -> list[CanFrame]:
    """What a sniffer sees: per cycle two commands and a SYNC (controller), two feedbacks (drives)."""
    frames, t = [], 0
    for k in range(cycles):
        for ident, data in ((0x201, bytes([k % 256, 1])), (0x202, bytes([k % 256, 2])), (0x080, bytes([k % 256])),
                            (0x181, bytes([k % 256, 3])), (0x182, bytes([k % 256, 4]))):
            t += 1000
            frames.append(CanFrame(ident, data, timestamp_ns=t))
        if k % 10 == 0:
            frames.append(CanFrame(0x008, b"\x00", is_extended_id=True, is_error_frame=True, timestamp_ns=t))
    return frames


def _split(frames: list[CanFrame]) -> list[tuple[str, CanFrame]]:
    return [("tx" if f.arbitration_id in (0x201, 0x202, 0x080) else "rx", f) for f in frames]


def _client(logged: list[tuple[str, CanFrame]], extra_delivered: int = 0) -> dict[str, int]:
    tx = sum(d == "tx" for d, _ in logged)
    errors = sum(f.is_error_frame for d, f in logged if d == "rx")
    rx = sum(d == "rx" for d, _ in logged)
    return {"frames_in": tx, "frames_out": rx - errors + extra_delivered, "error_frames_out": errors}


def test_a_complete_log_passes_and_reports_the_tail() -> None:
    bus = _bus(50)
    logged = _split(bus[:-2])  # the controller closed before reading the last two feedbacks
    acc = account_frames(logged, bus, _client(logged, extra_delivered=2), PROTOCOL)
    assert acc.ok, acc.problems
    assert acc.tail == ["0x181", "0x182"] and acc.joined_at == 0


def test_a_frame_missing_in_the_middle_is_caught() -> None:
    bus = _bus(50)
    logged = _split(bus)
    client = _client(logged)
    rx_at = [i for i, (d, _) in enumerate(logged) if d == "rx"]
    del logged[rx_at[30]]  # one received feedback never made it into the file
    acc = account_frames(logged, bus, client, PROTOCOL)
    assert acc.problems == ["the log's rx frames are not a contiguous run of the frames the hub delivered"]


def test_a_tx_count_mismatch_and_backwards_time_are_caught() -> None:
    bus = _bus(20)
    logged = _split(bus)
    client = _client(logged)
    acc = account_frames(logged, bus, {**client, "frames_in": client["frames_in"] + 1}, PROTOCOL)
    assert any("log tx" in p for p in acc.problems)
    swapped = list(logged)
    swapped[5], swapped[6] = swapped[6], swapped[5]
    acc = account_frames(swapped, bus, client, PROTOCOL)
    assert any("backwards" in p for p in acc.problems)


def test_rss_slope() -> None:
    assert math.isclose(slope_kib_per_min([(0.0, 100), (30.0, 150), (60.0, 200)]), 100.0)
    assert math.isnan(slope_kib_per_min([(0.0, 1)]))
