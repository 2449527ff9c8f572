"""The compiled cycle's codec (spray_hil/raw_codec_kernel.py) against the master's raw codec, byte for byte.

Each function is run as plain Python and, where numba is installed, compiled: both give what
:class:`~spray_hil.raw_codec.RawMasterCodec` gives, in both record layouts (the hub's records are
also checked against the link's own packer, virtual_bus/fastlink.py).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.crc import _CRC8H2F, crc_after_id, frame_crc
from spray_hil.errors import FrameError
from spray_hil.protocol import CURRENT_RAW_MAX, CURRENT_RAW_MIN, DriveState, ProtocolConfig, voltage_raw_limit
from spray_hil.raw_codec import RawDriveCodec, RawMasterCodec
from spray_hil.raw_codec_kernel import (
    CAN_FRAME,
    FB_CLIPPED,
    FB_COUNTS,
    FB_CURRENT_RAW,
    FB_ECHO,
    FB_FRESH,
    FB_STATE,
    HUB_RECORD,
    KERNELS,
    N_FB_FIELDS,
    VOLTAGE_REFUSED,
    register_kernels,
)
from spray_hil.raw_codec_kernel import feedback_of_record as py_feedback
from spray_hil.raw_codec_kernel import put_command as py_command
from spray_hil.raw_codec_kernel import put_sync as py_sync
from spray_hil.raw_codec_kernel import voltage_raw as py_voltage_raw
from spray_hil.virtual_bus.fastlink import RECORD

CONFIGS = [ProtocolConfig(),
           ProtocolConfig(sync_id=0x7F0, command_base_id=0x300, left_node_id=5, right_node_id=77, voltage_limit_v=12.0,
                          counts_width_bits=16)]
LAYOUTS = {"hub": HUB_RECORD, "can_frame": CAN_FRAME}
TABLE = np.array(_CRC8H2F, np.int64)


def _compiled() -> dict[str, Any] | None:
    if not register_kernels():
        return None
    import numba

    return {fn.__name__: numba.njit(cache=False)(fn) for fn in KERNELS}


COMPILED = _compiled()
# each function as Python, and compiled where numba is installed
IMPLS = [pytest.param({"voltage_raw": py_voltage_raw, "put_command": py_command, "put_sync": py_sync,
                       "feedback_of_record": py_feedback}, id="python")]
if COMPILED is not None:
    IMPLS.append(pytest.param(COMPILED, id="numba"))


def _command_record(impl: dict[str, Any], layout: tuple[int, int, int], cfg: ProtocolConfig, node: int, volts: float,
                    enable: bool, alive: int, session: int, stamp: int) -> bytes | None:
    size, data_at, stamp_at = layout
    buf = np.full(size, 0xA5, np.uint8)  # whatever was there before: every byte is written
    raw = impl["voltage_raw"](volts, voltage_raw_limit(cfg))
    ident = cfg.command_id(node)
    if not impl["put_command"](buf, 0, data_at, stamp_at, ident, crc_after_id(ident), TABLE, raw, enable, alive,
                               session, stamp):
        return None
    return buf.tobytes()


@pytest.mark.parametrize("impl", IMPLS)
def test_a_command_record_byte_for_byte(impl: dict[str, Any]) -> None:
    """Node 1's command of 1.5 V, enabled, alive 5, session 0x0102, on the hub's link."""
    cfg = ProtocolConfig()
    got = _command_record(impl, HUB_RECORD, cfg, 1, 1.5, True, 5, 0x0102, 0x1122334455667788)
    ident, payload = RawMasterCodec(cfg).command_raw(1, 1.5, True, 5, 0x0102)
    crc = frame_crc(ident, bytes.fromhex("dc05 0510 0201"))
    assert payload == bytes.fromhex("dc05 0510 0201") + bytes((crc,))
    assert got == (ident.to_bytes(4, "little") + b"\x07\0\0\0" + bytes.fromhex("8877665544332211")
                   + payload + b"\0")


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("layout", list(LAYOUTS.values()), ids=list(LAYOUTS))
@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
@given(node_pick=st.integers(0, 1), enable=st.booleans(), alive=st.integers(0, 4095), session=st.integers(0, 0xFFFF),
       stamp=st.integers(0, 2**63 - 1), data=st.data())
@settings(max_examples=150, deadline=None)  # the first example compiles (numba)
def test_commands_are_the_master_codecs(impl: dict[str, Any], layout: tuple[int, int, int], cfg: ProtocolConfig,
                                        node_pick: int, enable: bool, alive: int, session: int, stamp: int,
                                        data: st.DataObject) -> None:
    limit_v = voltage_raw_limit(cfg) * 0.001
    volts = data.draw(st.one_of(st.floats(-limit_v, limit_v), st.floats(allow_nan=True, allow_infinity=True),
                                st.sampled_from([limit_v + 0.0006, -limit_v - 0.0006, 0.0005, -0.0005, 0.0015])))
    node = cfg.node_ids[node_pick]
    got = _command_record(impl, layout, cfg, node, volts, enable, alive, session, stamp)
    try:
        ident, payload = RawMasterCodec(cfg).command_raw(node, volts, enable, alive, session)
    except FrameError:
        assert got is None  # refused by both (out of range, NaN, ±inf)
        return
    assert got is not None
    size, data_at, stamp_at = layout
    if layout == HUB_RECORD:
        assert got == RECORD.pack(ident, len(payload), stamp, payload)
    else:
        assert got == ident.to_bytes(4, "little") + bytes((len(payload), 0, 0, 0)) + payload.ljust(8, b"\0")


@pytest.mark.parametrize("impl", IMPLS)
def test_refusals_write_nothing(impl: dict[str, Any]) -> None:
    cfg = ProtocolConfig()
    limit = voltage_raw_limit(cfg)
    for volts in (math.nan, math.inf, -math.inf, (limit + 1) * 0.001, -(limit + 1) * 0.001, 2e6):
        assert impl["voltage_raw"](volts, limit) == VOLTAGE_REFUSED
        with pytest.raises(FrameError):
            RawMasterCodec(cfg).command_raw(1, volts, True, 0, 0)
    buf = np.zeros(24, np.uint8)
    ident = cfg.command_id(1)
    for raw, alive, session in ((VOLTAGE_REFUSED, 0, 0), (0, 4096, 0), (0, -1, 0), (0, 0, 65536), (0, 0, -1)):
        assert not impl["put_command"](buf, 0, 16, 8, ident, crc_after_id(ident), TABLE, raw, True, alive, session, 0)
    assert not impl["put_sync"](buf, 0, 16, 8, cfg.sync_id, crc_after_id(cfg.sync_id), TABLE, 256, 0)
    assert not buf.any()


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("layout", list(LAYOUTS.values()), ids=list(LAYOUTS))
@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
def test_every_sync_counter_is_the_master_codecs(impl: dict[str, Any], layout: tuple[int, int, int],
                                                 cfg: ProtocolConfig) -> None:
    size, data_at, stamp_at = layout
    codec = RawMasterCodec(cfg)
    for counter in range(256):
        buf = np.full(size, 0xA5, np.uint8)
        assert impl["put_sync"](buf, 0, data_at, stamp_at, cfg.sync_id, crc_after_id(cfg.sync_id), TABLE, counter, 77)
        ident, payload = codec.sync_raw(counter)
        if layout == HUB_RECORD:
            assert buf.tobytes() == RECORD.pack(ident, 2, 77, payload)
        else:
            assert buf.tobytes() == ident.to_bytes(4, "little") + b"\x02\0\0\0" + payload.ljust(8, b"\0")


def _decoded(impl: dict[str, Any], cfg: ProtocolConfig, layout: tuple[int, int, int], id_word: int, dlc: int,
             data8: bytes) -> tuple[int, list[int]]:
    size, data_at, stamp_at = layout
    buf = np.zeros(2 * size, np.uint8)  # the record second in the buffer: offsets are honoured
    buf[size:size + 4] = np.frombuffer(id_word.to_bytes(4, "little"), np.uint8)
    buf[size + 4] = dlc
    buf[size + data_at:size + data_at + 8] = np.frombuffer(data8, np.uint8)
    fields = np.zeros(N_FB_FIELDS, np.int64)
    ids = [cfg.feedback_id(n) for n in cfg.node_ids]
    node = impl["feedback_of_record"](buf, size, data_at, ids[0], ids[1], crc_after_id(ids[0]), crc_after_id(ids[1]),
                                      TABLE, cfg.counts_width_bits, fields)
    return node, fields.tolist()


def _as_reference(cfg: ProtocolConfig, node: int, fields: list[int]) -> tuple[object, ...]:
    return (cfg.node_ids[node], fields[FB_ECHO], fields[FB_COUNTS], fields[FB_CURRENT_RAW] * 0.01,
            DriveState(fields[FB_STATE]), bool(fields[FB_FRESH]), bool(fields[FB_CLIPPED]))


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("layout", list(LAYOUTS.values()), ids=list(LAYOUTS))
@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
@given(node_pick=st.integers(0, 1), echo=st.integers(0, 255), counts=st.integers(0, 2**32 - 1),
       raw_i=st.integers(CURRENT_RAW_MIN, CURRENT_RAW_MAX), state=st.sampled_from(list(DriveState)),
       fresh=st.booleans(), clipped=st.booleans())
@settings(max_examples=100, deadline=None)  # the first example compiles (numba)
def test_valid_feedback_gives_the_master_codecs_fields(impl: dict[str, Any], layout: tuple[int, int, int],
                                                       cfg: ProtocolConfig, node_pick: int, echo: int, counts: int,
                                                       raw_i: int, state: DriveState, fresh: bool, clipped: bool) -> None:
    counts %= 1 << cfg.counts_width_bits
    ident, payload = RawDriveCodec(cfg).feedback(cfg.node_ids[node_pick], echo, counts, raw_i, state, fresh, clipped)
    node, fields = _decoded(impl, cfg, layout, ident, len(payload), payload)
    assert node == node_pick
    assert _as_reference(cfg, node, fields) == RawMasterCodec(cfg).feedback_raw(ident, len(payload), payload)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "other-ids"])
@given(data=st.data())
@settings(max_examples=300, deadline=None)  # the first example compiles (numba)
def test_anything_else_is_refused_as_the_master_codec_refuses_it(impl: dict[str, Any], cfg: ProtocolConfig,
                                                                 data: st.DataObject) -> None:
    fb_ids = [cfg.feedback_id(n) for n in cfg.node_ids]
    ident = data.draw(st.one_of(st.sampled_from(fb_ids), st.integers(0, 0x7FF)))
    flag = data.draw(st.sampled_from([0, 0, 0, 0x8000_0000, 0x4000_0000, 0x2000_0000]))
    body = data.draw(st.binary(min_size=7, max_size=7))
    crc = frame_crc(ident, body) ^ data.draw(st.sampled_from([0, 0, 0, 1, 0x80]))
    dlc = data.draw(st.sampled_from([8, 8, 8, 7, 0, 15]))
    payload = body + bytes((crc,))
    node, fields = _decoded(impl, cfg, HUB_RECORD, ident | flag, dlc, payload)
    ref = RawMasterCodec(cfg).feedback_raw(ident | flag, dlc, payload)
    if ref is None:
        assert node == -1
    else:
        assert node in (0, 1) and _as_reference(cfg, node, fields) == ref
