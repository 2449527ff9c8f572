"""FlightRecorder + read_log on real MCAP files (round trips, Foxglove schemas, crashes, disk full)."""

from __future__ import annotations

import dataclasses
import errno
import io
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from spray_hil.errors import ConfigError, FrameError, SprayHilError
from spray_hil.frames import CanFrame, parse_candump
from spray_hil.runtime.logread import read_log, iter_candump
from spray_hil.runtime.recorder import TOPICS, FlightRecorder, can_frame_json, recorder_schemas
from spray_hil.runtime.rig import wait_until
from spray_hil.schemas import load_schema
from spray_hil.state import example_state

CONFIG = {"robot": {"name": "asr-01"}, "loop": {"rate_hz": 1000}}
DBC = 'VERSION ""\n\nBO_ 256 LeftCmd: 8 Controller\n'
CAN_VALIDATOR = jsonschema.Draft202012Validator(load_schema("can_frame"))


def random_frames(n: int, seed: int = 1) -> list[tuple[str, CanFrame]]:
    rng = random.Random(seed)
    out = []
    for i in range(n):
        kind = rng.choice(["std", "ext", "rtr", "err"])
        ext = kind == "ext" or (kind == "err" and rng.random() < 0.5)
        data = b"" if kind == "rtr" else bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        frame = CanFrame(arbitration_id=rng.randrange(0x1FFFFFFF if ext else 0x7FF),
                         data=data, is_extended_id=ext, is_remote_frame=kind == "rtr",
                         is_error_frame=kind == "err", timestamp_ns=1_000_000 + i * 200)
        out.append((rng.choice(["tx", "rx"]), frame))
    return out


def write_log(path: Path, frames: list[tuple[str, CanFrame]], n_states: int, **kw: Any) -> None:
    with FlightRecorder(path, config_json=CONFIG, dbc_text=DBC, **kw) as rec:
        for i in range(max(len(frames), n_states)):
            if i < n_states:
                rec.log_state(example_state(cycle=i, t_ns=1_000_000 + i * 1_000_000))
            if i < len(frames):
                rec.log_frame(*frames[i])
        rec.log_fault(5_000_000, "left", "OVERCURRENT", "current 9.1 A > limit 8 A")
        rec.log_event(6_000_000, "scenario_start", {"name": "straight_line", "v": 0.5})
    assert not rec.failed, rec.failed_reason


def test_round_trip_frames_states_faults_attachments(tmp_path: Path) -> None:
    frames = random_frames(3000)
    path = tmp_path / "run.mcap"
    write_log(path, frames, n_states=500, chunk_size=16 * 1024)
    log = read_log(path)
    assert not log.truncated and log.decode_errors == ()
    assert [(f.direction, f.frame) for f in log.frames] == frames  # order, bytes, ids, flags
    assert log.states == tuple(example_state(cycle=i, t_ns=1_000_000 + i * 1_000_000)
                               for i in range(500))
    assert [(f.source, f.code) for f in log.faults] == [("left", "OVERCURRENT")]
    assert [(e.name, e.data) for e in log.events] == [("scenario_start",
                                                        {"name": "straight_line", "v": 0.5})]
    assert log.config == CONFIG
    assert log.dbc_text == DBC
    assert json.loads(log.metadata["spray_hil.config"]["json"]) == CONFIG
    assert log.stats == {"final": True, "encode_errors": 0,
                         "written": {"frames": 3000, "states": 500, "faults": 1, "events": 1},
                         "dropped": {"frames": 0, "states": 0, "faults": 0, "events": 0}}


def test_candump_export_parses_back(tmp_path: Path) -> None:
    frames = [(d, f) for d, f in random_frames(300, seed=7) if not f.is_error_frame]
    write_log(tmp_path / "c.mcap", frames, n_states=0)
    lines = list(iter_candump(read_log(tmp_path / "c.mcap"), channel="vcan0"))
    assert len(lines) == len(frames)
    for line, (_, frame) in zip(lines, frames):
        channel, parsed = parse_candump(line)
        assert channel == "vcan0"
        assert (parsed.arbitration_id, parsed.data, parsed.is_extended_id,
                parsed.is_remote_frame) == (frame.arbitration_id, frame.data,
                                            frame.is_extended_id, frame.is_remote_frame)
        assert parsed.timestamp_ns // 1000 == frame.timestamp_ns // 1000  # candump has µs


def _assert_foxglove_parseable(schema: dict[str, Any], where: str) -> None:
    """The rules of Foxglove's JSON-Schema reader: one type string per field, objects nest."""
    assert schema.get("type") == "object", f"{where}: type must be 'object'"
    for name, prop in schema["properties"].items():
        kind = prop.get("type")
        assert kind in ("boolean", "string", "number", "integer", "object", "array"), (
            f"{where}.{name}: Foxglove cannot read type {kind!r}")
        if kind == "object":
            _assert_foxglove_parseable(prop, f"{where}.{name}")
        if kind == "array":
            assert prop["items"].get("type") in ("boolean", "string", "number", "integer", "object")


def test_every_channel_has_a_foxglove_readable_schema_and_messages_validate(
        tmp_path: Path) -> None:
    path = tmp_path / "fox.mcap"
    states = [dataclasses.replace(example_state(cycle=i, t_ns=10**9 + i * 10**6),
                                  theta_rad=-3.0 + 0.3 * i, ref_theta_rad=0.1 * i)
              for i in range(20)]
    with FlightRecorder(path, config_json=CONFIG, dbc_text=None, pose_every=1) as rec:
        for s in states:
            rec.log_state(s)
        for d, f in random_frames(50):
            rec.log_frame(d, f)
        rec.log_fault(1, "watchdog", "FEEDBACK_TIMEOUT", "no encoder frame for 20 ms")
        rec.log_event(2, "note", {"k": [1, 2]})
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert set(topics) == set(TOPICS)
        seen: dict[str, list[dict[str, Any]]] = {}
        validators: dict[int, jsonschema.protocols.Validator] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            body = json.loads(message.data)
            if schema.id not in validators:
                raw = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(raw)
                validators[schema.id] = jsonschema.Draft202012Validator(raw)
            validators[schema.id].validate(body)
            seen.setdefault(channel.topic, []).append(body)
    for topic, schema in topics.items():
        assert schema.name == TOPICS[topic]
        _assert_foxglove_parseable(json.loads(schema.data), schema.name)
    assert {"/can/frames", "/state", "/pose", "/reference_pose", "/tf", "/faults", "/events",
            "/recorder/stats"} <= set(seen)
    pose_schema = recorder_schemas()["foxglove.PoseInFrame"]["properties"]
    assert set(pose_schema) == {"timestamp", "frame_id", "pose"}
    assert set(pose_schema["pose"]["properties"]["orientation"]["properties"]) == set("xyzw")
    for s, pose, ref, tf in zip(states, seen["/pose"], seen["/reference_pose"], seen["/tf"]):
        assert pose["frame_id"] == ref["frame_id"] == tf["parent_frame_id"] == "odom"
        assert pose["timestamp"]["sec"] * 10**9 + pose["timestamp"]["nsec"] == s.t_ns
        q = pose["pose"]["orientation"]
        assert (q["x"], q["y"]) == (0.0, 0.0) and math.isclose(math.hypot(q["z"], q["w"]), 1.0)
        assert math.isclose(2 * math.atan2(q["z"], q["w"]), s.theta_rad, abs_tol=1e-12)
        assert (pose["pose"]["position"]["x"], pose["pose"]["position"]["y"]) == (s.x_m, s.y_m)
        rq = ref["pose"]["orientation"]
        assert math.isclose(2 * math.atan2(rq["z"], rq["w"]), s.ref_theta_rad, abs_tol=1e-12)
        assert tf["translation"]["x"] == s.x_m and tf["child_frame_id"] == "base_link"


@settings(max_examples=200, deadline=None)
@given(st.builds(
    CanFrame, arbitration_id=st.integers(0, 0x7FF), data=st.binary(max_size=8),
    timestamp_ns=st.integers(0, 2**63 - 1)), st.sampled_from(["tx", "rx"]))
def test_can_frame_json_matches_shipped_schema(frame: CanFrame, direction: str) -> None:
    body = json.loads(can_frame_json(direction, frame.timestamp_ns, frame))
    CAN_VALIDATOR.validate(body)
    assert bytes.fromhex(body["data"]) == frame.data and body["dlc"] == len(frame.data)


def test_burst_into_tiny_queue_counts_drops(tmp_path: Path) -> None:
    path = tmp_path / "drop.mcap"
    frames = random_frames(20000, seed=3)
    with FlightRecorder(path, config_json=CONFIG, dbc_text=None, queue_size=8) as rec:
        for d, f in frames:
            rec.log_frame(d, f)
    st_ = rec.stats()
    assert st_.dropped["frames"] > 0
    assert st_.written["frames"] + st_.dropped["frames"] == len(frames)
    log = read_log(path)
    assert len(log.frames) == st_.written["frames"]
    assert log.stats is not None and log.stats["dropped"]["frames"] == st_.dropped["frames"]
    # what was kept is in logging order (a subsequence of what was offered)
    it = iter(frames)
    assert all(any(x == (lf.direction, lf.frame) for x in it) for lf in log.frames)


def test_wait_mode_loses_nothing_in_an_offline_burst(tmp_path: Path) -> None:
    path = tmp_path / "wait.mcap"
    frames = random_frames(5000, seed=4)
    with FlightRecorder(path, config_json=CONFIG, dbc_text=None, queue_size=64,
                        on_full="wait") as rec:
        for d, f in frames:
            rec.log_frame(d, f)
    assert rec.stats().dropped["frames"] == 0
    assert [(f.direction, f.frame) for f in read_log(path).frames] == frames


def test_truncated_prefixes_read_cleanly(tmp_path: Path) -> None:
    frames = random_frames(4000, seed=5)
    full = tmp_path / "full.mcap"
    write_log(full, frames, n_states=200, chunk_size=8 * 1024)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    previous = -1
    for length in [0, 3, 8, 20, 100, *range(500, len(data), len(data) // 23), len(data) - 1]:
        cut.write_bytes(data[:length])
        log = read_log(cut)
        assert log.truncated and log.truncation_reason
        assert [(f.direction, f.frame) for f in log.frames] == frames[:len(log.frames)]
        assert len(log.frames) >= previous  # a longer prefix never reads fewer frames
        previous = len(log.frames)
    assert previous > 3500  # almost everything is in complete chunks before the footer


def test_not_an_mcap_file(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello world, not mcap")
    with pytest.raises(SprayHilError, match="not an MCAP flight log"):
        read_log(bad)
    with pytest.raises(SprayHilError, match="cannot open flight log"):
        read_log(tmp_path / "missing.mcap")


CHILD = r"""
import sys, time
from spray_hil.frames import CanFrame
from spray_hil.runtime.recorder import FlightRecorder
from spray_hil.state import example_state
rec = FlightRecorder(sys.argv[1], config_json={"child": True}, dbc_text=None,
                     chunk_size=4096, flush_interval_s=0.05)
i = 0
while True:  # a 1 kHz loop with 5 frames per cycle, until SIGKILLed
    rec.log_frame("tx", CanFrame(0x123, i.to_bytes(4, "little"), timestamp_ns=i + 1))
    if i % 5 == 0:
        rec.log_state(example_state(cycle=i, t_ns=i + 1))
        time.sleep(0.001)
    i += 1
"""


def test_sigkilled_writer_leaves_a_readable_prefix(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)])
    try:
        # Behavioural, not timed: wait until the live file already holds 3000
        # frames on disk, then kill; all of them must survive.
        wait_until(lambda: path.exists() and len(read_log(path).frames) >= 3000, 120,
                 "the child to flush 3000 frames")
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    assert child.returncode == -signal.SIGKILL
    log = read_log(path)
    assert log.truncated
    assert len(log.frames) >= 3000
    assert [int.from_bytes(f.frame.data, "little") for f in log.frames] == list(
        range(len(log.frames)))
    assert log.config == {"child": True}
    assert log.states and all(s.cycle % 5 == 0 for s in log.states)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="/dev/full not available")
def test_disk_full_sets_failed_and_loop_calls_stay_harmless() -> None:
    rec = FlightRecorder("/dev/full", config_json=CONFIG, dbc_text=DBC * 2000)
    for d, f in random_frames(2000):
        rec.log_frame(d, f)
    wait_until(lambda: rec.failed, 30, "the recorder to notice ENOSPC")
    assert rec.failed_reason is not None and "No space left" in rec.failed_reason
    rec.log_state(example_state())  # no-ops now, nothing raises
    rec.log_frame("tx", CanFrame(1, b""))
    rec.log_fault(1, "x", "y", "z")
    rec.log_event(1, "e", {})
    rec.close()
    rec.close()
    assert rec.stats().failed_reason == rec.failed_reason


class QuotaFile(io.RawIOBase):
    """A real file that runs out of space after ``quota`` bytes, like a full disk."""

    def __init__(self, path: Path, quota: int) -> None:
        self._f = path.open("wb")
        self._quota = quota

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        if self._f.tell() + len(b) > self._quota:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._f.write(b)

    def tell(self) -> int:
        return self._f.tell()

    def close(self) -> None:
        self._f.close()
        super().close()


def test_disk_full_mid_run_keeps_what_was_written(tmp_path: Path) -> None:
    path = tmp_path / "quota.mcap"
    sink = QuotaFile(path, quota=60_000)
    frames = random_frames(30000, seed=11)
    rec = FlightRecorder(sink, config_json=CONFIG, dbc_text=None, chunk_size=4096)
    for i, (d, f) in enumerate(frames):
        rec.log_frame(d, f)
        if i % 100 == 0:
            time.sleep(0.0005)  # a loop's pace, so that the writer keeps up until the disk fills
    wait_until(lambda: rec.failed, 30, "the recorder to hit the quota")
    rec.close()
    assert "No space left" in (rec.failed_reason or "")
    sink.close()
    log = read_log(path)
    assert log.truncated and len(log.frames) > 100
    assert [(f.direction, f.frame) for f in log.frames] == frames[:len(log.frames)]


def test_bad_inputs_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot create"):
        FlightRecorder(tmp_path / "no" / "such" / "dir.mcap", config_json={}, dbc_text=None)
    with pytest.raises(ConfigError, match="not JSON-serialisable"):
        FlightRecorder(tmp_path / "a.mcap", config_json={"x": object()}, dbc_text=None)
    with FlightRecorder(tmp_path / "b.mcap", config_json={}, dbc_text=None) as rec:
        with pytest.raises(FrameError, match="direction must be 'tx' or 'rx'"):
            rec.log_frame("up", CanFrame(1, b""))
        rec.log_event(1, "bad", {"obj": object()})  # counted, not fatal
        rec.log_state("not a state")  # type: ignore[arg-type]
        rec.log_event(2, "good", {"ok": True})
    assert rec.stats().encode_errors == 2 and not rec.failed
    log = read_log(tmp_path / "b.mcap")
    assert [e.name for e in log.events] == ["good"]


def test_recorder_is_a_loop_sink_behind_a_fanout(tmp_path: Path) -> None:
    """What the loop and the supervisor hand the sink protocol lands in the MCAP file."""
    from spray_hil.sinks import NullSink, SinkFanout

    path = tmp_path / "sink.mcap"
    frame = CanFrame(arbitration_id=0x181, data=b"\x01\x02", timestamp_ns=2_000_000)
    with FlightRecorder(path, config_json=CONFIG, dbc_text=DBC) as rec:
        sink = SinkFanout(NullSink(), rec)
        sink.log_state(example_state(cycle=3, t_ns=3_000_000))
        sink.log_frame("rx", frame)
        sink.log_fault(4_000_000, "controller", "drive_fault", "left drive reports FAULT (flags 0x01)")
        sink.log_event(5_000_000, "supervisor.safety_stop", {"detail": "left drive reports FAULT"})
    log = read_log(path)
    assert log.states == (example_state(cycle=3, t_ns=3_000_000),)
    assert [(f.direction, f.frame) for f in log.frames] == [("rx", frame)]
    assert [(f.t_ns, f.source, f.code) for f in log.faults] == [(4_000_000, "controller", "drive_fault")]
    assert [e.name for e in log.events] == ["supervisor.safety_stop"]
