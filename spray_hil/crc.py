"""CRC-8/AUTOSAR, the check byte that ends every frame of the drive protocol.

Apart from the message codec (:mod:`spray_hil.protocol`) because it is a property of the
frame, not of any message: the codec seals and checks frames with it, and so do the raw
fast paths (:mod:`spray_hil.raw_codec`, which keep the register after a frame's id) and the
tests that forge frames with a good or a bad check byte. docs/protocol.md explains why the
id is folded in and why this polynomial.
"""

from __future__ import annotations


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8H2F = _crc8_table(0x2F)


def crc8_autosar(data: bytes) -> int:
    """CRC-8/AUTOSAR (8H2F): poly 0x2F, init 0xFF, no reflection, xorout 0xFF.

    Check value: ``crc8_autosar(b"123456789") == 0xDF``. Chosen over SAE J1850
    (0x1D) because 0x2F keeps Hamming distance 4 over the short payloads here.
    """
    crc = 0xFF
    for byte in data:
        crc = _CRC8H2F[crc ^ byte]
    return crc ^ 0xFF


def frame_crc(arbitration_id: int, body: bytes) -> int:
    """CRC of a frame: over the 11-bit id (little-endian, 2 bytes) then the payload sans CRC byte."""
    if not 0 <= arbitration_id <= 0xFFFF:  # what bytes() refuses, refused as before
        return crc8_autosar(bytes((arbitration_id & 0xFF, arbitration_id >> 8)) + body)
    # crc8_autosar over the id's two bytes and the body, without building the joined bytes
    table = _CRC8H2F
    crc = crc_after_id(arbitration_id)
    for byte in body:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


def crc_after_id(arbitration_id: int) -> int:
    """The CRC-8/AUTOSAR register after a frame's two id bytes (init 0xFF, before the payload, no xorout).

    A codec that sends one id often keeps it: :func:`frame_crc` goes on from it over the payload.
    """
    table = _CRC8H2F
    return table[table[0xFF ^ (arbitration_id & 0xFF)] ^ (arbitration_id >> 8)]
