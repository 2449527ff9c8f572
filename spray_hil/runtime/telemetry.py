"""Live telemetry over Eclipse Zenoh: the loop's state for any subscriber.

The control loop calls :meth:`TelemetryPublisher.offer` every cycle. That call
only decimates and appends to a bounded queue; JSON encoding and the Zenoh
``put`` happen in a background thread, with congestion control DROP, so a
stalled session or a stuck subscriber can never block the loop. When the queue
is full the oldest sample is dropped (the newest state is the useful one) and
counted (:meth:`TelemetryPublisher.stats`).

Key expressions (``<prefix>`` = ``key_prefix``, default ``spray_hil``):

==================================  =========  ===============================================
key expression                      kind       payload
==================================  =========  ===============================================
``<prefix>/<robot>/state``          put        LoopState JSON (``spray_hil.LoopState`` v1),
                                               decimated to ``rate_hz``; priority DATA, DROP
``<prefix>/<robot>/fault``          put        FaultEvent JSON (``spray_hil.FaultEvent`` v1);
                                               own priority lane INTERACTIVE_HIGH, express,
                                               reliable, DROP (never blocks)
``<prefix>/<robot>/status``         queryable  JSON: latest state summary, counters, uptime,
                                               ``last_fault`` (the latest FaultEvent or null,
                                               for a viewer that joined after it)
``<prefix>/<robot>/config``         queryable  the run's configuration JSON (``set_config``);
                                               an error reply until one is set
``<prefix>/<robot>/schema/<name>``  queryable  JSON Schema, ``<name>`` one of ``loop_state``,
                                               ``fault_event``, ``can_frame``
                                               (``.../schema/*`` returns all)
==================================  =========  ===============================================

Every sample carries a Zenoh timestamp (``sample.timestamp``): the wall-clock
Unix time at which the loop handed it over (:meth:`TelemetryPublisher.offer`, at
the end of its cycle), in both time modes, stamped with this session's id. A
subscriber on a clock-synchronised machine measures loop -> subscriber latency
as its own ``time.time_ns()`` minus :func:`sample_unix_ns` ``(sample)``; the
payload's ``t_ns`` stays loop time (docs/records.md). The sessions built here
also turn Zenoh's timestamping on, so that nothing we put goes unstamped (a
receiving session with timestamping on restamps a sample stamped further in the
future than its clock allows, Zenoh's rule for its hybrid logical clock).

Every Zenoh config built here disables multicast scouting and uses the given
(default loopback ``tcp/127.0.0.1``) endpoints. A user's own Zenoh config file
(``zenoh_config_file``) is used as it is, except for the keys listed in
``zenoh_overrides`` (e.g. this robot's certificate paths or listen port on top
of ``configs/zenoh/secure/controller.json5``, the TLS + access-control config).
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

import zenoh

from spray_hil.errors import ConfigError
from spray_hil.frames import CanFrame
from spray_hil.hil_config import TelemetryConfig
from spray_hil.runtime.handoff import drain_until_closed
from spray_hil.schemas import SCHEMA_FILES, schema_bytes
from spray_hil.state import (
    LOOP_STATE_SCHEMA,
    FaultEvent,
    LoopState,
    StateRow,
    dumps_compact,
    row_to_json_bytes,
    state_from_row,
    to_json_bytes,
)
from spray_hil.state import FAULT_EVENT_SCHEMA, fault_to_json_dict

ROBOT_NAME_RE: Final = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
STATUS_SCHEMA: Final = "spray_hil.TelemetryStatus"
FAULT_QUEUE_SIZE: Final = 1024


def validate_robot_name(robot: str) -> str:
    """Return ``robot`` if it is safe as one key-expression chunk, else raise ConfigError."""
    if not isinstance(robot, str) or not ROBOT_NAME_RE.match(robot):
        raise ConfigError(
            f"telemetry: robot name {robot!r} must be 1-64 letters, digits, '_' or '-' "
            "(it becomes a Zenoh key-expression chunk; '/', '*', '$', '?', '#' are not allowed)"
        )
    return robot


def zenoh_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: Path | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A Zenoh config: the user's file as is, or ours (no multicast scouting, given endpoints).

    An empty ``listen`` is written explicitly: Zenoh's peer default would listen
    on every interface. ``overrides`` (config path -> JSON value) are set last.
    """
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"telemetry: Zenoh config file {path} does not exist")
        try:
            config = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise ConfigError(f"telemetry: Zenoh config file {path}: {exc}") from exc
        return _override(config, overrides, f" (on top of {path})")
    config = zenoh.Config()
    try:
        config.insert_json5("mode", json.dumps(mode))
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("listen/endpoints", json.dumps(list(listen) if mode == "peer" else []))
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        config.insert_json5("timestamping/enabled", "true")
    except zenoh.ZError as exc:
        raise ConfigError(f"telemetry: invalid Zenoh setting ({mode=}, {listen=}, {connect=}): "
                          f"{exc}") from exc
    return _override(config, overrides, "")


def _override(config: zenoh.Config, overrides: Mapping[str, Any] | None, where: str) -> zenoh.Config:
    for key, value in (overrides or {}).items():
        try:
            config.insert_json5(key, json.dumps(value))
        except (zenoh.ZError, TypeError, ValueError) as exc:
            raise ConfigError(f"telemetry: zenoh_overrides[{key!r}] = {value!r}{where}: {exc}") from exc
    return config


def open_session(config: zenoh.Config, what: str) -> zenoh.Session:
    """``zenoh.open`` with a ConfigError that says what was being opened."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise ConfigError(f"{what}: cannot open Zenoh session: {exc}") from exc


def zenoh_timestamp(unix_ns: int, stamp_id: zenoh.TimestampId) -> zenoh.Timestamp:
    """A Zenoh timestamp at wall-clock ``unix_ns`` carrying ``stamp_id`` (a session's id)."""
    seconds, nanos = divmod(max(0, unix_ns), 1_000_000_000)
    return zenoh.Timestamp(zenoh.NTP64(seconds, nanos), stamp_id)


def sample_unix_ns(sample: zenoh.Sample) -> int | None:
    """The Unix time (ns) a sample was stamped with, or None for an unstamped sample."""
    stamp = sample.timestamp
    return None if stamp is None else stamp.get_time_as_ntp64().as_nanos()


@dataclass(frozen=True, slots=True)
class TelemetryKeys:
    """The key expressions of one robot (see the module docstring table)."""

    state: str
    fault: str
    status: str
    config: str
    schema_prefix: str

    def schema(self, name: str) -> str:
        return f"{self.schema_prefix}/{name}"


def telemetry_keys(prefix: str, robot: str) -> TelemetryKeys:
    base = f"{prefix}/{validate_robot_name(robot)}"
    return TelemetryKeys(f"{base}/state", f"{base}/fault", f"{base}/status", f"{base}/config",
                         f"{base}/schema")


@dataclass(frozen=True, slots=True)
class TelemetryStats:
    """Counters since start; ``*_dropped`` exact once the publisher is idle or closed."""

    decimation: int
    offered: int
    published: int
    dropped: int
    errors: int
    faults_offered: int
    faults_published: int
    faults_dropped: int
    last_error: str


def _as_state(sample: LoopState | StateRow) -> LoopState:
    return sample if isinstance(sample, LoopState) else state_from_row(sample)


def _state_json(sample: LoopState | StateRow) -> bytes:
    # the loop hands rows: their JSON straight from the row, no LoopState built in between
    return to_json_bytes(sample) if isinstance(sample, LoopState) else row_to_json_bytes(sample)


class TelemetryPublisher:
    """Publishes decimated LoopState samples and fault events of one robot over Zenoh.

    A :class:`~spray_hil.sinks.LoopSink`: ``log_state``/``log_fault`` are
    :meth:`offer`/:meth:`offer_fault`; frames and events are not published.

    Thread model: :meth:`offer` and :meth:`offer_fault` run in the control
    loop's thread and never block; one background thread encodes and puts;
    queryables answer on Zenoh's threads.
    """

    def __init__(
        self,
        cfg: TelemetryConfig,
        robot: str,
        loop_rate_hz: float,
        *,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self._robot = validate_robot_name(robot)
        if not loop_rate_hz > 0:
            raise ConfigError(f"telemetry: loop_rate_hz must be > 0, got {loop_rate_hz!r}")
        self._cfg = cfg
        self._loop_rate_hz = float(loop_rate_hz)
        self._keys = telemetry_keys(cfg.key_prefix, robot)
        self._clock_ns = clock_ns
        self._wall_clock_ns = wall_clock_ns
        self._start_ns = clock_ns()
        self._every = max(1, round(loop_rate_hz / cfg.rate_hz))
        # samples offered per wake-up of the publishing thread: each wake-up costs the controller's
        # process more CPU than the encoding and the put that follow it (≈ 100 µs a sample one at
        # a time here, ≈ 35 µs five in a row: tools/bench_telemetry_thread.py); never more than the queue holds
        self._wake_every = max(1, min(int(cfg.max_delay_s * self._loop_rate_hz / self._every + 1e-9), cfg.queue_size))
        self._countdown = 1  # the first state goes out at once
        # (sample, wall-clock Unix ns when the loop handed it over): the Zenoh timestamp
        # a LoopState, or the row of one (spray_hil.state.ROW_FIELDS), built into one in this
        # publisher's thread: the loop's thread never builds the objects of a sample it publishes
        self._queue: deque[tuple[LoopState | StateRow, int]] = deque(maxlen=cfg.queue_size)
        self._faults: deque[tuple[FaultEvent, int]] = deque(maxlen=FAULT_QUEUE_SIZE)
        self._wake = threading.Event()
        self._latest: LoopState | StateRow | None = None
        self._last_fault: FaultEvent | None = None
        self._config_json: bytes | None = None
        self._offered = self._taken = self._published = self._errors = 0
        self._faults_offered = self._faults_taken = self._faults_published = 0
        self._last_error = ""
        self._closing = False
        self._closed = False
        self._session: zenoh.Session | None = None
        self._thread: threading.Thread | None = None
        if not cfg.enabled:
            self._closing = True
            return
        zconf = zenoh_config(mode=cfg.mode, listen=cfg.listen, connect=cfg.connect,
                             config_file=cfg.zenoh_config_file, overrides=cfg.zenoh_overrides)
        self._session = open_session(zconf, f"telemetry for robot {robot!r}")
        try:
            self._stamp_id = self._session.new_timestamp().get_id()
            self._declare(self._session)
        except zenoh.ZError as exc:
            self._session.close()
            raise ConfigError(f"telemetry: cannot declare key expressions under "
                              f"{cfg.key_prefix}/{robot}: {exc}") from exc
        self._thread = threading.Thread(target=self._run, name=f"telemetry-{robot}", daemon=True)
        self._thread.start()

    def _declare(self, session: zenoh.Session) -> None:
        json_enc = zenoh.Encoding.APPLICATION_JSON
        self._state_pub = session.declare_publisher(
            self._keys.state, encoding=json_enc.with_schema(LOOP_STATE_SCHEMA),
            congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA)
        # A separate, higher priority lane: a flood of states never queues ahead of a fault.
        self._fault_pub = session.declare_publisher(
            self._keys.fault, encoding=json_enc.with_schema(FAULT_EVENT_SCHEMA),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.INTERACTIVE_HIGH, express=True,
            reliability=zenoh.Reliability.RELIABLE)
        self._queryables = [
            session.declare_queryable(self._keys.status, self._answer_status),
            session.declare_queryable(self._keys.config, self._answer_config),
            session.declare_queryable(f"{self._keys.schema_prefix}/*", self._answer_schema),
        ]

    # ------------------------------------------------------------ loop side

    @property
    def robot(self) -> str:
        return self._robot

    @property
    def keys(self) -> TelemetryKeys:
        return self._keys

    def offer(self, state: LoopState) -> None:
        """Called every control cycle; O(1), never blocks, never raises."""
        self._latest = state
        self._countdown -= 1
        if self._countdown:
            return
        self._countdown = self._every
        if self._closing:
            return
        self._offered += 1
        self._queue.append((state, self._wall_clock_ns()))  # a full deque drops its oldest entry
        if self._offered % self._wake_every == 1 % self._wake_every:  # the first at once, then a batch each
            self._wake.set()

    def offer_row(self, row: StateRow) -> None:
        """:meth:`offer` of the LoopState whose row this is (spray_hil.state.ROW_FIELDS)."""
        self.offer(row)  # type: ignore[arg-type]  # the queue and the status take either

    def offer_fault(self, t_ns: int, source: str, code: str, reason: str) -> None:
        """Queue a fault event for publication (not decimated, never blocks)."""
        event = FaultEvent(t_ns, source, code, reason)
        self._last_fault = event
        if self._closing:
            return
        self._faults_offered += 1
        self._faults.append((event, self._wall_clock_ns()))
        self._wake.set()

    # ---- the LoopSink protocol (spray_hil/sinks.py): states and faults are what
    # telemetry carries; frames (bus rate) and supervisor events belong to the flight
    # log only, so a live viewer's link is never filled with them.
    log_state = offer
    log_state_row = offer_row
    log_fault = offer_fault

    def log_frame(self, direction: str, frame: CanFrame) -> None:
        """Not published: CAN frames are recorded by the flight log, not streamed."""

    def log_event(self, t_ns: int, name: str, data: Mapping[str, Any]) -> None:
        """Not published: events are recorded by the flight log, not streamed."""

    def set_config(self, config: Mapping[str, Any]) -> None:
        """The JSON answered at ``<prefix>/<robot>/config``."""
        try:
            self._config_json = json.dumps(config, allow_nan=False, separators=(",", ":")).encode()
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"telemetry: run configuration is not JSON-serialisable: {exc}") from exc

    def stats(self) -> TelemetryStats:
        taken, faults_taken = self._taken, self._faults_taken
        return TelemetryStats(
            decimation=self._every,
            offered=self._offered,
            published=self._published,
            dropped=max(0, self._offered - taken - len(self._queue)),
            errors=self._errors,
            faults_offered=self._faults_offered,
            faults_published=self._faults_published,
            faults_dropped=max(0, self._faults_offered - faults_taken - len(self._faults)),
            last_error=self._last_error,
        )

    def status(self) -> dict[str, Any]:
        """What the status queryable answers."""
        latest = None if self._latest is None else _as_state(self._latest)
        last_fault = self._last_fault
        summary = None
        if latest is not None:
            summary = {k: getattr(latest, k) for k in (
                "t_ns", "cycle", "controller", "scenario", "x_m", "y_m", "theta_rad",
                "position_error_m", "overruns", "safe_state", "fault")}
        return {
            "schema": STATUS_SCHEMA,
            "schema_version": 1,
            "robot": self._robot,
            "uptime_ns": self._clock_ns() - self._start_ns,
            "loop_rate_hz": self._loop_rate_hz,
            "rate_hz": self._cfg.rate_hz,
            "stats": asdict(self.stats()),
            "latest": summary,
            "last_fault": None if last_fault is None else fault_to_json_dict(last_fault),
        }

    # ------------------------------------------------------- background side

    def _run(self) -> None:
        drain_until_closed(self._wake, self._drain, lambda: self._closing)

    def _drain(self) -> None:
        while self._faults:
            event, fault_ns = self._faults.popleft()
            self._faults_taken += 1
            if self._put(self._fault_pub, lambda: dumps_compact(fault_to_json_dict(event)), fault_ns):
                self._faults_published += 1
        while self._queue:
            try:
                state, state_ns = self._queue.popleft()
            except IndexError:  # pragma: no cover - only this thread pops
                break
            self._taken += 1
            if self._put(self._state_pub, lambda: _state_json(state), state_ns):
                self._published += 1

    def _put(self, publisher: zenoh.Publisher, encode: Callable[[], bytes], unix_ns: int) -> bool:
        # Anything a bad sample or a broken session throws is counted, never
        # propagated: telemetry must not take the controller down.
        try:
            publisher.put(encode(), timestamp=zenoh_timestamp(unix_ns, self._stamp_id))
            return True
        except Exception as exc:  # noqa: BLE001 - see comment above
            self._errors += 1
            self._last_error = f"{type(exc).__name__}: {exc}"
            return False

    def _answer_status(self, query: zenoh.Query) -> None:
        self._reply(query, self._keys.status, lambda: dumps_compact(self.status()))

    def _answer_config(self, query: zenoh.Query) -> None:
        body = self._config_json
        if body is None:
            self._reply_err(query, "no run configuration has been set")
            return
        self._reply(query, self._keys.config, lambda: body)

    def _answer_schema(self, query: zenoh.Query) -> None:
        for name in SCHEMA_FILES:
            key = self._keys.schema(name)
            if query.key_expr.intersects(key):
                self._reply(query, key, lambda n=name: schema_bytes(n))

    def _reply(self, query: zenoh.Query, key: str, body: Callable[[], bytes]) -> None:
        try:
            query.reply(key, body(), encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:  # noqa: BLE001 - a bad query must not kill Zenoh's thread
            self._last_error = f"query {key}: {type(exc).__name__}: {exc}"

    def _reply_err(self, query: zenoh.Query, message: str) -> None:
        try:
            query.reply_err(json.dumps({"error": message}), encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:  # noqa: BLE001 - as in _reply
            self._last_error = f"query error reply: {type(exc).__name__}: {exc}"

    # ------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Publish what is queued, then close the session; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._closing = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._session is not None:
            for queryable in getattr(self, "_queryables", []):
                queryable.undeclare()
            self._session.close()

    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
