"""Fault scripts: validation, seeded decisions, and their effect on real hub traffic."""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest

from spray_hil.errors import ConfigError
from spray_hil.virtual_bus.faults import ERROR_CLASSES, FaultInjector, FaultScript, load_fault_script

REPO = Path(__file__).resolve().parents[2]
MARKER = 0x7FF
NS = 1_000_000_000


def script(**fields: object) -> FaultScript:
    return FaultScript.model_validate(fields)


def seq_frames(bus: can.BusABC, count: int, can_id: int = 0x100) -> None:
    for i in range(count):
        bus.send(can.Message(arbitration_id=can_id, data=i.to_bytes(2, "big"), is_extended_id=False))
    bus.send(can.Message(arbitration_id=MARKER, is_extended_id=False))


def seqs(msgs: list[can.Message], can_id: int = 0x100) -> list[int]:
    return [int.from_bytes(m.data, "big") for m in msgs if not m.is_error_frame and m.arbitration_id == can_id]


# -- the model and its loader ----------------------------------------------------------------

@pytest.mark.parametrize("name", ["realistic.yaml", "harsh.yaml"])
def test_shipped_fault_scripts_load(name: str) -> None:
    s = load_fault_script(REPO / "configs/faults" / name)
    assert s.has_bus_faults and s.drop and s.duplicate
    # the hub's timers wait in whole milliseconds: only the harsh script delays frames
    assert bool(s.latency) == (name == "harsh.yaml")


def test_realistic_script_is_at_the_realistic_level() -> None:
    s = load_fault_script(REPO / "configs/faults/realistic.yaml")
    assert sum(d.probability for d in s.drop) == pytest.approx(0.001)
    assert all(d.probability < 0.001 for d in s.duplicate) and not s.bus_off


@pytest.mark.parametrize(("text", "needles"), [
    ("drop:\n  - probability: 1.5\n", ["drop.0.probability", "less than or equal to 1"]),
    ("drop:\n  - probability: 0.1\n    colour: red\n", ["drop.0.colour", "unknown key"]),
    ("latency:\n  - jitter: {kind: cauchy, scale_s: 1}\n", ["latency.0.jitter", "cauchy"]),
    ("latency:\n  - jitter: {kind: uniform, low_s: 0.2, high_s: 0.1}\n", ["latency.0.jitter.uniform", "high_s"]),
    ("drop:\n  - {probability: 0.1, start_s: 5, stop_s: 2}\n", ["drop.0", "stop_s (2.0) must be greater"]),
    ("drop:\n  - {probability: 0.1, ids: {min: 0x200, max: 0x100}}\n", ["drop.0.ids", "must not exceed"]),
    ("drop:\n  - {probability: 0.1, ids: {min: 0x40000000}}\n", ["drop.0.ids.min"]),
    ("bus_off:\n  - {start_s: 1}\n", ["bus_off.0.duration_s", "Field required"]),
    ("encoder_glitch:\n  - {node: 1, at_s: 2, jump_counts: 0}\n", ["encoder_glitch.0", "non-zero"]),
    ("drive_silent:\n  - {node: 300, start_s: 1, duration_s: 1}\n", ["drive_silent.0.node"]),
    ("seed: -1\n", ["seed"]),
    ("- just\n- a list\n", ["must be a mapping"]),
    ("drop: [probability: 0.1\n", ["not valid YAML", "line"]),
])
def test_bad_scripts_are_config_errors_naming_file_field_and_reason(tmp_path, text: str,
                                                                     needles: list[str]) -> None:
    path = tmp_path / "faults.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_fault_script(path)
    message = str(info.value)
    assert message.startswith(str(path))
    for needle in needles:
        assert needle in message


def test_missing_file_is_a_config_error(tmp_path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_fault_script(tmp_path / "nope.yaml")


def test_scripts_are_frozen_and_accept_hex_id_strings() -> None:
    s = FaultScript.from_yaml_text("drop:\n  - {probability: 0.5, ids: {min: '0x180', max: 0x1FF}}\n")
    assert (s.drop[0].ids.min, s.drop[0].ids.max) == (0x180, 0x1FF)
    with pytest.raises(Exception):
        s.seed = 3  # type: ignore[misc]


def test_drive_level_faults_are_exposed_per_node() -> None:
    s = script(drive_silent=[{"node": 1, "start_s": 2.0, "duration_s": 0.5},
                             {"node": 2, "start_s": 1.0, "duration_s": 1}],
               encoder_glitch=[{"node": 2, "at_s": 9, "jump_counts": -40},
                               {"node": 2, "at_s": 3, "jump_counts": 7}])
    assert not s.has_bus_faults
    assert s.is_drive_silent(1, 2 * NS) and s.is_drive_silent(1, int(2.49 * NS))
    assert not s.is_drive_silent(1, int(2.5 * NS)) and not s.is_drive_silent(1, int(1.5 * NS))
    assert s.is_drive_silent(2, int(1.5 * NS)) and not s.is_drive_silent(3, int(1.5 * NS))
    assert [(g.at_ns, g.jump_counts) for g in s.encoder_glitches_for(2)] == [(3 * NS, 7), (9 * NS, -40)]
    assert [e.stop_ns for e in s.drive_silent_for(1)] == [int(2.5 * NS)]


# -- seeded decisions (pure) -----------------------------------------------------------------

def fates(s: FaultScript, n: int = 2000, channel: str = "can0") -> list[tuple[int, ...]]:
    inj = FaultInjector(s, channel)
    return [inj.fate(0x100, False, i * 1_000_000).delays_ns for i in range(n)]


def test_same_seed_same_decisions_other_seed_other_decisions() -> None:
    base = {"drop": [{"probability": 0.2}], "duplicate": [{"probability": 0.1}],
            "latency": [{"jitter": {"kind": "exponential", "mean_s": 0.001}}]}
    first, again = fates(script(seed=1, **base)), fates(script(seed=1, **base))
    assert first == again
    assert first != fates(script(seed=2, **base))
    assert first != fates(script(seed=1, **base), channel="can1")  # channels draw independently
    dropped = sum(1 for f in first if not f) / len(first)
    duplicated = sum(1 for f in first if len(f) == 2) / len(first)
    assert 0.15 < dropped < 0.25 and 0.05 < duplicated < 0.15


def test_enabling_one_fault_kind_does_not_change_another_kinds_decisions() -> None:
    drops_only = [not f for f in fates(script(seed=5, drop=[{"probability": 0.3}]))]
    with_jitter = [not f for f in fates(script(seed=5, drop=[{"probability": 0.3}],
                                               latency=[{"jitter": {"kind": "normal", "std_s": 0.01}}]))]
    assert drops_only == with_jitter


def test_filters_limit_faults_to_id_range_and_time_window() -> None:
    inj = FaultInjector(script(drop=[{"probability": 1.0, "ids": {"min": 0x180, "max": 0x1FF, "extended": False},
                                      "start_s": 1.0, "stop_s": 2.0}]), "can0")
    assert not inj.fate(0x181, False, int(1.5 * NS)).delays_ns
    assert inj.fate(0x181, True, int(1.5 * NS)).delays_ns == (0,)  # extended ids excluded
    assert inj.fate(0x200, False, int(1.5 * NS)).delays_ns == (0,)
    assert inj.fate(0x181, False, int(0.5 * NS)).delays_ns == (0,)
    assert inj.fate(0x181, False, 2 * NS).delays_ns == (0,)  # stop_s is exclusive


def test_latency_is_constant_plus_non_negative_jitter() -> None:
    uniform = {"kind": "uniform", "low_s": 0.0, "high_s": 0.001}
    inj = FaultInjector(script(latency=[{"constant_s": 0.002, "jitter": uniform}]), "c")
    delays = [inj.fate(1, False, 0).delays_ns[0] for _ in range(500)]
    assert min(delays) >= 2_000_000 and max(delays) <= 3_000_000 and len(set(delays)) > 100
    clipped = FaultInjector(script(latency=[{"jitter": {"kind": "normal", "std_s": 0.001}}]), "c")
    assert min(clipped.fate(1, False, 0).delays_ns[0] for _ in range(500)) == 0


# -- faults applied by the hub to stock python-can traffic ---------------------------------------

def test_drop_probability_one_delivers_nothing(hub_factory, bus_factory, recv_until) -> None:
    hub = hub_factory(faults=script(drop=[{"probability": 1.0, "ids": {"max": 0x1FF}}]))
    a, b = bus_factory(hub), bus_factory(hub)
    seq_frames(a, 50)
    # The marker is outside the id filter; delivery is FIFO, so nothing dropped can follow it.
    assert [m.arbitration_id for m in recv_until(b, MARKER)] == [MARKER]
    ch = hub.stats()["channels"]["can0"]
    assert ch["faults"]["dropped"] == 50 and ch["frames_routed"] == 1 and ch["frames_in"] == 51


def test_seeded_drops_repeat_exactly(hub_factory, bus_factory, recv_until) -> None:
    def run(seed: int) -> list[int]:
        hub = hub_factory(faults=script(seed=seed, drop=[{"probability": 0.3, "ids": {"max": 0x1FF}}]))
        a, b = bus_factory(hub), bus_factory(hub)
        seq_frames(a, 300)
        got = seqs(recv_until(b, MARKER))
        assert hub.stats()["channels"]["can0"]["faults"]["dropped"] == 300 - len(got)
        hub.close()
        return got

    first = run(11)
    assert 150 < len(first) < 250 and first == sorted(first)
    assert run(11) == first
    assert run(12) != first


def test_duplicates_arrive_twice(hub_factory, bus_factory, recv_until) -> None:
    hub = hub_factory(faults=script(duplicate=[{"probability": 1.0, "ids": {"max": 0x1FF}}]))
    a, b, c = bus_factory(hub), bus_factory(hub), bus_factory(hub)
    seq_frames(a, 20)
    for bus in (b, c):
        assert seqs(recv_until(bus, MARKER)) == [i for i in range(20) for _ in range(2)]
    ch = hub.stats()["channels"]["can0"]
    assert ch["faults"]["duplicated"] == 20 and ch["frames_routed"] == 41 and ch["frames_out"] == 82


def test_latency_keeps_delivery_in_order(hub_factory, bus_factory, recv_until) -> None:
    hub = hub_factory(faults=script(latency=[{"constant_s": 0.005,
                                              "jitter": {"kind": "exponential", "mean_s": 0.01}}]))
    a, b = bus_factory(hub), bus_factory(hub)
    seq_frames(a, 40)
    assert seqs(recv_until(b, MARKER)) == list(range(40))
    assert hub.stats()["channels"]["can0"]["faults"]["delayed"] == 41


def test_reorder_holds_a_frame_back_behind_later_ones(hub_factory, bus_factory, recv_until) -> None:
    hub = hub_factory(faults=script(reorder=[{"probability": 1.0, "window": 1, "max_hold_s": 30,
                                              "ids": {"min": 0x100, "max": 0x100}}]))
    a, b = bus_factory(hub), bus_factory(hub)
    a.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False))
    a.send(can.Message(arbitration_id=0x200, data=b"\x02", is_extended_id=False))
    got = recv_until(b, 0x100)
    assert [m.arbitration_id for m in got] == [0x200, 0x100]
    assert hub.stats()["channels"]["can0"]["faults"]["reordered"] == 1


def test_bus_off_delivers_nothing_and_clients_see_bus_off_error_frames(hub_factory, bus_factory,
                                                                       recv_frames, wait_until) -> None:
    hub = hub_factory(faults=script(bus_off=[{"start_s": 0.0, "duration_s": 3600.0, "error_interval_s": 0.05}]))
    a, b = bus_factory(hub), bus_factory(hub)
    seq_frames(a, 30)
    wait_until(lambda: hub.stats()["channels"]["can0"]["faults"]["bus_off_suppressed"] == 31, "suppression")
    # The next error frame B gets was queued after all 31 frames were suppressed.
    got = recv_frames(b, 2, errors=True)
    assert len(got) == 2 and all(m.is_error_frame and m.arbitration_id == ERROR_CLASSES["bus_off"] for m in got)
    ch = hub.stats()["channels"]["can0"]
    assert ch["frames_routed"] == 0 and ch["faults"]["bus_off_episodes"] == 1 and ch["error_frames_out"] >= 2


def test_bus_off_episode_ends_with_restart_and_delivery_resumes(hub_factory, bus_factory, wait_until) -> None:
    stop_ns = int(1.2 * NS)
    hub = hub_factory(faults=script(bus_off=[{"start_s": 0.0, "duration_s": 1.2, "error_interval_s": 0.1}]))
    a, b = bus_factory(hub), bus_factory(hub)
    inside, after, i = [], [], 0
    while hub.elapsed_ns() < stop_ns + 0.3 * NS:
        t0 = hub.elapsed_ns()
        a.send(can.Message(arbitration_id=0x100, data=i.to_bytes(2, "big"), is_extended_id=False))
        wait_until(lambda: hub.stats()["channels"]["can0"]["frames_in"] == i + 1, f"frame {i} read")
        t1 = hub.elapsed_ns()
        # The hub decided between t0 and t1: classify only frames decided clearly on one side.
        if t1 < stop_ns:
            inside.append(i)
        elif t0 >= stop_ns:
            after.append(i)
        i += 1
        time.sleep(0.02)
    a.send(can.Message(arbitration_id=MARKER, is_extended_id=False))
    received: list[can.Message] = []
    while not received or received[-1].arbitration_id != MARKER or received[-1].is_error_frame:
        m = b.recv(timeout=10.0)
        assert m is not None, "marker never arrived"
        received.append(m)
    got = set(seqs(received))
    assert inside and after
    assert not got & set(inside) and set(after) <= got
    errors = [m.arbitration_id for m in received if m.is_error_frame]
    assert ERROR_CLASSES["bus_off"] in errors and errors[-1] == ERROR_CLASSES["restarted"]


def test_injected_error_frames_reach_every_client(hub_factory, bus_factory, recv_frames) -> None:
    hub = hub_factory(faults=script(error_frames=[{"rate_hz": 50.0, "error_class": "ack"}]))
    a, b = bus_factory(hub), bus_factory(hub)
    for bus in (a, b):
        got = recv_frames(bus, 3, errors=True)
        assert len(got) == 3 and all(m.is_error_frame and m.arbitration_id == ERROR_CLASSES["ack"] for m in got)
    assert hub.stats()["channels"]["can0"]["faults"]["error_frames"] >= 3


def test_channel_scoped_faults_leave_other_buses_alone(hub_factory, bus_factory, recv_until) -> None:
    hub = hub_factory(faults=script(drop=[{"probability": 1.0, "channel": "can1", "ids": {"max": 0x1FF}}]))
    a, b = bus_factory(hub, "can0"), bus_factory(hub, "can0")
    c, d = bus_factory(hub, "can1"), bus_factory(hub, "can1")
    seq_frames(a, 10)
    seq_frames(c, 10)
    assert seqs(recv_until(b, MARKER)) == list(range(10))
    assert seqs(recv_until(d, MARKER)) == []
