"""``spray-hil bench hub``: the exchange it times, over a direct socket pair and through a real hub."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading

import pytest

from spray_hil.bench.hub import FEEDBACK_IDS, SYNC_ID, SocketLink, exchange


def test_every_sync_is_answered_over_a_direct_link() -> None:
    a, b = socket.socketpair()
    with a, b:
        result = exchange(SocketLink(a), SocketLink(b), rate_hz=200.0, duration_s=0.5)
    # behaviour, not timing: a loaded machine may let an answer miss its 4 ms window now and then
    assert result["cycles"] == 100 and result["missed"] < result["cycles"] // 2
    assert result["rtt_us"]["p50"] is not None and result["rtt_us"]["p50"] <= result["rtt_us"]["max"]


def test_an_answer_to_an_earlier_sync_is_not_counted() -> None:
    a, b = socket.socketpair()
    stale = SocketLink(b)
    stop = threading.Event()

    def answer_one_cycle_late() -> None:  # echoes the previous SYNC's counter: never this cycle's
        previous = b"\xff"
        while not stop.is_set():
            try:
                frames = stale.recv_raw(0.05)
            except OSError:
                return
            for frame in frames:
                if frame[0] == SYNC_ID:
                    stale.send_raw([(i, previous + bytes(7)) for i in FEEDBACK_IDS])
                    previous = frame[3][:1]

    thread = threading.Thread(target=answer_one_cycle_late, daemon=True)
    thread.start()
    with a, b:
        # the bench's own drives thread answers too, on the same socket: it is kept from answering
        result = exchange(SocketLink(a), _Mute(), rate_hz=200.0, duration_s=0.3)
        stop.set()
        thread.join(2.0)
    assert result["missed"] == result["cycles"] == 60


class _Mute:
    def send_raw(self, frames: object) -> None:
        raise AssertionError("never asked")

    def recv_raw(self, timeout: float | None) -> list:
        threading.Event().wait(timeout or 0)
        return []


@pytest.mark.processes
def test_bench_hub_json_reports_the_hub_beside_the_floor() -> None:
    out = subprocess.run([sys.executable, "-m", "spray_hil.cli", "bench", "hub", "--rate", "200",
                          "--duration", "2", "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["hub"]["cycles"] == result["floor"]["cycles"] == 400
    assert result["hub_cpu_us_per_cycle"] is not None and result["hub_cpu_us_per_cycle"] > 0
    assert set(result["added_rtt_us"]) == {"p50", "p99"}
