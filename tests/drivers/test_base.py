"""DrivePair's own logic without a bus: the encoder unwrapping every backend's counts go through."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spray_hil.counters import sign_extend, unwrap_counts
from spray_hil.drivers.base import CountUnwrapper


@settings(max_examples=300)
@given(width=st.sampled_from([8, 16, 24, 32]), data=st.data())
def test_unwrapped_counts_are_the_sign_extended_start_plus_every_signed_delta(width: int, data: st.DataObject) -> None:
    raws = data.draw(st.lists(st.integers(0, (1 << width) - 1), min_size=1, max_size=50))
    unwrapper = CountUnwrapper(width)
    got = [unwrapper.update(r) for r in raws]
    expected = [sign_extend(raws[0], width)]
    for prev, raw in zip(raws, raws[1:]):
        expected.append(expected[-1] + unwrap_counts(prev, raw, width))
    assert got == expected


def test_a_counter_crossing_its_wrap_either_way_counts_on() -> None:
    u = CountUnwrapper(32)
    assert [u.update(r) for r in (0xFFFF_FFFE, 0xFFFF_FFFF, 0, 1, 0, 0xFFFF_FFFF)] == [-2, -1, 0, 1, 0, -1]
    u = CountUnwrapper(16)
    assert [u.update(r) for r in (0x7FFE, 0x8001, 0x8000)] == [0x7FFE, 0x8001, 0x8000]  # +3, −1 across the half


def test_a_width_outside_the_counters_is_refused() -> None:
    for width in (0, 65):
        with pytest.raises(ValueError, match="width"):
            CountUnwrapper(width)
