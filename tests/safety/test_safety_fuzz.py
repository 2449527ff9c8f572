"""Fuzz: ≥ 100 000 random frames at the drive endpoint and ≥ 100 000 at the controller's driver.

Seeded ``random`` streams for the bulk runs, hypothesis for the shrinking
property. The protocol codec is the oracle of what is *valid*; the properties
are about what the drive firmware and the controller's driver *do* with the
rest: nothing raises (except the documented errors), garbage never becomes a
voltage at the drive, never becomes feedback at the controller, and every
rejection is counted.
"""

from __future__ import annotations

import random
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spray_hil.drivers.can_drive import CanDrivePair
from spray_hil.drivers.transport import frame_to_message
from spray_hil.config import Config, load_config_file, resolve_config
from spray_hil.crc import frame_crc
from spray_hil.drive_logic import DriveLogicConfig
from spray_hil.frames import CanFrame
from spray_hil.protocol import (
    ALIVE_MODULUS,
    DriveState,
    FaultFlags,
    Feedback,
    FrameRejected,
    Heartbeat,
    NmtCommand,
    NmtCommandCode,
    ProtocolConfig,
    Sync,
    VOLTAGE_SCALE_V,
    VoltageCommand,
    decode,
    encode_command,
    encode_feedback,
    encode_nmt,
    encode_sync,
)
from spray_hil.virtual_bus.drive_sim import VirtualDrives

from spray_hil.runtime.rig import config_with_hil

N_FRAMES = 100_000
PROTO = ProtocolConfig(voltage_limit_v=24.0)
IDS = tuple(sorted(PROTO.all_ids().values()))


def random_frame(rng: random.Random, *, keep_valid: tuple[type, ...] = (Sync,)) -> CanFrame:
    """A random classical frame, biased towards the protocol's ids and towards a correct CRC.

    A frame that the codec accepts as anything but ``keep_valid`` gets its CRC
    spoiled: the stream is garbage by construction.
    """
    extended = rng.random() < 0.1
    if rng.random() < 0.6:
        ident = rng.choice(IDS)
    else:
        ident = rng.randrange(1 << 29) if extended else rng.randrange(1 << 11)
    roll = rng.random()
    if roll < 0.04:
        return CanFrame(ident, b"", is_extended_id=extended, is_remote_frame=True)
    if roll < 0.07:
        return CanFrame(ident & 0x7FF, bytes(rng.randrange(256) for _ in range(8)), is_error_frame=True)
    data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
    if data and rng.random() < 0.5:
        data = data[:-1] + bytes((frame_crc(ident & 0x7FF, data[:-1]),))
    frame = CanFrame(ident, data, is_extended_id=extended)
    try:
        msg = decode(frame, PROTO)
    except FrameRejected:
        return frame
    if isinstance(msg, keep_valid):
        return frame
    return CanFrame(ident, data[:-1] + bytes(((data[-1] + 1) % 256,)), is_extended_id=extended)


# --------------------------------------------------------------- drive side


@pytest.fixture
def drives(tmp_path: Path) -> Iterator[VirtualDrives]:
    cfg = load_config_file(config_with_hil("asr", out_dir=tmp_path, hil={}))
    logic = DriveLogicConfig(watchdog_timeout_ns=50_000_000, bad_frame_trip_count=5)
    bus = can.Bus(interface="virtual", channel=f"fuzz-{uuid.uuid4().hex}")
    with VirtualDrives(bus, cfg, "straight", PROTO, logic, "realtime") as vd:
        yield vd


class _Master:
    """Valid traffic of a controller, fed straight into the endpoint (no bus: deterministic)."""

    def __init__(self, drives: VirtualDrives) -> None:
        self.drives, self.alive, self.sync = drives, {1: ALIVE_MODULUS - 1, 2: ALIVE_MODULUS - 1}, 0

    def session(self, node: int) -> int:
        # what the node's latest heartbeat announced (this master sees every heartbeat)
        return next(n.session for n in self.drives.nodes if n.node_id == node)

    def nmt(self, code: NmtCommandCode, now_ns: int) -> None:
        for node in (1, 2):
            self.drives.step_frame(encode_nmt(NmtCommand(code, node, self.session(node)), PROTO), now_ns)

    def command(self, volts: tuple[float, float], now_ns: int) -> None:
        for node, v in zip((1, 2), volts):
            self.alive[node] = (self.alive[node] + 1) % ALIVE_MODULUS
            msg = VoltageCommand(node, v, True, self.alive[node], self.session(node))
            self.drives.step_frame(encode_command(msg, PROTO), now_ns)
        self.sync = (self.sync + 1) % 256
        self.drives.step_frame(encode_sync(Sync(self.sync), PROTO), now_ns)

    def restart(self, volts: tuple[float, float], now_ns: int) -> None:
        """DISABLE / CLEAR_FAULT, ENABLE, a fresh command: the only way back to motion."""
        self.nmt(NmtCommandCode.DISABLE, now_ns)  # a fresh alive reference, whatever the state
        self.nmt(NmtCommandCode.CLEAR_FAULT, now_ns)
        self.nmt(NmtCommandCode.ENABLE, now_ns)
        self.alive = {1: ALIVE_MODULUS - 1, 2: ALIVE_MODULUS - 1}
        self.command(volts, now_ns)


def test_fuzz_drive_endpoint_no_garbage_frame_is_acted_on(drives: VirtualDrives) -> None:
    rng = random.Random(20240607)
    master = _Master(drives)
    now = 1_000_000_000
    epoch_len, trips, frames = 250, Counter[str](), 0
    started = time.perf_counter()
    while frames < N_FRAMES:
        volts = (rng.randrange(-20_000, 20_001) * VOLTAGE_SCALE_V, rng.randrange(-20_000, 20_001) * VOLTAGE_SCALE_V)
        master.restart(volts, now)
        assert [n.output_voltage_v for n in drives.nodes] == list(volts)
        accepted = [n.accepted_commands for n in drives.nodes]
        for _ in range(epoch_len):
            now += rng.randrange(1_000, 60_000)  # ≤ 60 µs apart: the 50 ms watchdog stays fed below
            drives.step_frame(random_frame(rng), now)
            drives.housekeeping(now)
            frames += 1
            for node, v in zip(drives.nodes, volts):
                assert node.output_voltage_v in (0.0, v)  # held or safe, never anything else
        assert [n.accepted_commands for n in drives.nodes] == accepted  # no garbage was taken as a command
        for node in drives.nodes:
            if node.state is DriveState.FAULT:
                assert node.faults in (FaultFlags.BAD_FRAMES, FaultFlags.WATCHDOG), node.faults
                trips[node.faults.name] += 1
            else:
                assert node.state is DriveState.ENABLED
    rejected = sum(n.rejected_total for n in drives.nodes)
    print(f"drive fuzz: {frames} frames in {time.perf_counter() - started:.1f} s, {rejected} rejections, trips {dict(trips)}")
    assert trips["BAD_FRAMES"] > 0  # the stream was hostile enough to trip the drives
    assert rejected >= frames  # each frame reaches both nodes; most of them are rejected by each


_valid_msgs = st.one_of(
    st.builds(VoltageCommand, st.sampled_from((1, 2)), st.floats(-24, 24).map(lambda v: round(v, 3)),
              st.booleans(), st.integers(0, 15)),
    st.builds(NmtCommand, st.sampled_from(list(NmtCommandCode)), st.sampled_from((0, 1, 2))),
    st.builds(Sync, st.integers(0, 255)),
)
_frames = st.one_of(
    _valid_msgs.map(lambda m: encode_command(m, PROTO) if isinstance(m, VoltageCommand)
                    else encode_nmt(m, PROTO) if isinstance(m, NmtCommand) else encode_sync(m, PROTO)),
    st.builds(CanFrame, st.sampled_from(IDS), st.binary(max_size=8)),
    st.builds(CanFrame, st.integers(0, 0x7FF), st.binary(max_size=8)),
)


@pytest.fixture(scope="module")
def asr() -> Config:
    return resolve_config("asr")


@settings(deadline=None, max_examples=300, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=st.lists(st.tuples(_frames, st.integers(0, 80_000_000)), max_size=60))
def test_property_drive_output_is_zero_or_a_validly_decoded_command(asr: Config, frames: list[tuple[CanFrame, int]]) -> None:
    cfg = asr
    with VirtualDrives(can.Bus(interface="virtual", channel=f"prop-{uuid.uuid4().hex}"), cfg, "straight", PROTO,
                       DriveLogicConfig(watchdog_timeout_ns=50_000_000), "lockstep", lockstep_watchdog_ns=1) as vd:
        allowed: dict[int, set[float]] = {1: {0.0}, 2: {0.0}}
        now = 0
        for frame, gap in frames:
            now += gap
            try:
                msg = decode(frame, PROTO)
            except FrameRejected:
                msg = None
            if isinstance(msg, VoltageCommand) and msg.enable:
                allowed[msg.node_id].add(min(max(msg.voltage_v, -24.0), 24.0))
            vd.step_frame(frame, now)
            vd.housekeeping(now)
            for node in vd.nodes:
                assert node.output_voltage_v in allowed[node.node_id]


# ---------------------------------------------------------- controller side


def _garbage_for_pair(rng: random.Random, echo: int) -> CanFrame:
    """Garbage at the controller: random frames, plus well-formed feedback for an old SYNC."""
    if rng.random() < 0.1:
        stale = (echo - rng.randrange(1, 100)) % 256
        fb = Feedback(rng.choice((1, 2)), stale, rng.randrange(1 << 32), 0.0, DriveState.ENABLED)
        return encode_feedback(fb, PROTO)
    return random_frame(rng, keep_valid=(Sync, VoltageCommand, NmtCommand))


def _expected_reason(frame: CanFrame, echo: int) -> str | None:
    try:
        msg = decode(frame, PROTO)
    except FrameRejected as exc:
        return str(exc.reason)
    if isinstance(msg, Feedback):
        return "stale_feedback" if msg.cycle_echo != echo else "duplicate_feedback"
    assert not isinstance(msg, Heartbeat), "garbage must not contain valid heartbeats"
    return None  # commands, SYNC, NMT: another master's traffic, ignored


def test_fuzz_controller_driver_returns_only_the_real_feedback() -> None:
    rng = random.Random(77)
    channel = f"ctl-fuzz-{uuid.uuid4().hex}"
    drive_side = can.Bus(interface="virtual", channel=channel)
    pair = CanDrivePair(can.Bus(interface="virtual", channel=channel), PROTO)
    expected: Counter[str] = Counter()
    garbage = cycles = 0
    started = time.perf_counter()
    try:
        while garbage < N_FRAMES:
            cycles += 1
            echo = cycles % 256
            counts = (rng.randrange(1 << 32), rng.randrange(1 << 32))
            states = (rng.choice(list(DriveState)), rng.choice(list(DriveState)))
            valid = [encode_feedback(Feedback(n, echo, c, 0.5, s), PROTO) for n, c, s in zip((1, 2), counts, states)]
            batch = [_garbage_for_pair(rng, echo) for _ in range(rng.randrange(150))]
            for v in valid:
                batch.insert(rng.randrange(len(batch) + 1), v)
            # everything after the second valid feedback is read in the next cycle, against the next echo
            last = max(batch.index(v) for v in valid)
            for i, frame in enumerate(batch):
                if frame in valid:
                    continue
                reason = _expected_reason(frame, echo if i < last else echo + 1)
                if reason is not None:
                    expected[reason] += 1
            # the SYNC first: an answer on the bus before its SYNC left cannot be its answer
            pair.send_cycle(None, cycles)
            for frame in batch:
                drive_side.send(frame_to_message(frame))
            garbage += len(batch) - 2
            fb = pair.collect(cycles, 1_000_000_000)
            assert fb.raw_counts == counts and fb.drive_state == states
        # drain the garbage left behind after the last cycle's feedback
        valid = [encode_feedback(Feedback(n, (cycles + 1) % 256, 0, 0.0, DriveState.DISABLED), PROTO) for n in (1, 2)]
        pair.send_cycle(None, cycles + 1)
        for frame in valid:
            drive_side.send(frame_to_message(frame))
        pair.collect(cycles + 1, 1_000_000_000)
        # frames the bus itself cannot turn into a classical frame
        for _ in range(100):
            drive_side.send(can.Message(arbitration_id=0x181, is_fd=True, data=bytes(rng.randrange(256) for _ in range(16)),
                                        is_extended_id=False))
        expected["invalid_frame"] += 100
        garbage += 100
        pair.send_cycle(None, cycles + 2)
        for n in (1, 2):
            drive_side.send(frame_to_message(encode_feedback(Feedback(n, (cycles + 2) % 256, 0, 0.0, DriveState.DISABLED), PROTO)))
        pair.collect(cycles + 2, 1_000_000_000)
        health = pair.health()
    finally:
        pair.close()
        drive_side.shutdown()
    print(f"controller fuzz: {garbage} garbage frames in {cycles} cycles, {time.perf_counter() - started:.1f} s")
    assert garbage >= N_FRAMES
    assert dict(health.rejected) == dict(expected)
    assert health.timeouts == 0 and health.link_up
