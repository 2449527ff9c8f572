"""FlightRecorder + read_log on real MCAP files (round trips, Foxglove schemas, crashes, disk full)."""

from __future__ import annotations

import dataclasses
import errno
import io
import json
import math
import os
import random
import re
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
from spray_hil.runtime.recover import recover
from spray_hil.runtime.rig import wait_until
from spray_hil.schemas import SCHEMA_FILES, load_schema
from spray_hil.state import example_state

CONFIG = {"robot": {"name": "asr-01"}, "loop": {"rate_hz": 1000}}
DBC = 'VERSION ""\n\nBO_ 256 LeftCmd: 8 Controller\n'
CAN_VALIDATOR = jsonschema.Draft7Validator(load_schema("can_frame"))


def strictly_validate(path: Path) -> int:
    """Every message of ``path`` against the schema embedded in the file: strict draft-07, formats on."""
    validators: dict[int, Any] = {}
    n = 0
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            if schema.id not in validators:
                raw = json.loads(schema.data)
                jsonschema.Draft7Validator.check_schema(raw)
                if "$id" in raw:  # ours; Foxglove's own schemas carry none
                    assert re.fullmatch(r"urn:[A-Za-z0-9][A-Za-z0-9-]{0,31}:\S+", raw["$id"])
                validators[schema.id] = jsonschema.Draft7Validator(
                    raw, format_checker=jsonschema.Draft7Validator.FORMAT_CHECKER)
            validators[schema.id].validate(json.loads(message.data))
            n += 1
    return n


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
        log_times: dict[str, list[int]] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            body = json.loads(message.data)
            assert message.publish_time == message.log_time
            seen.setdefault(channel.topic, []).append(body)
            log_times.setdefault(channel.topic, []).append(message.log_time)
    assert strictly_validate(path) > 100
    # one definition per name and version: the file embeds the shipped (and Zenoh-served) schemas
    for short, (title, _) in SCHEMA_FILES.items():
        embedded = next(v for v in topics.values() if v.name == title)
        assert json.loads(embedded.data) == load_schema(short)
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
    for pose, t in zip(seen["/pose"], log_times["/pose"]):  # Foxglove's stamp = the file's clock
        assert pose["timestamp"]["sec"] * 10**9 + pose["timestamp"]["nsec"] == t
    for s, pose, ref, tf in zip(states, seen["/pose"], seen["/reference_pose"], seen["/tf"]):
        assert pose["frame_id"] == ref["frame_id"] == tf["parent_frame_id"] == "odom"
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


def _start_killable(path: Path) -> subprocess.Popen[bytes]:
    # its own session: killpg reaches the controller and its recorder process together
    return subprocess.Popen([sys.executable, "-c", CHILD, str(path)], start_new_session=True)


def _consecutive(log: Any) -> None:
    assert [int.from_bytes(f.frame.data, "little") for f in log.frames] == list(
        range(len(log.frames)))
    assert log.config == {"child": True}
    assert log.states and all(s.cycle % 5 == 0 for s in log.states)


def test_sigkilled_controller_still_gets_a_complete_file(tmp_path: Path) -> None:
    """The recorder process sees its pipe's EOF when the controller dies and finishes the file."""
    path = tmp_path / "killed.mcap"
    child = _start_killable(path)
    try:
        # Behavioural, not timed: wait until the live file already holds 3000 frames on disk.
        wait_until(lambda: path.exists() and len(read_log(path).frames) >= 3000, 120,
                 "the child to flush 3000 frames")
    finally:
        child.send_signal(signal.SIGKILL)  # the controller only, not its recorder process
        child.wait(10)
    assert child.returncode == -signal.SIGKILL
    wait_until(lambda: not read_log(path).truncated, 60, "the recorder process to finish the file")
    log = read_log(path)
    assert len(log.frames) >= 3000 and log.stats is not None and log.stats["final"] is True
    _consecutive(log)
    with path.open("rb") as f:  # the stock indexed reader: summary and indexes are there
        assert sum(1 for _ in make_reader(f).iter_messages()) > 3000


def test_sigkilled_process_group_leaves_a_prefix_that_recovers(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    child = _start_killable(path)
    try:
        wait_until(lambda: path.exists() and len(read_log(path).frames) >= 3000, 120,
                 "the child to flush 3000 frames")
    finally:
        os.killpg(child.pid, signal.SIGKILL)
        child.wait(10)
    log = read_log(path)
    assert log.truncated and len(log.frames) >= 3000
    _consecutive(log)
    with path.open("rb") as f:  # no summary: the stock indexed reader finds nothing (or fails)
        try:
            indexed = sum(1 for _ in make_reader(f).iter_messages())
        except Exception:  # noqa: BLE001 - which error depends on where the file tore
            indexed = 0
    assert indexed == 0
    fixed = tmp_path / "fixed.mcap"
    result = recover(path, fixed)
    assert result.truncated and result.messages >= len(log.frames) + len(log.states)
    with fixed.open("rb") as f:
        frames = [m for _, c, m in make_reader(f).iter_messages() if c.topic == "/can/frames"]
    assert [int.from_bytes(bytes.fromhex(json.loads(m.data)["data"]), "little") for m in frames] == \
        list(range(len(frames)))
    assert len(frames) >= len(log.frames)
    again = read_log(fixed)
    assert not again.truncated and again.config == {"child": True}
    assert again.metadata["spray_hil.recovered"]["truncated"] == "true"


def test_recover_reads_every_prefix_to_its_last_complete_message(tmp_path: Path) -> None:
    frames = random_frames(4000, seed=5)
    full = tmp_path / "full.mcap"
    write_log(full, frames, n_states=200, chunk_size=8 * 1024)
    data = full.read_bytes()
    cut, fixed = tmp_path / "cut.mcap", tmp_path / "fixed.mcap"
    previous = -1
    for length in [8, 100, *range(500, len(data), len(data) // 17), len(data) - 1, len(data)]:
        cut.write_bytes(data[:length])
        result = recover(cut, fixed)
        with fixed.open("rb") as f:
            got = [(c.topic, m.data) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
        assert len(got) == result.messages >= previous
        # at least what the stream reader gets from complete chunks, and a torn chunk adds more
        assert sum(1 for t, _ in got if t == "/can/frames") >= len(read_log(cut).frames)
        kept = [json.loads(d) for t, d in got if t == "/can/frames"]
        assert [bytes.fromhex(k["data"]) for k in kept] == [f.data for _, f in frames[:len(kept)]]
        previous = result.messages
    assert not recover(full, fixed).truncated
    with pytest.raises(SprayHilError, match="not an MCAP file"):
        (tmp_path / "x").write_bytes(b"nope")
        recover(tmp_path / "x", fixed)


def _log_times(path: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            assert message.publish_time == message.log_time
            out.setdefault(channel.topic, []).append(message.log_time)
    return out


def _chunks_disjoint(path: Path) -> int:
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    spans = sorted((c.message_start_time, c.message_end_time) for c in summary.chunk_indexes)
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:])), spans
    return len(spans)


def test_lockstep_stamps_every_topic_with_start_plus_cycle_time(tmp_path: Path) -> None:
    path = tmp_path / "lock.mcap"
    start = 1_700_000_000_000_000_000
    with FlightRecorder(path, config_json=CONFIG, dbc_text=DBC, time_mode="lockstep",
                        start_unix_ns=start, chunk_size=4096, pose_every=1) as rec:
        for k in range(300):
            rec.log_frame("tx", CanFrame(0x80, b"", timestamp_ns=123 + k))  # the bus's own clock
            rec.log_frame("rx", CanFrame(0x181, bytes([k % 256]), timestamp_ns=456 + k))
            if k == 150:
                rec.log_fault(999, "controller", "x", "y")  # a monotonic payload time
            rec.log_state(example_state(cycle=k, t_ns=k * 2_000_000))
    times = _log_times(path)
    assert times["/can/frames"] == [start + k * 2_000_000 for k in range(300) for _ in (0, 1)]
    assert times["/state"] == times["/pose"] == times["/tf"] == [start + k * 2_000_000 for k in range(300)]
    assert times["/faults"] == [start + 150 * 2_000_000]
    assert all(start <= t <= start + 299 * 2_000_000 for t in times["/recorder/stats"])
    meta = read_log(path).metadata["spray_hil.time"]
    assert meta["time_mode"] == "lockstep" and int(meta["start_unix_ns"]) == start
    assert [f.frame.timestamp_ns for f in read_log(path).frames][:2] == [123, 456]  # payload kept
    assert _chunks_disjoint(path) > 3
    assert strictly_validate(path) > 1000


def test_realtime_stamps_every_topic_with_wall_clock(tmp_path: Path) -> None:
    path = tmp_path / "rt.mcap"
    before = time.time_ns()
    with FlightRecorder(path, config_json=CONFIG, dbc_text=DBC, chunk_size=4096) as rec:
        for k in range(300):
            rec.log_frame("rx", CanFrame(0x181, b"\x01", timestamp_ns=5 + k))
            rec.log_state(example_state(cycle=k, t_ns=k * 1_000_000))  # loop time from 0
            if k == 7:
                rec.log_event(42, "note", {})
    after = time.time_ns()
    times = _log_times(path)
    every = sorted(t for ts in times.values() for t in ts)
    assert before <= every[0] and every[-1] <= after
    assert set(times) >= {"/can/frames", "/state", "/events", "/recorder/stats"}
    assert read_log(path).metadata["spray_hil.time"]["time_mode"] == "realtime"
    assert [s.t_ns for s in read_log(path).states] == [k * 1_000_000 for k in range(300)]
    assert _chunks_disjoint(path) > 3


def test_recorder_process_is_a_separate_process_and_drops_are_counted_when_it_lags(
        tmp_path: Path) -> None:
    path = tmp_path / "proc.mcap"
    with FlightRecorder(path, config_json=CONFIG, dbc_text=None, queue_size=16) as rec:
        assert rec._proc is not None and rec._proc.pid != os.getpid()
        for k in range(5000):  # a burst far faster than any JSON encoder: the pipe fills
            for d, f in random_frames(5, seed=k):
                rec.log_frame(d, f)
            rec.log_state(example_state(cycle=k, t_ns=k))
    st_ = rec.stats()
    assert st_.dropped["states"] > 0 and st_.written["states"] + st_.dropped["states"] == 5000
    log = read_log(path)
    assert len(log.states) == st_.written["states"]
    assert log.stats is not None and log.stats["dropped"] == st_.dropped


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


def test_raw_frames_in_batches_are_logged_as_log_frame_logs_them(tmp_path: Path) -> None:
    """log_raw_frames (a driver's batch of RawFrame tuples) gives the frames log_frame gives, in order;
    a frame classical CAN cannot carry is an encode error, not a record."""
    from spray_hil.frames import CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG

    # error frames aside: SocketCAN's error frames carry an error class, not an extended id
    frames = [(d, f) for d, f in random_frames(400, seed=11) if not f.is_error_frame]

    def raw(frame: CanFrame) -> tuple[int, int, int, bytes]:
        flags = ((CAN_EFF_FLAG if frame.is_extended_id else 0) | (CAN_RTR_FLAG if frame.is_remote_frame else 0)
                 | (CAN_ERR_FLAG if frame.is_error_frame else 0))
        return (frame.arbitration_id | flags, len(frame.data), 123, frame.data.ljust(8, b"\xaa"))

    path = tmp_path / "raw.mcap"
    with FlightRecorder(path, config_json=CONFIG, dbc_text=None) as rec:
        for start in range(0, len(frames), 5):
            group = frames[start:start + 5]
            direction, stamp = group[0][0], group[0][1].timestamp_ns
            batch = [raw(f) for d, f in group if d == direction]
            rec.log_raw_frames(direction, stamp, batch)
        rec.log_raw_frames("rx", 7_000_000, [(0x123, 9, 0, bytes(8)), (0x800, 2, 0, bytes(8))])  # dlc 9; 12-bit id
        with pytest.raises(FrameError, match="direction"):
            rec.log_raw_frames("sideways", 1, [])
    expected = []
    for start in range(0, len(frames), 5):
        group = frames[start:start + 5]
        direction, stamp = group[0][0], group[0][1].timestamp_ns
        expected += [(direction, CanFrame.from_raw(raw(f)[0], raw(f)[1], raw(f)[3], stamp))
                     for d, f in group if d == direction]
    log = read_log(path)
    assert [(f.direction, f.frame) for f in log.frames] == expected
    assert log.stats is not None and log.stats["encode_errors"] == 2
