"""MCAP flight recorder: every CAN frame, state sample, fault and event of a run.

The ``log_*`` methods are called from the control loop and never block: they
append a tuple to a bounded queue (when it is full the new record is dropped and
counted). One writer thread encodes JSON and writes an MCAP file that Foxglove
opens directly:

=====================  ==========================  ===================================
topic                  schema (jsonschema)         content
=====================  ==========================  ===================================
``/can/frames``        ``spray_hil.CanFrame``      every frame with t_ns and tx/rx
``/state``             ``spray_hil.LoopState``     every LoopState logged
``/pose``              ``foxglove.PoseInFrame``    robot pose in ``odom`` (every
                                                   ``pose_every``-th state)
``/reference_pose``    ``foxglove.PoseInFrame``    reference pose, same rate
``/tf``                ``foxglove.FrameTransform`` ``odom`` -> ``base_link``, same rate
``/faults``            ``spray_hil.FaultEvent``    faults
``/events``            ``spray_hil.Event``         named events with a JSON object
``/recorder/stats``    ``spray_hil.RecorderStats`` counts written/dropped, every
                                                   ``stats_interval_s`` and at close
=====================  ==========================  ===================================

Metadata ``spray_hil.config`` (key ``json``) and attachment ``config.json`` hold
the run configuration, attachment ``can.dbc`` the DBC, metadata
``spray_hil.stats`` the final counts. Log time of every message is the
record's own ``t_ns`` (the caller's clock; a frame stamped 0 gets ``clock_ns()``).

Durability: chunks are small and the file is flushed every
``flush_interval_s``, so a SIGKILL loses at most the last fraction of a second;
:func:`spray_hil.runtime.logread.read_log` reads such a truncated file.
An OSError (disk full, I/O error) stops the recorder and sets
:attr:`FlightRecorder.failed_reason`; the loop's ``log_*`` calls then do nothing.
"""

from __future__ import annotations

import io
import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final, Literal

from mcap.writer import CompressionType, Writer

from spray_hil import __version__
from spray_hil.errors import ConfigError, FrameError
from spray_hil.frames import CanFrame
from spray_hil.schemas import generate_schemas
from spray_hil.state import FaultEvent, LoopState, dumps_compact, fault_to_json_dict, to_json_bytes

KINDS: Final = ("frames", "states", "faults", "events")
_FRAME, _STATE, _FAULT, _EVENT = range(4)
_COMPRESSION: Final = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                       "none": CompressionType.NONE}
ODOM_FRAME: Final = "odom"
BASE_FRAME: Final = "base_link"


# ------------------------------------------------------------------ schemas

def _time(description: str) -> dict[str, Any]:
    return {"type": "object", "title": "time", "description": description, "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}


def _numbers(title: str, description: str, names: str) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object",
            "properties": {n: {"type": "number"} for n in names}}


def foxglove_schemas() -> dict[str, dict[str, Any]]:
    """foxglove.PoseInFrame and foxglove.FrameTransform as Foxglove publishes them (JSON Schema)."""
    position = _numbers("foxglove.Vector3", "Point denoting position in 3D space", "xyz")
    orientation = _numbers("foxglove.Quaternion", "Quaternion denoting orientation in 3D space",
                           "xyzw")
    pose_in_frame = {
        "title": "foxglove.PoseInFrame",
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _time("Timestamp of pose"),
            "frame_id": {"type": "string",
                         "description": "Frame of reference for pose position and orientation"},
            "pose": {"title": "foxglove.Pose", "description": "Pose in 3D space", "type": "object",
                     "properties": {"position": position, "orientation": orientation}},
        },
    }
    frame_transform = {
        "title": "foxglove.FrameTransform",
        "description": "A transform between two reference frames in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _time("Timestamp of transform"),
            "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
            "child_frame_id": {"type": "string", "description": "Name of the child frame"},
            "translation": {**position, "description": "Translation component of the transform"},
            "rotation": {**orientation, "description": "Rotation component of the transform"},
        },
    }
    return {"foxglove.PoseInFrame": pose_in_frame, "foxglove.FrameTransform": frame_transform}


def _counts_schema() -> dict[str, Any]:
    return {"type": "object", "properties": {k: {"type": "integer", "minimum": 0} for k in KINDS}}


def recorder_schemas() -> dict[str, dict[str, Any]]:
    """Every schema the recorder registers, by schema name (Foxglove-readable dialect)."""
    ours = generate_schemas(foxglove=True)
    schemas = {s["title"]: s for s in ours.values()}
    schemas.update(foxglove_schemas())
    schemas["spray_hil.Event"] = {"title": "spray_hil.Event", "type": "object", "properties": {
        "t_ns": {"type": "integer"}, "name": {"type": "string"},
        "data": {"type": "object", "properties": {}}}}
    schemas["spray_hil.RecorderStats"] = {"title": "spray_hil.RecorderStats", "type": "object",
                                          "properties": {
        "t_ns": {"type": "integer"}, "final": {"type": "boolean"},
        "written": _counts_schema(), "dropped": _counts_schema(),
        "encode_errors": {"type": "integer", "minimum": 0}}}
    return schemas


TOPICS: Final = {
    "/can/frames": "spray_hil.CanFrame", "/state": "spray_hil.LoopState",
    "/pose": "foxglove.PoseInFrame", "/reference_pose": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransform", "/faults": "spray_hil.FaultEvent",
    "/events": "spray_hil.Event", "/recorder/stats": "spray_hil.RecorderStats",
}


# ----------------------------------------------------------------- encoders

def can_frame_json(direction: str, t_ns: int, frame: CanFrame) -> bytes:
    """The ``spray_hil.CanFrame`` JSON of one frame (hand-formatted: it is the hottest record)."""
    return (
        '{"schema":"spray_hil.CanFrame","schema_version":1,'
        f'"t_ns":{t_ns},"direction":"{direction}","id":{frame.arbitration_id},'
        f'"extended":{"true" if frame.is_extended_id else "false"},'
        f'"rtr":{"true" if frame.is_remote_frame else "false"},'
        f'"error":{"true" if frame.is_error_frame else "false"},'
        f'"dlc":{len(frame.data)},"data":"{frame.data.hex()}"}}'
    ).encode()


def _stamp(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(max(0, t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _quaternion(yaw_rad: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw_rad / 2.0), "w": math.cos(yaw_rad / 2.0)}


def pose_json(t_ns: int, x_m: float, y_m: float, yaw_rad: float) -> bytes:
    """A foxglove.PoseInFrame in ``odom`` (planar: z = 0, rotation about z)."""
    return dumps_compact({"timestamp": _stamp(t_ns), "frame_id": ODOM_FRAME, "pose": {
        "position": {"x": x_m, "y": y_m, "z": 0.0}, "orientation": _quaternion(yaw_rad)}})


def transform_json(t_ns: int, x_m: float, y_m: float, yaw_rad: float) -> bytes:
    """A foxglove.FrameTransform ``odom`` -> ``base_link``."""
    return dumps_compact({"timestamp": _stamp(t_ns), "parent_frame_id": ODOM_FRAME,
                          "child_frame_id": BASE_FRAME,
                          "translation": {"x": x_m, "y": y_m, "z": 0.0},
                          "rotation": _quaternion(yaw_rad)})


@dataclass(frozen=True, slots=True)
class RecorderStats:
    """Counts per kind (``frames``, ``states``, ``faults``, ``events``)."""

    written: Mapping[str, int]
    dropped: Mapping[str, int]
    encode_errors: int
    bytes_written: int
    failed_reason: str | None


class FlightRecorder:
    """Writes one MCAP flight log; see the module docstring for its layout.

    A :class:`~spray_hil.sinks.LoopSink`: the ``log_*`` methods are the protocol's.

    ``path`` may also be a binary file object (it is flushed, not closed).
    Drop counts are exact with one producer thread per record kind.
    ``on_full="wait"`` makes ``log_*`` wait for room instead of dropping: for
    offline bursts (simulator, replay), never for the real-time loop.
    """

    def __init__(
        self,
        path: str | Path | IO[bytes],
        *,
        config_json: Mapping[str, Any],
        dbc_text: str | None,
        queue_size: int = 65536,
        chunk_size: int = 128 * 1024,
        flush_interval_s: float = 0.25,
        stats_interval_s: float = 1.0,
        pose_every: int = 10,
        compression: Literal["zstd", "lz4", "none"] = "zstd",
        on_full: Literal["drop", "wait"] = "drop",
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        if queue_size < 1 or chunk_size < 1024 or pose_every < 1:
            raise ConfigError(f"recorder: need queue_size >= 1, chunk_size >= 1024, pose_every >= 1 "
                              f"(got {queue_size}, {chunk_size}, {pose_every})")
        if not flush_interval_s > 0 or not stats_interval_s > 0:
            raise ConfigError("recorder: flush_interval_s and stats_interval_s must be > 0")
        if on_full not in ("drop", "wait"):
            raise ConfigError(f"recorder: on_full must be 'drop' or 'wait', got {on_full!r}")
        if compression not in _COMPRESSION:
            raise ConfigError(f"recorder: compression {compression!r} not one of "
                              f"{', '.join(_COMPRESSION)}")
        try:
            self._config_text = json.dumps(config_json, allow_nan=False, indent=2, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"recorder: config_json is not JSON-serialisable: {exc}") from exc
        self._dbc_text = dbc_text
        self._maxlen = queue_size
        self._wait_when_full = on_full == "wait"
        self._pose_every = pose_every
        self._flush_interval_s = flush_interval_s
        self._stats_interval_s = stats_interval_s
        self._clock_ns = clock_ns
        self._queue: deque[tuple[Any, ...]] = deque()
        self._written = [0, 0, 0, 0]
        self._dropped = [0, 0, 0, 0]
        self._encode_errors = 0
        self._bytes_written = 0
        self._failed_reason: str | None = None
        self._stopped = False  # checked by log_*: set on close or failure
        self._stopping = False
        self._closed = False
        self._states_seen = 0
        if isinstance(path, (str, Path)):
            self.path: Path | None = Path(path)
            try:
                self._stream: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in _run
            except OSError as exc:
                raise ConfigError(f"recorder: cannot create {self.path}: {exc}") from exc
            self._owns_stream = True
        else:
            self.path = None
            # mcap wraps a raw stream in a BufferedWriter it never flushes at
            # finish(); wrapping it here keeps that buffer ours to flush.
            self._stream = io.BufferedWriter(path) if isinstance(path, io.RawIOBase) else path
            self._owns_stream = False
        self._writer = Writer(self._stream, chunk_size=chunk_size,
                              compression=_COMPRESSION[compression])
        self._channels: dict[str, int] = {}
        self._thread = threading.Thread(target=self._run, name="flight-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ loop side

    def log_frame(self, direction: str, frame: CanFrame) -> None:
        """Record one CAN frame; ``direction`` is "tx" or "rx"."""
        if self._stopped:
            return
        if direction != "tx" and direction != "rx":
            raise FrameError(f"recorder: frame direction must be 'tx' or 'rx', got {direction!r}")
        if len(self._queue) >= self._maxlen and not self._room(_FRAME):
            return
        self._queue.append((_FRAME, direction, frame))

    def log_state(self, state: LoopState) -> None:
        if self._stopped:
            return
        if len(self._queue) >= self._maxlen and not self._room(_STATE):
            return
        self._queue.append((_STATE, state))

    def log_fault(self, t_ns: int, source: str, code: str, reason: str) -> None:
        if self._stopped:
            return
        if len(self._queue) >= self._maxlen and not self._room(_FAULT):
            return
        self._queue.append((_FAULT, t_ns, source, code, reason))

    def log_event(self, t_ns: int, name: str, data: Mapping[str, Any]) -> None:
        """Record a named event; ``data`` must be JSON-serialisable (else counted as encode error)."""
        if self._stopped:
            return
        if len(self._queue) >= self._maxlen and not self._room(_EVENT):
            return
        self._queue.append((_EVENT, t_ns, name, dict(data)))

    def _room(self, kind: int) -> bool:
        """The queue is full: drop (counted) or, with on_full="wait", wait for the writer."""
        if self._wait_when_full:
            while len(self._queue) >= self._maxlen and not self._stopped:
                time.sleep(0.001)
            if not self._stopped:
                return True
        self._dropped[kind] += 1
        return False

    @property
    def failed(self) -> bool:
        """True once a write error stopped the recorder."""
        return self._failed_reason is not None

    @property
    def failed_reason(self) -> str | None:
        return self._failed_reason

    def stats(self) -> RecorderStats:
        return RecorderStats(
            written=dict(zip(KINDS, self._written)),
            dropped=dict(zip(KINDS, self._dropped)),
            encode_errors=self._encode_errors,
            bytes_written=self._bytes_written,
            failed_reason=self._failed_reason,
        )

    # --------------------------------------------------------- writer thread

    def _run(self) -> None:
        try:
            self._begin()
            now = time.monotonic()
            next_flush = now + self._flush_interval_s
            next_stats = now + self._stats_interval_s
            while True:
                n = self._drain(256)
                now = time.monotonic()
                if now >= next_stats:
                    self._write_stats(final=False)
                    next_stats = now + self._stats_interval_s
                if now >= next_flush:
                    self._flush()
                    next_flush = now + self._flush_interval_s
                if n == 0:
                    if self._stopping and not self._queue:
                        break
                    time.sleep(0.002)
                else:
                    # Hand the GIL back between batches so a backlog never
                    # holds the control loop off for a whole switch interval.
                    time.sleep(0)
            self._end()
        except OSError as exc:
            self._fail(f"write error: {exc}")
        except Exception as exc:  # noqa: BLE001 - the loop must keep controlling
            self._fail(f"recorder internal error: {type(exc).__name__}: {exc}")

    def _begin(self) -> None:
        w = self._writer
        w.start(profile="", library=f"spray-hil {__version__}")
        schema_ids = {
            name: w.register_schema(name=name, encoding="jsonschema",
                                    data=json.dumps(schema, separators=(",", ":")).encode())
            for name, schema in recorder_schemas().items()
        }
        for topic, schema_name in TOPICS.items():
            self._channels[topic] = w.register_channel(topic=topic, message_encoding="json",
                                                       schema_id=schema_ids[schema_name])
        now_unix = time.time_ns()
        log_now = max(0, self._clock_ns())
        w.add_metadata("spray_hil.config", {"json": self._config_text})
        w.add_metadata("spray_hil.recording", {
            "writer": f"spray-hil {__version__}", "created_unix_ns": str(now_unix),
            "log_clock_at_start_ns": str(log_now), "pose_every": str(self._pose_every)})
        w.add_attachment(create_time=now_unix, log_time=log_now, name="config.json",
                         media_type="application/json", data=self._config_text.encode())
        if self._dbc_text is not None:
            w.add_attachment(create_time=now_unix, log_time=log_now, name="can.dbc",
                             media_type="text/x-dbc", data=self._dbc_text.encode())
        self._stream.flush()

    def _drain(self, limit: int) -> int:
        q = self._queue
        add = self._writer.add_message
        ch = self._channels
        n = 0
        while q and n < limit:
            item = q.popleft()
            n += 1
            kind = item[0]
            try:
                records = self._encode(kind, item)
            except Exception:  # noqa: BLE001 - a bad record is skipped; nothing was written yet
                self._encode_errors += 1
                continue
            for topic, t_ns, payload in records:
                t = max(0, t_ns)
                add(channel_id=ch[topic], log_time=t, publish_time=t, data=payload)
            self._written[kind] += 1
        return n

    def _encode(self, kind: int, item: tuple[Any, ...]) -> list[tuple[str, int, bytes]]:
        if kind == _FRAME:
            _, direction, frame = item
            t_ns = frame.timestamp_ns or self._clock_ns()
            return [("/can/frames", t_ns, can_frame_json(direction, t_ns, frame))]
        if kind == _STATE:
            state: LoopState = item[1]
            t = state.t_ns
            records = [("/state", t, to_json_bytes(state))]
            self._states_seen += 1
            if self._states_seen % self._pose_every == 1 or self._pose_every == 1:
                records += [
                    ("/pose", t, pose_json(t, state.x_m, state.y_m, state.theta_rad)),
                    ("/reference_pose", t,
                     pose_json(t, state.ref_x_m, state.ref_y_m, state.ref_theta_rad)),
                    ("/tf", t, transform_json(t, state.x_m, state.y_m, state.theta_rad)),
                ]
            return records
        if kind == _FAULT:
            _, t_ns, source, code, reason = item
            event = FaultEvent(t_ns, str(source), str(code), str(reason))
            return [("/faults", t_ns, dumps_compact(fault_to_json_dict(event)))]
        _, t_ns, name, data = item
        return [("/events", t_ns, dumps_compact({"t_ns": t_ns, "name": str(name), "data": data}))]

    def _stats_json(self, final: bool) -> tuple[int, bytes]:
        t_ns = max(0, self._clock_ns())
        return t_ns, dumps_compact({
            "t_ns": t_ns, "final": final,
            "written": dict(zip(KINDS, self._written)),
            "dropped": dict(zip(KINDS, self._dropped)),
            "encode_errors": self._encode_errors})

    def _write_stats(self, final: bool) -> None:
        t_ns, payload = self._stats_json(final)
        self._writer.add_message(channel_id=self._channels["/recorder/stats"], log_time=t_ns,
                                 publish_time=t_ns, data=payload)

    def _flush(self) -> None:
        self._writer.flush()
        self._bytes_written = self._stream.tell()

    def _end(self) -> None:
        self._write_stats(final=True)
        self._writer.add_metadata("spray_hil.stats", {
            **{f"written_{k}": str(v) for k, v in zip(KINDS, self._written)},
            **{f"dropped_{k}": str(v) for k, v in zip(KINDS, self._dropped)},
            "encode_errors": str(self._encode_errors)})
        self._writer.finish()
        self._stream.flush()
        self._bytes_written = self._stream.tell()
        if self._owns_stream:
            self._stream.close()

    def _fail(self, reason: str) -> None:
        self._failed_reason = reason
        self._stopped = True
        self._queue.clear()
        if self._owns_stream:
            try:
                self._stream.close()
            except OSError:
                pass  # the buffered tail cannot be written either; the reason is recorded

    # ------------------------------------------------------------ lifecycle

    def close(self, timeout_s: float = 30.0) -> None:
        """Write what is queued, finish the file (summary, stats); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stopped = True
        self._stopping = True
        self._thread.join(timeout_s)
        if self._thread.is_alive() and self._failed_reason is None:
            self._failed_reason = f"writer did not finish within {timeout_s} s"

    def __enter__(self) -> FlightRecorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
