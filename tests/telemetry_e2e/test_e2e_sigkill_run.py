"""Crash safety of the flight record: a SIGKILLed ``spray-hil run`` leaves an MCAP file readable up to its last chunk."""

from __future__ import annotations

import signal
from pathlib import Path

from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from spray_hil.runtime.rig import Child, wait_until

from e2e_rig import LongRun, lockstep_drives, run_argv
from spray_hil.runtime.logread import read_log


def _raw_counts(path: Path) -> tuple[dict[str, int], str]:
    """Messages per topic as the mcap library's own stream reader sees them, and how it stopped."""
    counts: dict[str, int] = {}
    topics: dict[int, str] = {}
    with path.open("rb") as stream:
        try:
            for record in StreamReader(stream, validate_crcs=True).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = topics[record.channel_id]
                    counts[topic] = counts.get(topic, 0) + 1
        except Exception as exc:  # noqa: BLE001 - the torn tail; which error depends on where it tore
            return counts, type(exc).__name__
    return counts, ""


def _states_on_disk(path: Path) -> int:
    return len(read_log(path).states) if path.exists() else 0


def test_sigkilled_run_leaves_a_log_readable_up_to_its_last_chunk(
    hub: tuple[Child, int], children: list[Child], tmp_path: Path,
) -> None:
    _, port = hub
    cfg = lockstep_drives(port, children, tmp_path)
    log_path = tmp_path / "killed.mcap"
    with LongRun(run_argv(cfg, port, "lockstep", 600, "--log", str(log_path), "--no-telemetry")) as run:
        # behavioural, not timed: kill once the live file already holds 1000 states on disk
        wait_until(lambda: run.proc.poll() is not None or _states_on_disk(log_path) >= 1000, 120,
                 "the running controller to flush 1000 states")
        assert run.proc.poll() is None, run.proc.communicate()
        before = read_log(log_path)  # what a reader saw while the run was alive
        run.proc.send_signal(signal.SIGKILL)
        run.proc.communicate(timeout=30)
    assert run.proc.returncode == -signal.SIGKILL

    after = read_log(log_path)
    assert after.truncated and after.truncation_reason
    assert not after.decode_errors
    # everything that was on disk before the kill is still there, unchanged
    assert after.frames[:len(before.frames)] == before.frames
    assert after.states[:len(before.states)] == before.states
    assert len(after.states) >= len(before.states) >= 1000
    # and it is a coherent run: configuration, DBC, consecutive cycles, CAN traffic from cycle 0
    assert after.config is not None and after.config["scenario"] == "straight"
    assert after.dbc_text is not None and "BO_" in after.dbc_text
    assert [s.cycle for s in after.states] == list(range(len(after.states)))
    assert {f.direction for f in after.frames} == {"tx", "rx"}
    stamps = [f.frame.timestamp_ns for f in after.frames]
    assert all(a <= b for a, b in zip(stamps, stamps[1:]))
    # the mcap library's stream reader reads the same messages, up to the torn last chunk
    counts, stopped_by = _raw_counts(log_path)
    assert stopped_by, "a killed writer's file has no footer: the stream reader must stop early"
    assert counts.get("/can/frames", 0) == len(after.frames)
    assert counts.get("/state", 0) == len(after.states)
