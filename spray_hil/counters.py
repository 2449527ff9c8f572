"""The protocol's wrapping counters: the command alive counter, the drive session, the encoder count.

Each wraps at a power of two, and each side of the bus must judge or unwrap it the same
way; this is that arithmetic, stateless. It is apart from the message codec
(:mod:`spray_hil.protocol`), which only carries the raw values: the drive's freshness checks
(:mod:`spray_hil.drive_logic`) and the controller's count unwrapping (``drivers/base.py``)
hold the state. docs/protocol.md, "Freshness", has the rules.
"""

from __future__ import annotations

from spray_hil.protocol import ALIVE_MODULUS, SESSION_MODULUS, RejectReason


def alive_step(last: int | None, new: int, window: int) -> RejectReason | None:
    """Judge an alive counter against the last accepted one (None = no reference yet).

    Accepted iff ``(new - last) mod 4096`` is in ``1..window``: 0 is a repeat,
    anything larger a stale or replayed frame (a backwards step shows up as a
    large forward one). Returns None when acceptable, else the reason.
    """
    if last is None:
        return None
    step = (new - last) % ALIVE_MODULUS
    if step == 0:
        return RejectReason.REPEATED_COUNTER
    return None if step <= window else RejectReason.STALE_COUNTER


def unwrap_counts(prev_raw: int, raw: int, width: int) -> int:
    """Signed delta from ``prev_raw`` to ``raw`` of a ``width``-bit wrapping counter.

    The result lies in ``[-2^(width-1), 2^(width-1))``: correct as long as the
    shaft moved less than half the counter range between two samples.
    """
    if not 1 <= width <= 64:
        raise ValueError(f"counter width {width} outside 1..64")
    modulus = 1 << width
    delta = (raw - prev_raw) % modulus
    return delta - modulus if delta >= modulus >> 1 else delta


def sign_extend(raw: int, width: int) -> int:
    """Interpret a raw ``width``-bit counter as two's complement (start value of an unwrapped count)."""
    return raw - (1 << width) if raw >> (width - 1) & 1 else raw


def next_session(session: int) -> int:
    """The session a drive opens after accepting an addressed NMT frame in ``session``.

    A step of one: no session value recurs until 65 536 NMT frames later, so a
    recording can never match a later session of the same power-up.
    """
    return (session + 1) % SESSION_MODULUS
