"""Crash safety of the flight record: a SIGKILLed ``spray-hil run`` still gets a complete MCAP file (its recorder
process finishes it); a SIGKILL of the whole process group leaves a prefix that ``recover`` makes indexed again."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from spray_hil.runtime.rig import Child, wait_until

from e2e_rig import ROOT, LongRun, lockstep_drives, run_argv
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


class GroupRun(LongRun):
    """A run in its own session, so that one killpg reaches the controller and its recorder process."""

    def __init__(self, argv: list[str]) -> None:
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                     start_new_session=True)


def _kill_after_1000_states(run: LongRun, log_path: Path, group: bool):  # type: ignore[no-untyped-def]
    """SIGKILL once 1000 states are on disk; what a reader saw while the run was alive."""
    # behavioural, not timed: kill once the live file already holds 1000 states on disk
    wait_until(lambda: run.proc.poll() is not None or _states_on_disk(log_path) >= 1000, 120,
             "the running controller to flush 1000 states")
    assert run.proc.poll() is None, run.proc.communicate()
    before = read_log(log_path)
    if group:
        os.killpg(run.proc.pid, signal.SIGKILL)
    else:
        run.proc.send_signal(signal.SIGKILL)
    run.proc.communicate(timeout=30)
    assert run.proc.returncode == -signal.SIGKILL
    return before


def _coherent(log) -> None:  # type: ignore[no-untyped-def]
    """Configuration, DBC, consecutive cycles, CAN traffic from cycle 0."""
    assert not log.decode_errors
    assert log.config is not None and log.config["scenario"] == "straight"
    assert log.dbc_text is not None and "BO_" in log.dbc_text
    assert [s.cycle for s in log.states] == list(range(len(log.states)))
    assert len(log.states) >= 1000
    assert {f.direction for f in log.frames} == {"tx", "rx"}
    stamps = [f.frame.timestamp_ns for f in log.frames]
    assert all(a <= b for a, b in zip(stamps, stamps[1:]))


def test_sigkilled_controller_leaves_a_complete_indexed_log(
    hub: tuple[Child, int], children: list[Child], tmp_path: Path,
) -> None:
    _, port = hub
    cfg = lockstep_drives(port, children, tmp_path)
    log_path = tmp_path / "killed.mcap"
    with LongRun(run_argv(cfg, port, "lockstep", 600, "--log", str(log_path), "--no-telemetry")) as run:
        _kill_after_1000_states(run, log_path, group=False)
    wait_until(lambda: not read_log(log_path).truncated, 60, "the recorder process to finish the file")
    log = read_log(log_path)
    _coherent(log)
    with log_path.open("rb") as f:
        topics = [c.topic for _, c, _ in make_reader(f).iter_messages()]
    assert topics.count("/state") == len(log.states) and topics.count("/can/frames") == len(log.frames)


def test_sigkilled_process_group_log_recovers_for_the_stock_indexed_reader(
    hub: tuple[Child, int], children: list[Child], tmp_path: Path,
) -> None:
    _, port = hub
    cfg = lockstep_drives(port, children, tmp_path)
    log_path = tmp_path / "killed.mcap"
    with GroupRun(run_argv(cfg, port, "lockstep", 600, "--log", str(log_path), "--no-telemetry")) as run:
        before = _kill_after_1000_states(run, log_path, group=True)
    after = read_log(log_path)
    assert after.truncated and after.truncation_reason
    _coherent(after)
    # everything that was on disk before the kill is still there, unchanged
    assert after.frames[:len(before.frames)] == before.frames
    assert after.states[:len(before.states)] == before.states
    counts, stopped_by = _raw_counts(log_path)
    assert stopped_by, "a killed writer's file has no footer: the stream reader must stop early"
    assert counts.get("/can/frames", 0) == len(after.frames)
    assert counts.get("/state", 0) == len(after.states)

    fixed = tmp_path / "fixed.mcap"
    done = subprocess.run([sys.executable, "-m", "spray_hil.cli", "recover", str(log_path), str(fixed), "--json"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["truncated"] is True
    with fixed.open("rb") as f:
        got: dict[str, int] = {}
        for _, channel, _ in make_reader(f).iter_messages():
            got[channel.topic] = got.get(channel.topic, 0) + 1
    assert sum(got.values()) == result["messages"]
    # to the last complete message: at least every message of the complete chunks, in order
    assert got["/state"] >= len(after.states) and got["/can/frames"] >= len(after.frames)
    recovered = read_log(fixed)
    assert not recovered.truncated
    assert recovered.states[:len(after.states)] == after.states
    assert [s.cycle for s in recovered.states] == list(range(len(recovered.states)))
