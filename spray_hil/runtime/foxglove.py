"""Live view in Foxglove: the loop's state over the Foxglove WebSocket protocol.

:class:`FoxgloveSink` is a :class:`~spray_hil.sinks.LoopSink` that serves the
same topics, schemas and JSON messages as the MCAP flight record
(:mod:`spray_hil.runtime.recorder_proc`), so one layout
(``configs/foxglove/spray-hil.json``, built by :mod:`spray_hil.runtime.foxglove_layout`) shows a running robot
and a recorded run alike:

==================  ========================  ==============================================
topic               schema                    content
==================  ========================  ==============================================
``/state``          ``spray_hil.LoopState``   the whole state: errors, per-wheel voltages,
                                              currents, drive states, loop timing
``/pose``           ``foxglove.PoseInFrame``  estimated pose in ``odom``
``/reference_pose`` ``foxglove.PoseInFrame``  reference pose in ``odom``
``/tf``             ``foxglove.FrameTransform``  ``odom`` -> ``base_link``
``/faults``         ``spray_hil.FaultEvent``  every fault (not decimated)
==================  ========================  ==============================================

The server is the official ``foxglove-sdk`` (optional extra ``foxglove``), bound to
127.0.0.1 by default; its handshake speaks ``foxglove.sdk.v1``, the current name of
the ``foxglove.websocket.v1`` protocol (same messages).

Thread model, as :class:`~spray_hil.runtime.telemetry.TelemetryPublisher`: the
loop's ``log_state`` only counts down the decimation and, one cycle in
``every``, appends (state, log time) to a bounded deque and wakes a background
thread, which encodes JSON and logs it to the SDK (whose own threads write the
sockets). A full deque drops its oldest sample, counted; nothing is encoded for
a topic no client subscribed to.

Message log times follow the MCAP file's clock (docs/records.md): wall-clock Unix
ns in real time; ``start_unix_ns`` + loop time in lockstep.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

import pydantic

from spray_hil.errors import ConfigError
from spray_hil.frames import CanFrame
from spray_hil.runtime.handoff import drain_until_closed
from spray_hil.runtime.record_messages import TOPICS, pose_json, recorder_schemas, transform_json
from spray_hil.state import FaultEvent, LoopState, dumps_compact, fault_to_json_dict, to_json_bytes

if TYPE_CHECKING:
    import foxglove

DEFAULT_PORT: Final = 8765
FAULT_QUEUE_SIZE: Final = 1024
#: the MCAP topics the live view serves (CAN frames, events and recorder stats stay in the file)
LIVE_TOPICS: Final = ("/state", "/pose", "/reference_pose", "/tf", "/faults")
EXTRA_HINT: Final = "install the optional extra: pip install 'spray-hil[foxglove]'"


class FoxgloveSettings(pydantic.BaseModel):
    """Where the live Foxglove server listens and how often it publishes."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid")

    host: str = "127.0.0.1"
    port: int = pydantic.Field(DEFAULT_PORT, ge=0, le=65535)  # 0: any free port
    rate_hz: float = pydantic.Field(50.0, gt=0, le=1000)
    queue_size: int = pydantic.Field(64, ge=1, le=100_000)
    #: per client, in the SDK: the oldest data message is dropped when it fills
    client_backlog: int = pydantic.Field(1024, ge=1, le=1_000_000)


@dataclass(frozen=True, slots=True)
class FoxgloveStats:
    """Counters since start; ``dropped`` exact once the sink is idle or closed."""

    decimation: int
    offered: int
    published: int
    dropped: int
    faults_offered: int
    faults_published: int
    errors: int
    last_error: str


def _import_foxglove() -> Any:
    try:
        import foxglove
    except ImportError as exc:
        raise ConfigError(f"--foxglove: the foxglove-sdk package is not installed ({EXTRA_HINT})") from exc
    return foxglove


class FoxgloveSink:
    """Serves the loop's state to Foxglove over WebSocket; a LoopSink (see the module docstring).

    ``time_mode`` and ``start_unix_ns`` give the messages the flight record's clock;
    ``wall_clock_ns`` is the real-time clock (injectable for tests).
    """

    def __init__(
        self,
        settings: FoxgloveSettings,
        robot: str,
        loop_rate_hz: float,
        *,
        time_mode: str = "realtime",
        start_unix_ns: int | None = None,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        if not loop_rate_hz > 0:
            raise ConfigError(f"foxglove: loop_rate_hz must be > 0, got {loop_rate_hz!r}")
        if time_mode not in ("realtime", "lockstep"):
            raise ConfigError(f"foxglove: time_mode must be realtime or lockstep, got {time_mode!r}")
        fox = _import_foxglove()
        self._settings = settings
        self._lockstep = time_mode == "lockstep"
        self._wall_clock_ns = wall_clock_ns
        self._start_unix_ns = wall_clock_ns() if start_unix_ns is None else int(start_unix_ns)
        self._last_loop_t_ns = 0
        self._every = max(1, round(loop_rate_hz / settings.rate_hz))
        self._countdown = 1  # the first state goes out at once
        self._queue: deque[tuple[LoopState, int]] = deque(maxlen=settings.queue_size)
        self._faults: deque[tuple[FaultEvent, int]] = deque(maxlen=FAULT_QUEUE_SIZE)
        self._wake = threading.Event()
        self._offered = self._taken = self._published = 0
        self._faults_offered = self._faults_published = self._errors = 0
        self._last_error = ""
        self._closing = self._closed = False
        self._context = fox.Context()  # our own: never the SDK's global context
        schemas = recorder_schemas()
        self._channels: dict[str, foxglove.Channel] = {}
        for topic in LIVE_TOPICS:
            name = TOPICS[topic]
            schema = fox.Schema(name=name, encoding="jsonschema",
                                data=json.dumps(schemas[name], separators=(",", ":")).encode())
            self._channels[topic] = fox.Channel(topic, schema=schema, message_encoding="json",
                                                context=self._context)
        try:
            self._server = fox.start_server(
                name=f"spray-hil {robot}", host=settings.host, port=settings.port,
                context=self._context, message_backlog_size=settings.client_backlog)
        except Exception as exc:  # the SDK raises RuntimeError(FoxgloveError: ...) for a taken port
            self._close_channels()
            raise ConfigError(f"--foxglove: cannot serve on {settings.host}:{settings.port}: {exc}") from exc
        self._thread = threading.Thread(target=self._run, name=f"foxglove-{robot}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ loop side

    @property
    def port(self) -> int:
        """The port the server listens on (the chosen one when settings.port is 0)."""
        return int(self._server.port)

    @property
    def url(self) -> str:
        return f"ws://{self._settings.host}:{self.port}"

    def _log_time(self, state_t_ns: int) -> int:
        return self._start_unix_ns + state_t_ns if self._lockstep else self._wall_clock_ns()

    def log_state(self, state: LoopState) -> None:
        """Called every control cycle; O(1), never blocks, never raises."""
        self._last_loop_t_ns = state.t_ns
        self._countdown -= 1
        if self._countdown:
            return
        self._countdown = self._every
        if self._closing:
            return
        t = self._log_time(state.t_ns)
        self._offered += 1
        self._queue.append((state, t))  # a full deque drops its oldest entry
        self._wake.set()

    def log_fault(self, t_ns: int, source: str, code: str, reason: str) -> None:
        """Queued at once (not decimated); in lockstep stamped with the latest cycle's time."""
        if self._closing:
            return
        self._faults_offered += 1
        t = self._log_time(self._last_loop_t_ns)
        self._faults.append((FaultEvent(t_ns, source, code, reason), t))
        self._wake.set()

    def log_frame(self, direction: str, frame: CanFrame) -> None:
        """Not served: CAN frames are at bus rate and belong to the flight record."""

    def log_event(self, t_ns: int, name: str, data: Mapping[str, Any]) -> None:
        """Not served: supervisor events belong to the flight record."""

    def stats(self) -> FoxgloveStats:
        return FoxgloveStats(
            decimation=self._every, offered=self._offered, published=self._published,
            dropped=max(0, self._offered - self._taken - len(self._queue)),
            faults_offered=self._faults_offered, faults_published=self._faults_published,
            errors=self._errors, last_error=self._last_error)

    # ------------------------------------------------------- background side

    def _run(self) -> None:
        drain_until_closed(self._wake, self._drain, lambda: self._closing)

    def _drain(self) -> None:
        while self._faults:
            event, t = self._faults.popleft()
            if self._log("/faults", t, lambda: dumps_compact(fault_to_json_dict(event))):
                self._faults_published += 1
        while self._queue:
            try:
                state, t = self._queue.popleft()
            except IndexError:  # pragma: no cover - only this thread pops
                break
            self._taken += 1
            sent = self._log("/state", t, lambda: to_json_bytes(state))
            self._log("/pose", t, lambda: pose_json(t, state.x_m, state.y_m, state.theta_rad))
            self._log("/reference_pose", t,
                      lambda: pose_json(t, state.ref_x_m, state.ref_y_m, state.ref_theta_rad))
            self._log("/tf", t, lambda: transform_json(t, state.x_m, state.y_m, state.theta_rad))
            self._published += sent

    def _log(self, topic: str, t: int, encode: Callable[[], bytes]) -> bool:
        # A bad sample or a failing server is counted, never propagated: the live
        # view must not take the controller down.
        channel = self._channels[topic]
        try:
            if not channel.has_sinks():
                return False  # nobody subscribed: do not pay for the encoding
            channel.log(encode(), log_time=t)
            return True
        except Exception as exc:  # noqa: BLE001 - see comment above
            self._errors += 1
            self._last_error = f"{topic}: {type(exc).__name__}: {exc}"
            return False

    # ------------------------------------------------------------ lifecycle

    def _close_channels(self) -> None:
        for channel in self._channels.values():
            channel.close()

    def close(self) -> None:
        """Send what is queued, then stop the server; safe to call twice."""
        if self._closed:
            return
        self._closed = self._closing = True
        self._wake.set()
        self._thread.join(timeout=5.0)
        self._close_channels()
        self._server.stop()

    def __enter__(self) -> FoxgloveSink:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
