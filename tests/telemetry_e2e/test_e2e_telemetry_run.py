"""Flight record and telemetry: during a real HIL run a subscriber in another process gets the state, and it
validates against the schema the controller publishes; what it gets is what the log recorded."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import jsonschema

from spray_hil.runtime.rig import Child, free_port, last_json

from e2e_rig import CLI, LongRun, ROOT, lockstep_drives, run_argv
from spray_hil.runtime.logread import read_log
from spray_hil.schemas import load_schema
from spray_hil.state import from_json_dict, to_json_bytes

ROBOT = "asr-01"  # configs/asr.yaml
COUNT = 20


def telemetry_cli(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, "telemetry", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout_s)


def test_subscriber_process_gets_the_state_of_a_real_run(
    hub: tuple[Child, int], children: list[Child], tmp_path: Path,
) -> None:
    _, port = hub
    cfg = lockstep_drives(port, children, tmp_path)
    zport = free_port()
    log_path = tmp_path / "run.mcap"
    endpoint = f"tcp/127.0.0.1:{zport}"
    # long enough in simulated time; it is ended by SIGTERM once the subscriber is done
    with LongRun(run_argv(cfg, port, "lockstep", 600, "--log", str(log_path), "--telemetry-port", str(zport))) as run:
        run.wait_listening(zport)
        sub = telemetry_cli("--json", "--robot", ROBOT, "--count", str(COUNT), "--connect", endpoint,
                            "--timeout", "60")
        schema_reply = telemetry_cli("--query", "schema", "--robot", ROBOT, "--connect", endpoint,
                                     "--timeout", "60")
        status_reply = telemetry_cli("--query", "status", "--robot", ROBOT, "--connect", endpoint,
                                     "--timeout", "60")
        code, out, err = run.finish()
    assert sub.returncode == 0, sub.stderr
    assert schema_reply.returncode == 0, schema_reply.stderr
    assert code == 0, err[-2000:]
    summary = last_json(out)
    assert summary["fault"] == "" and summary["stopped_by"] == "SIGTERM"

    published = {json.loads(line)["key"]: json.loads(line)["value"] for line in schema_reply.stdout.splitlines()}
    schema = published[f"spray_hil/{ROBOT}/schema/loop_state"]
    assert schema == load_schema("loop_state")
    validator = jsonschema.Draft202012Validator(schema)
    messages = [json.loads(line) for line in sub.stdout.splitlines()]
    assert len(messages) == COUNT
    for message in messages:
        validator.validate(message)
    states = [from_json_dict(m) for m in messages]
    assert {s.robot for s in states} == {ROBOT}
    cycles = [s.cycle for s in states]
    assert cycles == sorted(set(cycles))
    decimation = summary["telemetry"]["decimation"]
    assert decimation == 10  # 500 Hz loop, telemetry rate_hz 50
    assert all(c % decimation == 0 for c in cycles)  # decimated from the loop: every 10th cycle

    status = json.loads(status_reply.stdout.splitlines()[0])["value"]
    assert status["robot"] == ROBOT and status["latest"]["scenario"] == "straight"

    # what went over Zenoh is, field for field, the state the loop recorded in that cycle
    logged = {s.cycle: s for s in read_log(log_path).states}
    assert len(logged) == summary["timing"]["cycles"]
    for message, state in zip(messages, states):
        assert json.loads(to_json_bytes(logged[state.cycle])) == message
    assert summary["telemetry"]["published"] >= COUNT and summary["telemetry"]["errors"] == 0
