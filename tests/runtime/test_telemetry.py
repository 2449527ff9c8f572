"""TelemetryPublisher over real Zenoh sessions on loopback, subscribers in other processes."""

from __future__ import annotations

import io
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import pydantic
import pytest
import zenoh

from spray_hil.errors import ConfigError
from spray_hil.cli import telemetry as telemetry_cli
from spray_hil.runtime.rig import wait_until
from spray_hil.runtime.telemetry import (
    TelemetryConfig,
    TelemetryPublisher,
    validate_robot_name,
    zenoh_config,
)
from spray_hil.schemas import load_schema
from spray_hil.state import example_state, fault_from_json_dict, from_json_dict

REPO = Path(__file__).resolve().parents[2]
CLI = [sys.executable, "-m", "spray_hil.cli.telemetry"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def publisher(endpoint: str, **kw: Any) -> TelemetryPublisher:
    cfg = TelemetryConfig(listen=(endpoint,), **{"rate_hz": 1000.0, **kw})
    return TelemetryPublisher(cfg, "asr-01", loop_rate_hz=1000.0)


def offer_until(pub: TelemetryPublisher, done: Any, what: str, first_cycle: int = 0,
                **state: Any) -> None:
    """Offer states at ~200 Hz until ``done()``; fail after 60 s."""
    deadline = time.monotonic() + 60.0
    cycle = first_cycle
    while not done():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        pub.offer(example_state(cycle=cycle, **state))
        cycle += 1
        time.sleep(0.005)


def read_lines(proc: subprocess.Popen[str]) -> list[str]:
    """Collect the process's stdout lines in a background thread."""
    lines: list[str] = []
    assert proc.stdout is not None
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()  # type: ignore[arg-type]
    return lines


def cli(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO)


def test_subscriber_process_receives_states_that_validate(endpoint: str) -> None:
    with publisher(endpoint) as pub:
        proc = cli("--json", "--count", "25", "--connect", endpoint, "--timeout", "60")
        try:
            offer_until(pub, lambda: proc.poll() is not None, "the subscriber to get 25 states")
        finally:
            proc.kill()
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        schema_proc = cli("--query", "schema", "--connect", endpoint, "--robot", "asr-01")
        schema_out, schema_err = schema_proc.communicate(timeout=60)
        assert schema_proc.returncode == 0, schema_err
    published = {json.loads(line)["key"]: json.loads(line)["value"]
                 for line in schema_out.splitlines()}
    assert set(published) == {f"spray_hil/asr-01/schema/{n}"
                              for n in ("loop_state", "fault_event", "can_frame")}
    schema = published["spray_hil/asr-01/schema/loop_state"]
    assert schema == load_schema("loop_state")
    lines = out.splitlines()
    assert len(lines) == 25
    validator = jsonschema.Draft202012Validator(schema)
    cycles = []
    for line in lines:
        message = json.loads(line)
        validator.validate(message)
        state = from_json_dict(message)
        assert state.robot == "asr-01"
        cycles.append(state.cycle)
    assert cycles == sorted(cycles) and len(set(cycles)) == 25  # in order, no duplicates


def test_status_and_config_queryables_answer(endpoint: str) -> None:
    with publisher(endpoint) as pub:
        for cycle in range(10):
            pub.offer(example_state(cycle=cycle))
        proc = cli("--query", "config", "--connect", endpoint)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        assert "no run configuration" in json.loads(out.splitlines()[0])["error"]
        pub.set_config({"robot": {"name": "asr-01"}, "loop": {"rate_hz": 1000}})
        proc = cli("--query", "config", "--connect", endpoint)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        assert json.loads(out)["value"] == {"robot": {"name": "asr-01"}, "loop": {"rate_hz": 1000}}
        proc = cli("--query", "status", "--connect", endpoint)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
    reply = json.loads(out)
    assert reply["key"] == "spray_hil/asr-01/status"
    status = reply["value"]
    assert status["robot"] == "asr-01" and status["latest"]["cycle"] == 9
    assert status["uptime_ns"] > 0 and status["stats"]["offered"] == 10


@pytest.fixture
def local_subscriber(endpoint: str) -> Iterator[tuple[zenoh.Session, list[bytes], list[bytes]]]:
    """A second, real Zenoh session in this process connected over TCP."""
    session = zenoh.open(zenoh_config(connect=(endpoint,)))
    states: list[bytes] = []
    faults: list[bytes] = []
    session.declare_subscriber("spray_hil/*/state", lambda s: states.append(s.payload.to_bytes()))
    session.declare_subscriber("spray_hil/*/fault", lambda s: faults.append(s.payload.to_bytes()))
    yield session, states, faults
    session.close()


def test_decimation_and_fault_lane(endpoint: str, local_subscriber: Any) -> None:
    _, states, faults = local_subscriber
    cfg = TelemetryConfig(listen=(endpoint,), rate_hz=100.0)
    with TelemetryPublisher(cfg, "asr-01", loop_rate_hz=1000.0) as pub:
        assert pub.keys.state == "spray_hil/asr-01/state"
        # wait until the link is up (probe states), then start a clean batch
        offer_until(pub, lambda: states, "the local subscriber to connect", first_cycle=10**6)
        wait_until(lambda: pub.stats().published == pub.stats().offered, 30, "probe drain")
        time.sleep(0.1)
        states.clear()
        before = pub.stats().offered
        for cycle in range(200):
            pub.offer(example_state(cycle=cycle))
        pub.offer_fault(123, "left_drive", "OVERCURRENT", "9.1 A for 5 ms")
        wait_until(lambda: pub.stats().offered - before == 20 and len(states) >= 20 and faults, 30,
                   "decimated states and the fault")
    assert pub.stats().decimation == 10
    cycles = [from_json_dict(json.loads(b)).cycle for b in states]
    assert len(cycles) == 20 and cycles[0] < 10
    assert all(b - a == 10 for a, b in zip(cycles, cycles[1:]))  # every 10th of 1 kHz
    event = json.loads(faults[0])
    jsonschema.validate(event, load_schema("fault_event"))
    assert fault_from_json_dict(event).code == "OVERCURRENT"
    assert pub.stats().faults_published == 1


class WakeCounter:
    """Counts the loop's wake-ups of the publishing thread (its event's ``set``), passing them on."""

    def __init__(self, event: threading.Event) -> None:
        self.sets = 0
        self._set = event.set
        event.set = self  # type: ignore[method-assign]

    def __call__(self) -> None:
        self.sets += 1
        self._set()


@pytest.mark.parametrize(("max_delay_s", "per_wake"), [(0.0, 1), (0.06, 3), (0.1, 5)])
def test_the_loop_wakes_the_publisher_once_a_batch_and_every_sample_arrives_stamped(
        endpoint: str, local_subscriber: Any, max_delay_s: float, per_wake: int) -> None:
    _, states, faults = local_subscriber
    cfg = TelemetryConfig(listen=(endpoint,), rate_hz=50.0, max_delay_s=max_delay_s)
    with TelemetryPublisher(cfg, "asr-01", loop_rate_hz=50.0) as pub:
        offer_until(pub, lambda: states, "the local subscriber to connect", first_cycle=10**6)
        wait_until(lambda: pub.stats().published == pub.stats().offered, 30, "probe drain")
        time.sleep(0.1)
        states.clear()
        wake = WakeCounter(pub._wake)
        before = pub.stats().offered
        for cycle in range(30):
            pub.offer(example_state(cycle=cycle))
        wait_until(lambda: len(states) >= 30, 30, "all 30 states")
        assert pub.stats().offered - before == 30
        assert wake.sets == 30 // per_wake  # one wake-up per batch, not per sample
        pub.offer_fault(123, "left_drive", "OVERCURRENT", "9.1 A for 5 ms")
        assert wake.sets == 30 // per_wake + 1  # a fault wakes it at once
        wait_until(lambda: faults, 30, "the fault")
    assert [from_json_dict(json.loads(b)).cycle for b in states] == list(range(30))


def test_publisher_is_a_loop_sink_states_and_faults_published(endpoint: str, local_subscriber: Any) -> None:
    """Through the sink protocol: states and faults go out, frames and events are not streamed."""
    from spray_hil.frames import CanFrame
    from spray_hil.sinks import SinkFanout

    _, states, faults = local_subscriber
    cfg = TelemetryConfig(listen=(endpoint,), rate_hz=1000.0)
    with TelemetryPublisher(cfg, "asr-01", loop_rate_hz=1000.0) as pub:
        sink = SinkFanout(pub)
        offer_until(pub, lambda: states, "the local subscriber to connect", first_cycle=10**6)
        wait_until(lambda: pub.stats().published == pub.stats().offered, 10.0, "probe drain")
        before = pub.stats().offered
        sink.log_frame("tx", CanFrame(arbitration_id=0x101, data=b"\x00"))
        sink.log_event(1, "supervisor.running", {"detail": ""})
        sink.log_state(example_state(cycle=42))
        sink.log_fault(7, "controller", "feedback_timeout", "feedback missing for 10 cycles")
        wait_until(lambda: any(from_json_dict(json.loads(b)).cycle == 42 for b in states) and faults,
                   10.0, "the state and the fault sent through the sink")
        assert pub.stats().offered == before + 1  # the frame and the event offered nothing
    assert fault_from_json_dict(json.loads(faults[-1])).code == "feedback_timeout"
    assert pub.stats().faults_offered == 1


def test_offer_without_subscriber_never_blocks_and_counts_drops(endpoint: str) -> None:
    with publisher(endpoint, queue_size=4) as pub:
        n = 50_000
        state = example_state()
        for _ in range(n):
            pub.offer(state)  # a burst far faster than the background thread drains
        assert pub.stats().offered == n
    final = pub.stats()
    assert final.dropped > 0
    assert final.published + final.dropped + final.errors == n


def test_stuck_subscriber_does_not_block_the_publisher(endpoint: str) -> None:
    with publisher(endpoint, queue_size=16) as pub:
        proc = cli("--json", "--connect", endpoint, "--timeout", "120")
        lines = read_lines(proc)
        try:
            offer_until(pub, lambda: lines, "the subscriber's first state")
            proc.send_signal(signal.SIGSTOP)  # it reads nothing now: its TCP window fills up
            big = example_state(robot="x" * 60_000)  # ~60 kB per sample fills buffers fast
            offered_before = pub.stats().offered
            for i in range(3000):
                pub.offer(big)
                if i % 50 == 0:
                    time.sleep(0.001)
            assert pub.stats().offered - offered_before == 3000
            # The background thread keeps going, so every offered sample ends up
            # published or dropped.
            wait_until(lambda: (lambda s: s.published + s.dropped + s.errors == s.offered)(
                pub.stats()), 60, "the publisher thread to drain despite the stuck subscriber")
            proc.send_signal(signal.SIGCONT)
            # ... and once the subscriber recovers it sees live states again.
            offer_until(pub, lambda: json.loads(lines[-1])["cycle"] >= 10**7,
                        "a fresh state at the recovered subscriber", first_cycle=10**7)
        finally:
            proc.send_signal(signal.SIGCONT)
            proc.kill()
            proc.wait(10)
    assert pub.stats().published > 0


def test_cli_exits_cleanly_on_ctrl_c(endpoint: str) -> None:
    with publisher(endpoint) as pub:
        proc = cli("--json", "--connect", endpoint)
        lines = read_lines(proc)
        offer_until(pub, lambda: lines, "the subscriber's first state")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == telemetry_cli.EXIT_INTERRUPTED
    assert "Traceback" not in err


def test_cli_times_out_with_a_clear_message(endpoint: str) -> None:
    proc = cli("--json", "--connect", endpoint, "--timeout", "1")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == telemetry_cli.EXIT_TIMEOUT
    assert out == "" and "no state on spray_hil/*/state for 1 s" in err


def test_cli_table_mode_renders_live_state(endpoint: str) -> None:
    out, err = io.StringIO(), io.StringIO()
    with publisher(endpoint) as pub:
        result: list[int] = []
        t = threading.Thread(target=lambda: result.append(telemetry_cli.main(
            ["--connect", endpoint, "--count", "3", "--timeout", "60"], out=out, err=err)))
        t.start()
        offer_until(pub, lambda: not t.is_alive(), "the table view to show 3 states")
    assert result == [0], err.getvalue()
    text = out.getvalue()
    assert "asr-01" in text and "position error" in text and "straight_line" in text


def test_cli_rejects_bad_arguments() -> None:
    err = io.StringIO()
    assert telemetry_cli.main(["--robot", "a/b"], out=io.StringIO(), err=err) == 1
    assert "robot name 'a/b'" in err.getvalue()
    err = io.StringIO()
    assert telemetry_cli.main(["--zenoh-config", "/nonexistent.json5"], err=err) == 1
    assert "does not exist" in err.getvalue()


@pytest.mark.parametrize("name", ["", "a/b", "*", "robot one", "$x", "r#1", "x" * 65])
def test_robot_names_must_be_key_expression_safe(name: str) -> None:
    with pytest.raises(ConfigError, match="robot name"):
        validate_robot_name(name)
    with pytest.raises(ConfigError):
        TelemetryPublisher(TelemetryConfig(enabled=False), name, 1000.0)


def test_config_validation() -> None:
    with pytest.raises(pydantic.ValidationError, match="extra"):
        TelemetryConfig(bogus=1)  # type: ignore[call-arg]
    with pytest.raises(pydantic.ValidationError, match="proto/address"):
        TelemetryConfig(listen=("127.0.0.1:7447",))
    with pytest.raises(pydantic.ValidationError, match="connect endpoint"):
        TelemetryConfig(mode="client")
    with pytest.raises(pydantic.ValidationError, match="key_prefix"):
        TelemetryConfig(key_prefix="a/*")
    with pytest.raises(pydantic.ValidationError, match="max_delay_s"):
        TelemetryConfig(max_delay_s=-0.1)
    with pytest.raises(ConfigError, match="loop_rate_hz"):
        TelemetryPublisher(TelemetryConfig(enabled=False), "asr-01", 0.0)


def test_disabled_publisher_opens_nothing_and_offer_is_a_no_op() -> None:
    with TelemetryPublisher(TelemetryConfig(enabled=False), "asr-01", 1000.0) as pub:
        for cycle in range(100):
            pub.offer(example_state(cycle=cycle))
        pub.offer_fault(1, "a", "b", "c")
        assert pub.stats().offered == 0 and pub.stats().published == 0
    pub.close()


def test_port_in_use_is_a_clear_error(endpoint: str) -> None:
    with publisher(endpoint):
        with pytest.raises(ConfigError, match="cannot open Zenoh session"):
            publisher(endpoint)


def test_built_and_shipped_configs_are_loopback_without_multicast(tmp_path: Path) -> None:
    built = zenoh_config(mode="peer", listen=("tcp/127.0.0.1:7447",), connect=())
    assert json.loads(built.get_json("scouting/multicast/enabled")) is False
    assert json.loads(built.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    # an empty listen list is explicit (Zenoh's peer default listens on all interfaces)
    sub = zenoh_config(connect=("tcp/127.0.0.1:7447",))
    assert json.loads(sub.get_json("listen/endpoints")) == []
    for name in ("controller.json5", "subscriber.json5"):
        shipped = zenoh.Config.from_file(str(REPO / "configs" / "zenoh" / name))
        assert json.loads(shipped.get_json("scouting/multicast/enabled")) is False
        endpoints = (json.loads(shipped.get_json("listen/endpoints"))
                     + json.loads(shipped.get_json("connect/endpoints")))
        assert endpoints and all(e.startswith("tcp/127.0.0.1:") for e in endpoints)
    own = tmp_path / "mine.json5"
    own.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:1"] }, '
                   'scouting: { multicast: { enabled: false } } }')
    loaded = zenoh_config(config_file=own)  # used as is
    assert json.loads(loaded.get_json("mode")) == "client"
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ConfigError, match="bad.json5"):
        zenoh_config(config_file=bad)


def test_subscribe_example_script_prints_states(endpoint: str) -> None:
    with publisher(endpoint) as pub:
        proc = subprocess.Popen([sys.executable, str(REPO / "tools" / "subscribe_example.py"),
                                 endpoint], stdout=subprocess.PIPE, text=True)
        lines = read_lines(proc)
        try:
            offer_until(pub, lambda: any(ln.startswith("asr-01 t=") for ln in lines),
                        "the example's first line", t_ns=2_000_000_000)
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(10)
    line = next(line for line in lines if line.startswith("asr-01 t="))
    assert "t=    2.000 s" in line and "error=0.0224 m" in line
    assert proc.returncode == 0  # Ctrl-C exits cleanly


def test_samples_carry_the_wall_clock_time_the_loop_handed_them_over(endpoint: str) -> None:
    """Zenoh timestamps: Unix ns at offer(), so a subscriber measures loop -> subscriber latency."""
    from spray_hil.runtime.telemetry import sample_unix_ns

    stamps: list[tuple[str, int | None]] = []
    session = zenoh.open(zenoh_config(connect=(endpoint,)))
    session.declare_subscriber("spray_hil/*/*", lambda s: stamps.append((str(s.key_expr), sample_unix_ns(s))))
    clock = [1_700_000_000_000_000_000]

    def wall() -> int:
        clock[0] += 1_000_000
        return clock[0]

    cfg = TelemetryConfig(listen=(endpoint,), rate_hz=1000.0)
    try:
        with TelemetryPublisher(cfg, "asr-01", 1000.0, wall_clock_ns=wall) as pub:
            offer_until(pub, lambda: any(k.endswith("/state") for k, _ in stamps), "the first state")
            pub.offer_fault(1, "controller", "stall", "25 ms")
            wait_until(lambda: any(k.endswith("/fault") for k, _ in stamps), 30, "the fault")
    finally:
        session.close()
    states = [t for k, t in stamps if k.endswith("/state")]
    fault = next(t for k, t in stamps if k.endswith("/fault"))
    # every stamp is one the injected wall clock gave at offer time, in order
    assert states and all(t is not None and t % 1_000_000 == 0 and t > 1_700_000_000_000_000_000 for t in states)
    assert states == sorted(states) and fault is not None and fault > states[0]
    # the sessions we build turn Zenoh's timestamping on
    assert json.loads(zenoh_config(connect=(endpoint,)).get_json("timestamping/enabled")) is True


def test_real_clock_stamps_give_a_plausible_latency(endpoint: str, local_subscriber: Any) -> None:
    from spray_hil.runtime.telemetry import sample_unix_ns

    ages: list[int] = []
    session, _, _ = local_subscriber

    def on(sample: zenoh.Sample) -> None:
        stamp = sample_unix_ns(sample)
        assert stamp is not None
        ages.append(time.time_ns() - stamp)

    session.declare_subscriber("spray_hil/*/state", on)
    with publisher(endpoint) as pub:
        offer_until(pub, lambda: len(ages) >= 5, "five stamped states")
    assert all(0 <= age < 60_000_000_000 for age in ages)  # after the offer, never before it
