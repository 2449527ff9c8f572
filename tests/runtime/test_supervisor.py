"""The supervisor's own bookkeeping stays bounded over a shift: latest events and segments, all counted."""

from __future__ import annotations

from spray_hil.config import resolve_config
from spray_hil.errors import BusError
from spray_hil.runtime.supervisor import KEEP_EVENTS, Supervisor


def _no_bus():  # type: ignore[no-untyped-def]
    raise BusError("no bus here")


def test_events_are_kept_up_to_a_bound_and_counted_in_full() -> None:
    cfg = resolve_config("asr")
    seen: list[dict] = []
    sup = Supervisor(cfg, cfg.hil, "straight", _no_bus, install_signal_handlers=False, echo_events=False,
                     on_event=seen.append)
    for i in range(KEEP_EVENTS + 500):
        sup._event("link_lost" if i % 2 else "reconnected", str(i))
    summary = sup._summary("")
    assert len(summary["events"]) == KEEP_EVENTS and summary["event_count"] == KEEP_EVENTS + 500
    assert summary["events"][-1]["detail"] == str(KEEP_EVENTS + 499)  # the latest are kept
    assert summary["link_losses"] == summary["reconnects"] == (KEEP_EVENTS + 500) // 2
    assert len(seen) == KEEP_EVENTS + 500 and summary["segments"] == [] and summary["segment_count"] == 0
