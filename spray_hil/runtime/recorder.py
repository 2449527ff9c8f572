"""MCAP flight recorder: every CAN frame, state sample, fault and event of a run.

The ``log_*`` methods are called from the control loop and never block: they
pack a compact struct record (:mod:`spray_hil.runtime.record_wire`) into the
cycle's batch, and :meth:`FlightRecorder.log_state` (the end of a cycle) hands
the batch to the recorder process in one non-blocking pipe write. When the pipe
is full (the recorder process fell behind) the batch is dropped and counted.
The recorder process (:mod:`spray_hil.runtime.recorder_proc`) encodes JSON and
writes an MCAP file that Foxglove opens directly:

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
``spray_hil.time`` the time base, ``spray_hil.stats`` the final counts.

One time base per file (docs/records.md): with ``time_mode="realtime"`` every
log_time and publish_time is wall-clock Unix ns taken when the record was
logged; with ``time_mode="lockstep"`` every record, frames included, is stamped
``start_unix_ns`` plus the loop time (``LoopState.t_ns``) of the cycle it
belongs to (the state logged at the end of that cycle). Payload times keep their
own clocks, named in each schema.

Durability: chunks are small and the file is flushed every ``flush_interval_s``.
The recorder process ends at EOF of its pipe, so when the controller's process
dies (even by SIGKILL) it still finishes the file; if both die at once, at most
the last fraction of a second is lost and :func:`spray_hil.runtime.recover.recover`
rewrites the rest into an indexed file. An OSError (disk full, I/O error) stops
the recorder and sets :attr:`FlightRecorder.failed_reason`; the loop's ``log_*``
calls then do nothing. A file object as target (tests, in-memory logs) is written
by the same code in a thread of this process instead.
"""

from __future__ import annotations

import fcntl
import io
import json
import os
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final, Literal

from spray_hil.errors import ConfigError, FrameError
from spray_hil.frames import CanFrame, RawFrame
from spray_hil.runtime import record_wire as wire
from spray_hil.runtime.record_messages import (  # noqa: F401 - re-exported: the file layout's names
    BASE_FRAME,
    ODOM_FRAME,
    TOPICS,
    can_frame_json,
    foxglove_schemas,
    pose_json,
    recorder_schemas,
    transform_json,
)
from spray_hil.runtime.recorder_proc import COMPRESSION, serve
from spray_hil.state import LoopState, StateRow, dumps_compact, row_of

KINDS: Final = wire.KINDS
_FRAME, _STATE, _FAULT, _EVENT = range(4)
_DIRECTION: Final = {"tx": 0, "rx": 1}
_pack_frame: Final = struct.Struct("<BIqBQIBB8s").pack  # record_wire's FRAME record
_FRAME_BODY_SIZE: Final = wire.FRAME_BODY.size
_F_SETPIPE_SZ: Final = 1031  # Linux fcntl: resize a pipe's buffer
#: pipe bytes per record of ``queue_size`` (a cycle is ~600 bytes: a state and 5 frames)
_BYTES_PER_RECORD: Final = 64
#: records in one batch at most: a loop that logs frames without states still writes
_MAX_BATCH: Final = 256


@dataclass(frozen=True, slots=True)
class RecorderStats:
    """Counts per kind (``frames``, ``states``, ``faults``, ``events``)."""

    written: Mapping[str, int]
    dropped: Mapping[str, int]
    encode_errors: int
    bytes_written: int
    failed_reason: str | None


class FlightRecorder:
    """Writes one MCAP flight log; see the module docstring for its layout and clocks.

    A :class:`~spray_hil.sinks.LoopSink`: the ``log_*`` methods are the protocol's.

    ``path`` may also be a binary file object (it is flushed, not closed).
    ``queue_size`` bounds what may wait for the recorder process (in records,
    ~64 bytes each, up to the pipe's maximum size). ``on_full="wait"`` makes
    ``log_*`` wait for room instead of dropping: for offline bursts (simulator,
    replay), never for the real-time loop. ``time_mode`` and ``start_unix_ns``
    choose the time base (default: real time, the run starting now).
    ``clock_ns`` stamps a frame whose own ``timestamp_ns`` is 0.
    ``send_interval_s``: a cycle's records wait in the loop's process until this long after the
    last pipe write (then all go in one write): a write per 1 ms cycle costs the loop a system
    call each time for nothing, as the recorder process reads every 50 ms anyway. What a
    SIGKILL of the loop's process alone loses grows by at most this much; a fault, an event and
    :meth:`close` send at once. 0 sends with every state.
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
        send_interval_s: float = 0.02,
        time_mode: Literal["realtime", "lockstep"] = "realtime",
        start_unix_ns: int | None = None,
    ) -> None:
        if queue_size < 1 or chunk_size < 1024 or pose_every < 1:
            raise ConfigError(f"recorder: need queue_size >= 1, chunk_size >= 1024, pose_every >= 1 "
                              f"(got {queue_size}, {chunk_size}, {pose_every})")
        if not flush_interval_s > 0 or not stats_interval_s > 0:
            raise ConfigError("recorder: flush_interval_s and stats_interval_s must be > 0")
        if on_full not in ("drop", "wait"):
            raise ConfigError(f"recorder: on_full must be 'drop' or 'wait', got {on_full!r}")
        if compression not in COMPRESSION:
            raise ConfigError(f"recorder: compression {compression!r} not one of "
                              f"{', '.join(COMPRESSION)}")
        if time_mode not in ("realtime", "lockstep"):
            raise ConfigError(f"recorder: time_mode must be 'realtime' or 'lockstep', got {time_mode!r}")
        if start_unix_ns is not None and (isinstance(start_unix_ns, bool) or not isinstance(start_unix_ns, int)
                                          or start_unix_ns < 0):
            raise ConfigError(f"recorder: start_unix_ns must be a non-negative int, got {start_unix_ns!r}")
        try:
            config_text = json.dumps(config_json, allow_nan=False, indent=2, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"recorder: config_json is not JSON-serialisable: {exc}") from exc
        self.time_mode = time_mode
        self.start_unix_ns = time.time_ns() if start_unix_ns is None else start_unix_ns
        self._stamp: Callable[[], int] = time.time_ns if time_mode == "realtime" else _by_cycle
        self._clock_ns = clock_ns
        self._wait_when_full = on_full == "wait"
        self._batch: list[bytes | tuple[int, StateRow] | tuple[int, int, int, Sequence[RawFrame]]] = []
        # records, and states' rows and frames to pack (_packed)
        self._packer = wire.StatePacker()  # for a batch packed in this process (_packed_here)
        self._deferred = False  # the batch holds rows or frames still to pack (_packed)
        self._batch_counts = [0, 0, 0, 0]
        self._batch_limit = min(queue_size, _MAX_BATCH)
        if not 0 <= send_interval_s <= 1.0:
            raise ConfigError(f"recorder: send_interval_s must be within 0..1 s, got {send_interval_s!r}")
        self._send_interval_ns = int(send_interval_s * 1e9)
        self._next_send_ns = 0
        self._tail = b""  # the rest of a batch the pipe took only in part
        self._written = [0, 0, 0, 0]
        self._dropped = [0, 0, 0, 0]
        self._encode_errors = 0  # loop side; the recorder process reports its own
        self._proc_encode_errors = 0
        self._counts_sent = True
        self._bytes_written = 0
        self._failed_reason: str | None = None
        self._stopped = False  # checked by log_*: set on close or failure
        self._closed = False
        self._final = threading.Event()
        settings = {"config_text": config_text, "dbc_text": dbc_text, "chunk_size": chunk_size,
                    "flush_interval_s": flush_interval_s, "stats_interval_s": stats_interval_s,
                    "pose_every": pose_every, "compression": compression, "time_mode": time_mode,
                    "start_unix_ns": self.start_unix_ns}
        target: IO[bytes] | None = None
        if isinstance(path, (str, Path)):
            self.path: Path | None = Path(path)
            try:
                target = open(self.path, "wb")  # noqa: SIM115 - its fd goes to the recorder process
            except OSError as exc:
                raise ConfigError(f"recorder: cannot create {self.path}: {exc}") from exc
        else:
            self.path = None
        read_fd, self._fd = os.pipe()
        try:
            fcntl.fcntl(self._fd, _F_SETPIPE_SZ, _pipe_size(queue_size))
        except OSError:
            pass  # the default size (64 KiB) still works, it only drops sooner
        self._proc: subprocess.Popen[bytes] | None = None
        if target is not None:
            status_r, status_w = os.pipe()
            try:
                self._proc = subprocess.Popen(
                    [sys.executable, "-m", "spray_hil.runtime.recorder_proc", str(read_fd),
                     str(target.fileno()), str(status_w), str(os.getpid())],
                    pass_fds=(read_fd, target.fileno(), status_w), stdin=subprocess.DEVNULL)
            except OSError as exc:
                raise ConfigError(f"recorder: cannot start the recorder process: {exc}") from exc
            finally:
                target.close()
                os.close(read_fd)
                os.close(status_w)
            self._status_thread = threading.Thread(target=self._read_status, args=(status_r,),
                                                   name="flight-recorder-status", daemon=True)
        else:
            # mcap wraps a raw stream in a BufferedWriter it never flushes at
            # finish(); wrapping it here keeps that buffer ours to flush.
            stream = io.BufferedWriter(path) if isinstance(path, io.RawIOBase) else path  # type: ignore[arg-type]
            self._status_thread = threading.Thread(
                target=self._serve_in_thread, args=(read_fd, stream), name="flight-recorder", daemon=True)
        self._status_thread.start()
        self._write_all(wire.pack_hello(settings))  # before the pipe is non-blocking
        os.set_blocking(self._fd, self._wait_when_full)

    # ------------------------------------------------------------ loop side

    def log_frame(self, direction: str, frame: CanFrame) -> None:
        """Record one CAN frame; ``direction`` is "tx" or "rx"."""
        if self._stopped:
            return
        code = _DIRECTION.get(direction)
        if code is None:
            raise FrameError(f"recorder: frame direction must be 'tx' or 'rx', got {direction!r}")
        try:
            # the body of wire.pack_frame, inlined: 5 frames a cycle on the loop's thread
            record = _pack_frame(wire.FRAME, _FRAME_BODY_SIZE, self._stamp(), code,
                                 frame.timestamp_ns or self._clock_ns(), frame.arbitration_id,
                                 (frame.is_extended_id and 1) | (frame.is_remote_frame and 2)
                                 | (frame.is_error_frame and 4), len(frame.data), frame.data)
        except Exception:  # noqa: BLE001 - counted; the loop goes on
            self._encode_errors += 1
            self._counts_sent = False
            return
        batch = self._batch
        batch.append(record)
        self._batch_counts[_FRAME] += 1
        if len(batch) >= self._batch_limit:
            self._send()

    def log_raw_frames(self, direction: str, timestamp_ns: int, frames: Sequence[RawFrame]) -> None:
        """Record frames sent or read together at ``timestamp_ns`` (:data:`~spray_hil.frames.RawFrame`
        tuples, as a raw-frame bus carries them; their own stamps are not used): one call a batch.

        The frames are packed with the batch when it is sent (:meth:`_packed`), as the states' rows
        are: the caller hands them over and must not change the sequence afterwards. A frame with
        a flag bit (extended, remote, error) is packed as :meth:`log_frame` packs it; one classical
        CAN cannot carry is counted as an encode error, like any record that cannot be packed.
        """
        if self._stopped:
            return
        code = _DIRECTION.get(direction)
        if code is None:
            raise FrameError(f"recorder: frame direction must be 'tx' or 'rx', got {direction!r}")
        batch = self._batch
        batch.append((self._stamp(), code, timestamp_ns or self._clock_ns(), frames))
        self._deferred = True
        self._batch_counts[_FRAME] += len(frames)
        if len(batch) >= self._batch_limit:
            self._send()

    def log_state(self, state: LoopState) -> None:
        """Record the cycle's state and hand the cycle's batch to the recorder process."""
        try:
            row = row_of(state)
        except AttributeError:  # not a LoopState: counted as the packer would count it
            row = None
        self.log_state_row(row)  # type: ignore[arg-type]

    def log_state_row(self, row: StateRow) -> None:
        """:meth:`log_state` of the LoopState whose row (spray_hil.state.ROW_FIELDS) this is (the loop's path)."""
        if self._stopped:
            return
        # packed with the batch when it is sent (_packed): a few rows in a row stay in the caches
        self._batch.append((self._stamp(), row))
        self._deferred = True
        self._batch_counts[_STATE] += 1
        if self._send_interval_ns:
            now = time.monotonic_ns()
            if now < self._next_send_ns:
                return
            self._next_send_ns = now + self._send_interval_ns
        self._send()

    def log_fault(self, t_ns: int, source: str, code: str, reason: str) -> None:
        if self._stopped:
            return
        self._append(_FAULT, lambda: wire.pack_fault(self._stamp(), t_ns, source, code, reason))
        self._send()  # a fault must not wait for the next state

    def log_event(self, t_ns: int, name: str, data: Mapping[str, Any]) -> None:
        """Record a named event; ``data`` must be JSON-serialisable (else counted as encode error)."""
        if self._stopped:
            return
        self._append(_EVENT, lambda: wire.pack_event(
            self._stamp(), t_ns, name, dumps_compact(dict(data)).decode()))
        self._send()

    def _append(self, kind: int, pack: Callable[[], bytes]) -> None:
        try:
            self._batch.append(pack())
            self._batch_counts[kind] += 1
        except Exception:  # noqa: BLE001 - counted; the loop goes on
            self._encode_errors += 1
            self._counts_sent = False

    def _send(self) -> None:
        """One pipe write for the batch; drop it (counted) if the recorder process is behind."""
        if not self._batch:
            return
        counts = self._batch_counts
        data = self._packed()
        self._batch.clear()
        self._batch_counts = [0, 0, 0, 0]
        if self._wait_when_full:
            self._write_all(self._counts_record() + data)
            return
        try:
            if self._tail:
                self._tail = self._tail[os.write(self._fd, self._tail):]
                if self._tail:
                    raise BlockingIOError
            head = b"" if self._counts_sent else self._counts_record()
            n = os.write(self._fd, head + data)
            self._counts_sent = True
            self._tail = (head + data)[n:]
        except BlockingIOError:
            for kind, n in enumerate(counts):
                self._dropped[kind] += n
            self._counts_sent = False
        except OSError:
            self._stopped = True  # the recorder process is gone; its status says why

    def _packed(self) -> bytes:
        """The batch as bytes: one BATCH record where it holds states' rows or frames still to pack (the
        recorder process packs them), else its records as they are."""
        batch = self._batch
        if self._deferred:
            self._deferred = False
            record = wire.pack_batch(batch)
            if record is not None:
                return record
            return self._packed_here()
        return b"".join(batch)  # type: ignore[arg-type]

    def _packed_here(self) -> bytes:
        """:meth:`_packed` in this process, for a batch msgpack cannot write: what cannot be packed is counted."""
        data, rows_failed, frames_failed, _ = wire.pack_items(self._batch, self._packer)
        for kind, failed in ((_STATE, rows_failed), (_FRAME, frames_failed)):
            for _ in range(failed):
                self._not_packed(kind)
        return data

    def _not_packed(self, kind: int) -> None:
        """A deferred record that could not be packed: an encode error, no longer in the batch's counts."""
        self._encode_errors += 1
        self._counts_sent = False
        self._batch_counts[kind] -= 1

    def _counts_record(self) -> bytes:
        return wire.pack_counts(self._dropped, self._encode_errors)

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        try:
            while view:
                try:
                    view = view[os.write(self._fd, view):]
                except BlockingIOError:
                    time.sleep(0.001)  # only at close: the recorder process drains the pipe
        except OSError:
            self._stopped = True

    # ------------------------------------------------------- status from writer

    def _read_status(self, fd: int) -> None:
        with open(fd, "rb") as f:
            for line in f:
                try:
                    self._update(json.loads(line))
                except ValueError:
                    continue
        if not self._final.is_set() and self._failed_reason is None and not self._closed:
            self._failed_reason = "the recorder process ended unexpectedly"
            self._stopped = True
        self._final.set()

    def _serve_in_thread(self, read_fd: int, stream: IO[bytes]) -> None:
        try:
            serve(read_fd, stream, self._update, close_stream=False)
        finally:
            os.close(read_fd)
            self._final.set()

    def _update(self, status: dict[str, Any]) -> None:
        self._written = list(status["written"])
        self._proc_encode_errors = int(status["encode_errors"])
        self._bytes_written = int(status["bytes"])
        if status.get("failed"):
            self._failed_reason = status["failed"]
            self._stopped = True
        if status.get("final"):
            self._final.set()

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
            encode_errors=self._encode_errors + self._proc_encode_errors,
            bytes_written=self._bytes_written,
            failed_reason=self._failed_reason,
        )

    # ------------------------------------------------------------ lifecycle

    def close(self, timeout_s: float = 30.0) -> None:
        """Write what is batched, let the recorder process finish the file; safe to call twice."""
        if self._closed:
            return
        if not self._stopped:
            os.set_blocking(self._fd, True)
            data = self._packed()  # first: a state that cannot be packed is in the counts record
            self._write_all(self._tail + data + self._counts_record())
        self._batch.clear()
        self._closed = True
        self._stopped = True
        os.close(self._fd)
        done = self._final.wait(timeout_s)
        if self._proc is not None:
            try:
                self._proc.wait(max(0.1, timeout_s if done else 0.1))
            except subprocess.TimeoutExpired:
                done = False
        self._status_thread.join(1.0 if done else 0.1)
        if not done and self._failed_reason is None:
            self._failed_reason = f"writer did not finish within {timeout_s} s"

    def __enter__(self) -> FlightRecorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _by_cycle() -> int:
    return wire.STAMP_BY_CYCLE


def _pipe_size(queue_size: int) -> int:
    try:
        limit = int(Path("/proc/sys/fs/pipe-max-size").read_text())
    except (OSError, ValueError):
        limit = 1 << 20
    return max(4096, min(limit, queue_size * _BYTES_PER_RECORD))
