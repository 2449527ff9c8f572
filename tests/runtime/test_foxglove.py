"""The live Foxglove view end to end: a foxglove.websocket.v1 client sees the channels, subscribes
and decodes the messages; the same topics and schemas as the flight record; the shipped layout."""

from __future__ import annotations

import dataclasses
import json
import socket
import threading
import time
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from mcap.reader import make_reader

pytest.importorskip("foxglove", reason="the optional extra spray-hil[foxglove] is not installed")
pytest.importorskip("websockets", reason="websockets (a test dependency) is not installed")

from foxglove_ws import SUBPROTOCOLS, FoxgloveClient  # noqa: E402

from spray_hil.errors import ConfigError  # noqa: E402
from spray_hil.runtime.foxglove import LIVE_TOPICS, FoxgloveSettings, FoxgloveSink  # noqa: E402
from spray_hil.runtime.foxglove_layout import REFERENCE_PATH, ROBOT_PATH, layout_json  # noqa: E402
from spray_hil.runtime.recorder import FlightRecorder  # noqa: E402
from spray_hil.runtime.record_messages import TOPICS, recorder_schemas  # noqa: E402
from spray_hil.state import example_state, to_json_bytes  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
LAYOUT = REPO / "configs" / "foxglove" / "spray-hil.json"
START_UNIX_NS = 1_750_000_000_000_000_000
PERIOD_NS = 2_000_000  # a 500 Hz loop


def sink(**kw: Any) -> FoxgloveSink:
    settings = FoxgloveSettings(**{"port": 0, "rate_hz": kw.pop("rate_hz", 50.0), **kw.pop("settings", {})})
    return FoxgloveSink(settings, "asr-01", 500.0, **kw)


def state_at(cycle: int) -> Any:
    return dataclasses.replace(example_state(cycle=cycle, t_ns=cycle * PERIOD_NS), x_m=0.001 * cycle)


def feed(fox: FoxgloveSink, done: Any, what: str) -> int:
    """Log cycles at ~1 kHz wall rate until ``done()``; return the number of cycles."""
    deadline = time.monotonic() + 60.0
    cycle = 0
    while not done():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        fox.log_state(state_at(cycle))
        cycle += 1
        time.sleep(0.001)
    return cycle


def strict_validator(schema: dict[str, Any]) -> jsonschema.Draft7Validator:
    jsonschema.Draft7Validator.check_schema(schema)
    return jsonschema.Draft7Validator(schema, format_checker=jsonschema.Draft7Validator.FORMAT_CHECKER)


def test_client_sees_channels_subscribes_and_decodes_messages() -> None:
    with sink(time_mode="lockstep", start_unix_ns=START_UNIX_NS) as fox:
        assert fox.url.startswith("ws://127.0.0.1:")
        with FoxgloveClient(fox.url) as client:
            assert client.subprotocol in SUBPROTOCOLS
            client.pump(lambda: set(client.by_topic()) >= set(LIVE_TOPICS), 30, "the advertised channels")
            channels = client.by_topic()
            assert set(channels) == set(LIVE_TOPICS)
            schemas = recorder_schemas()
            for topic, channel in channels.items():
                # what the MCAP file registers for the topic: same name, same JSON Schema
                assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
                assert channel["schemaName"] == TOPICS[topic]
                assert json.loads(channel["schema"]) == schemas[TOPICS[topic]]
            client.subscribe(list(LIVE_TOPICS))
            stop = threading.Event()
            fed: list[int] = []
            feeder = threading.Thread(target=lambda: fed.append(feed(fox, stop.is_set, "the client")))
            feeder.start()
            try:
                client.pump(lambda: all(len(client.messages(t)) >= 5 for t in LIVE_TOPICS[:4]), 60,
                            "five messages on every state topic")
                fox.log_fault(123, "left_drive", "OVERCURRENT", "9.1 A for 5 ms")
                client.pump(lambda: client.messages("/faults"), 30, "the fault")
            finally:
                stop.set()
                feeder.join()
    validators = {t: strict_validator(json.loads(c["schema"])) for t, c in channels.items()}
    for message in client.inbox:
        validators[message.topic].validate(message.json())
    states = [m.json() for m in client.messages("/state")]
    cycles = [s["cycle"] for s in states]
    assert cycles == sorted(cycles) and all(c % 10 == 0 for c in cycles)  # 500 Hz decimated to 50 Hz
    for message in client.messages("/state"):
        state = state_at(message.json()["cycle"])
        assert message.payload == to_json_bytes(state)  # the record's JSON, byte for byte
        assert message.log_time_ns == START_UNIX_NS + state.t_ns  # the lockstep file's clock
    pose = client.messages("/pose")[-1].json()
    stamp = pose["timestamp"]["sec"] * 1_000_000_000 + pose["timestamp"]["nsec"]
    assert stamp == client.messages("/pose")[-1].log_time_ns and pose["frame_id"] == "odom"
    tf = client.messages("/tf")[-1].json()
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("odom", "base_link")
    fault = client.messages("/faults")[0]
    assert fault.json()["code"] == "OVERCURRENT" and fault.json()["t_ns"] == 123
    assert fox.stats().errors == 0 and fox.stats().faults_published == 1


def test_realtime_log_times_are_the_wall_clock() -> None:
    clock = [1_800_000_000_000_000_000]

    def wall() -> int:
        clock[0] += 1000
        return clock[0]

    with sink(rate_hz=500.0, wall_clock_ns=wall) as fox, FoxgloveClient(fox.url) as client:
        client.pump(lambda: "/state" in client.by_topic(), 30, "the /state channel")
        client.subscribe(["/state"])
        time.sleep(0.2)  # the subscription reaches the server's channel
        stop = threading.Event()
        threading.Thread(target=lambda: feed(fox, stop.is_set, "the client"), daemon=True).start()
        try:
            client.pump(lambda: len(client.messages("/state")) >= 3, 60, "three states")
        finally:
            stop.set()
    times = [m.log_time_ns for m in client.messages("/state")]
    assert all(t > 1_800_000_000_000_000_000 for t in times) and times == sorted(times)


def test_without_a_client_nothing_is_encoded_and_the_loop_never_waits() -> None:
    with sink(rate_hz=500.0, settings={"queue_size": 4}) as fox:
        state = example_state()
        for _ in range(20_000):
            fox.log_state(state)  # far faster than the background thread drains
    stats = fox.stats()
    assert stats.offered == 20_000 and stats.published == 0 and stats.errors == 0
    assert stats.dropped <= stats.offered
    fox.close()  # twice is safe


def test_port_in_use_is_a_one_line_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ConfigError, match=f"cannot serve on 127.0.0.1:{port}") as info:
            sink(settings={"port": port})
    assert "\n" not in str(info.value)


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="port"):
        FoxgloveSettings(port=70000)
    with pytest.raises(ValueError, match="extra"):
        FoxgloveSettings(bogus=1)  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match="time_mode"):
        FoxgloveSink(FoxgloveSettings(port=0), "asr-01", 500.0, time_mode="sometimes")


# ------------------------------------------------------------------ the layout

def _walk(node: Any) -> Any:
    if isinstance(node, dict):
        yield node
        for value in node.values():
            yield from _walk(value)
    elif isinstance(node, list):
        for value in node:
            yield from _walk(value)


def _message_paths(layout: dict[str, Any]) -> set[str]:
    paths = set()
    for node in _walk(layout["content"]):
        for key in ("value", "xValuePath", "topicPath"):
            if isinstance(node.get(key), str) and node[key].startswith("/"):
                paths.add(node[key])
    return paths


def _resolve(schema: dict[str, Any], fields: list[str]) -> dict[str, Any]:
    for name in fields:
        assert name in schema.get("properties", {}), f"no field {name!r} in {schema.get('title')}"
        schema = schema["properties"][name]
    return schema


def test_shipped_layout_is_the_generated_one_and_every_path_resolves() -> None:
    assert LAYOUT.read_text() == layout_json(), "regenerate: python -m spray_hil.runtime.foxglove_layout"
    layout = json.loads(LAYOUT.read_text())
    schemas = recorder_schemas()
    paths = _message_paths(layout)
    assert {"/state.left.voltage_v", "/state.right.current_a", "/state.err_y_m", "/faults"} <= paths
    for path in paths:
        topic, *fields = path.split(".")
        assert topic in LIVE_TOPICS, path
        leaf = _resolve(schemas[TOPICS[topic]], fields)
        if fields and "panelType" not in leaf:
            assert leaf.get("type") in ("number", "integer", "string", "boolean"), path
    three_d = next(n for n in _walk(layout["content"]) if n.get("panelType") == "ThreeDee")
    scripts = {s["sourceCode"].split('export const output = "')[1].split('"')[0]: s["sourceCode"]
               for s in layout["userScripts"].values()}
    assert set(scripts) == {ROBOT_PATH, REFERENCE_PATH}
    assert 'inputs = ["/pose"]' in scripts[ROBOT_PATH] and 'inputs = ["/reference_pose"]' in scripts[REFERENCE_PATH]
    assert set(three_d["config"]["topics"]) == {"/pose", "/reference_pose", ROBOT_PATH, REFERENCE_PATH}
    assert three_d["config"]["followTf"] == "odom"


@pytest.mark.processes  # the flight recorder runs in its own process
def test_a_recorded_file_and_the_live_stream_carry_the_same_channels(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    with FlightRecorder(log, config_json={"test": True}, dbc_text=None, time_mode="lockstep",
                        start_unix_ns=START_UNIX_NS, pose_every=1) as rec:
        for cycle in range(20):
            rec.log_state(example_state(cycle=cycle, t_ns=cycle * PERIOD_NS))
        rec.log_fault(5, "controller", "feedback_timeout", "feedback missing for 10 cycles")
        rec.log_state(example_state(cycle=20, t_ns=20 * PERIOD_NS))
    with log.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        recorded = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        counts = {topic: 0 for topic in recorded}
        for _, channel, message in reader.iter_messages():
            counts[channel.topic] += 1
    with sink() as fox, FoxgloveClient(fox.url) as client:
        client.pump(lambda: set(client.by_topic()) >= set(LIVE_TOPICS), 30, "the advertised channels")
        live = client.by_topic()
    for topic in LIVE_TOPICS:
        assert recorded[topic].name == live[topic]["schemaName"], topic
        assert json.loads(recorded[topic].data) == json.loads(live[topic]["schema"]), topic
        assert counts[topic] > 0, topic  # the layout's topics all have data in the file
    # the layout uses only topics that both the file and the live stream carry
    layout = json.loads(LAYOUT.read_text())
    assert {p.split(".")[0] for p in _message_paths(layout)} <= set(LIVE_TOPICS) & set(recorded)


def test_sink_through_the_fanout_like_the_loop() -> None:
    from spray_hil.frames import CanFrame
    from spray_hil.sinks import SinkFanout

    with sink(rate_hz=500.0) as fox:
        fan = SinkFanout(fox)
        fan.log_frame("tx", CanFrame(arbitration_id=0x101, data=b"\x00"))
        fan.log_event(1, "supervisor.running", {"detail": ""})
        for cycle in range(3):
            fan.log_state(dataclasses.replace(example_state(), cycle=cycle))
        fan.log_fault(7, "controller", "stall", "25 ms")
    assert fox.stats().offered == 3 and fox.stats().faults_offered == 1


@pytest.mark.processes
def test_run_serves_foxglove_on_loopback_during_a_real_hil_run(tmp_path: Path) -> None:
    """``spray-hil run --foxglove PORT`` (hub, virtual drives, controller as processes, lockstep)."""
    from spray_hil.runtime.rig import config_with_hil, free_port, hub_and_drives, start_controller

    cfg = config_with_hil("asr", {"loop": {"time_mode": "lockstep"}, "telemetry": {"enabled": False}}, tmp_path)
    port = free_port()
    with hub_and_drives("lockstep", ["--config", str(cfg)]) as (_, _, bus_port):
        with start_controller(bus_port, "lockstep", "--duration", "600", "--no-log", "--foxglove", str(port),
                              config=cfg) as ctrl:
            ctrl.wait_line(f"Foxglove live view on ws://127.0.0.1:{port}", 60)
            with FoxgloveClient(f"ws://127.0.0.1:{port}") as client:
                client.pump(lambda: set(client.by_topic()) >= set(LIVE_TOPICS), 30, "the channels")
                client.subscribe(["/state", "/pose", "/tf"])
                client.pump(lambda: all(len(client.messages(t)) >= 3 for t in ("/state", "/pose", "/tf")), 60,
                            "states, poses and transforms from the running controller")
            run = ctrl.stop()
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["fault"] == "" and summary["stopped_by"] == "SIGTERM"
    assert summary["foxglove_url"] == f"ws://127.0.0.1:{port}" and summary["foxglove"]["errors"] == 0
    states = [m.json() for m in client.messages("/state")]
    assert {s["robot"] for s in states} == {"asr-01"} and states[-1]["cycle"] > states[0]["cycle"]
    validator = strict_validator(recorder_schemas()["spray_hil.LoopState"])
    for state in states:
        validator.validate(state)
