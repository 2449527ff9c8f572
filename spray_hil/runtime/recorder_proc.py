"""The recorder process: reads the loop's struct records from a pipe, writes the MCAP file.

Started by :class:`spray_hil.runtime.recorder.FlightRecorder` as
``python -m spray_hil.runtime.recorder_proc RECORDS_FD FILE_FD STATUS_FD PARENT_PID``
(the same :func:`serve` runs in a thread when the target is a file object).
All JSON encoding and MCAP framing happen here, off the control loop's process
and its GIL. The file layout is in :mod:`spray_hil.runtime.recorder`; the
clocks are in docs/records.md.

It ends when the record pipe reports EOF (the loop closed it, or the loop's
process died: the kernel closes its end) or when its parent is gone, and then
finishes the file (summary, indexes): a SIGKILLed controller leaves a complete
file. SIGINT and SIGTERM are ignored: a Ctrl-C reaches the whole process group,
and the loop must be the one to decide when recording ends. A status line (JSON)
goes to STATUS_FD after every flush and at the end.
"""

from __future__ import annotations

import fcntl
import json
from operator import itemgetter
import os
import select
import signal
import sys
import time
from collections.abc import Callable
from typing import IO, Any, Final

from mcap.writer import CompressionType

from spray_hil import __version__
from spray_hil.runtime import record_wire as wire
from spray_hil.runtime.mcap_writer import FastWriter
from spray_hil.runtime.record_messages import (
    TOPICS,
    frame_record_json,
    pose_json,
    recorder_schemas,
    state_values_json,
    transform_json,
)
from spray_hil.state import dumps_compact, fault_to_json_dict

COMPRESSION: Final = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                      "none": CompressionType.NONE}
#: zstd level of the chunks: 1 costs ~60 % of the library's 3 and, on these records, is no
#: larger (docs/performance.md "Recorder")
ZSTD_LEVEL: Final = 1
TIME_BASES: Final = {
    "realtime": "unix_ns: every log_time and publish_time is wall-clock Unix time (ns) when the "
                "record was logged",
    "lockstep": "lockstep_unix_ns: every log_time and publish_time is start_unix_ns plus the loop "
                "time (simulated, ns) of the cycle the record belongs to",
}


_T_NS: Final = wire.STATE_NUMBER_INDEX["t_ns"]
_pose_numbers: Final = itemgetter(*(wire.STATE_NUMBER_INDEX[n] for n in (
    "x_m", "y_m", "theta_rad", "ref_x_m", "ref_y_m", "ref_theta_rad")))


class McapRecordWriter:
    """Turns struct records into MCAP messages on one time base; raises OSError on write errors."""

    def __init__(self, stream: IO[bytes], settings: dict[str, Any]) -> None:
        self._stream = stream
        self._pose_every = int(settings["pose_every"])
        self._lockstep = settings["time_mode"] == "lockstep"
        self._start_unix_ns = int(settings["start_unix_ns"])
        self._settings = settings
        self._writer = FastWriter(stream, chunk_size=int(settings["chunk_size"]),
                                  compression=COMPRESSION[settings["compression"]], zstd_level=ZSTD_LEVEL)
        self._channels: dict[str, int] = {}
        self.written = [0, 0, 0, 0]
        self.loop_dropped = [0, 0, 0, 0]
        self.loop_encode_errors = 0
        self.encode_errors = 0
        self._states_seen = 0
        self._last_t = self._start_unix_ns
        # lockstep: records of the current cycle wait for its state, which carries the time
        self._pending: list[tuple[int, bytes]] = []
        self._packer = wire.StatePacker()  # a BATCH's rows, packed here instead of in the loop's process

    def begin(self) -> None:
        w, s = self._writer, self._settings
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
        w.add_metadata("spray_hil.config", {"json": s["config_text"]})
        w.add_metadata("spray_hil.recording", {
            "writer": f"spray-hil {__version__}", "created_unix_ns": str(now_unix),
            "pose_every": str(self._pose_every)})
        w.add_metadata("spray_hil.time", {
            "time_mode": s["time_mode"], "time_base": TIME_BASES[s["time_mode"]],
            "start_unix_ns": str(self._start_unix_ns),
            "payload_times": "LoopState.t_ns is loop time; FaultEvent.t_ns, Event.t_ns are "
                             "CLOCK_MONOTONIC of the controller; CanFrame.t_ns is the bus "
                             "driver's timestamp; see docs/records.md"})
        w.add_attachment(create_time=now_unix, log_time=self._start_unix_ns, name="config.json",
                         media_type="application/json", data=s["config_text"].encode())
        if s.get("dbc_text") is not None:
            w.add_attachment(create_time=now_unix, log_time=self._start_unix_ns, name="can.dbc",
                             media_type="text/x-dbc", data=s["dbc_text"].encode())
        self._stream.flush()

    def _add(self, topic: str, t_ns: int, payload: bytes) -> None:
        t = t_ns if t_ns > 0 else 0
        self._writer.add_message(self._channels[topic], t, payload, t)

    def records(self, buf: bytearray, offset: int = 0) -> int:
        """Every complete record of ``buf`` from ``offset``; returns where the incomplete rest starts.

        A real-time frame, 5 of every 6 records, is written here directly; the rest go to
        :meth:`record`.
        """
        header, size, end_of_data = wire.HEADER, wire.HEADER.size, len(buf)
        add, frames, written = self._writer.add_message, self._channels["/can/frames"], self.written
        while end_of_data - offset >= size:
            kind, length, log_time = header.unpack_from(buf, offset)
            end = offset + size + length
            if end > end_of_data:
                break
            body = bytes(buf[offset + size:end])
            offset = end
            if kind == wire.FRAME and log_time >= 0:
                try:
                    payload = frame_record_json(body)
                except Exception:  # noqa: BLE001 - a bad record is skipped; nothing was written yet
                    self.encode_errors += 1
                    continue
                if log_time > self._last_t:
                    self._last_t = log_time
                add(frames, log_time, payload, log_time)
                written[wire.FRAME] += 1
            else:
                self.record(kind, log_time, body)
        return offset

    def record(self, kind: int, log_time_ns: int, body: bytes) -> None:
        """One record from the loop; a record that does not decode is counted, not fatal."""
        if kind == wire.COUNTS:
            self.loop_dropped, self.loop_encode_errors = wire.unpack_counts(body)
            return
        if kind == wire.HELLO:
            return
        if kind == wire.BATCH:
            try:
                records, failed = wire.unpack_batch(body, self._packer)
            except ValueError:
                self.encode_errors += 1
                return
            self.encode_errors += failed
            self.records(bytearray(records))  # whole records only: nothing is left over
            return
        if kind == wire.STATE:
            self._state(log_time_ns, body)
        elif log_time_ns == wire.STAMP_BY_CYCLE:
            self._pending.append((kind, body))
        else:
            self._other(kind, log_time_ns, body)

    def _state(self, log_time_ns: int, body: bytes) -> None:
        try:
            numbers, strings = wire.unpack_state_values(body)
            t = self._start_unix_ns + numbers[_T_NS] if log_time_ns == wire.STAMP_BY_CYCLE else log_time_ns
            payload = state_values_json(numbers, strings)
        except Exception:  # noqa: BLE001 - a bad record is skipped; nothing was written yet
            self.encode_errors += 1
            return
        if self._pending:
            self._release_pending(t)
        self._last_t = t
        self._add("/state", t, payload)
        self._states_seen += 1
        if self._states_seen % self._pose_every == 1 or self._pose_every == 1:
            x, y, theta, ref_x, ref_y, ref_theta = _pose_numbers(numbers)
            self._add("/pose", t, pose_json(t, x, y, theta))
            self._add("/reference_pose", t, pose_json(t, ref_x, ref_y, ref_theta))
            self._add("/tf", t, transform_json(t, x, y, theta))
        self.written[wire.STATE] += 1

    def _release_pending(self, t_ns: int) -> None:
        pending, self._pending = self._pending, []
        for kind, body in pending:
            self._other(kind, t_ns, body)

    def _other(self, kind: int, t_ns: int, body: bytes) -> None:
        try:
            if kind == wire.FRAME:
                topic, payload = "/can/frames", frame_record_json(body)
            elif kind == wire.FAULT:
                topic, payload = "/faults", dumps_compact(fault_to_json_dict(wire.unpack_fault(body)))
            elif kind == wire.EVENT:
                ev_t, name, data_json = wire.unpack_event(body)
                topic, payload = "/events", dumps_compact(
                    {"t_ns": ev_t, "name": name, "data": json.loads(data_json)})
            else:
                raise ValueError(f"unknown record kind {kind}")
        except Exception:  # noqa: BLE001 - a bad record is skipped; nothing was written yet
            self.encode_errors += 1
            return
        self._last_t = max(self._last_t, t_ns)
        self._add(topic, t_ns, payload)
        self.written[kind] += 1

    def _now(self) -> int:
        # lockstep files hold no wall-clock time: the stats sit at the latest cycle's time
        return self._last_t if self._lockstep else time.time_ns()

    def stats_message(self, final: bool) -> None:
        t = self._now()
        self._add("/recorder/stats", t, dumps_compact({
            "t_ns": t, "final": final,
            "written": dict(zip(wire.KINDS, self.written)),
            "dropped": dict(zip(wire.KINDS, self.loop_dropped)),
            "encode_errors": self.encode_errors + self.loop_encode_errors}))

    def flush(self) -> None:
        self._writer.flush()
        self._stream.flush()

    def end(self) -> None:
        self._release_pending(self._last_t)
        self.stats_message(final=True)
        self._writer.add_metadata("spray_hil.stats", {
            **{f"written_{k}": str(v) for k, v in zip(wire.KINDS, self.written)},
            **{f"dropped_{k}": str(v) for k, v in zip(wire.KINDS, self.loop_dropped)},
            "encode_errors": str(self.encode_errors + self.loop_encode_errors)})
        self._writer.finish()
        self._stream.flush()

    def status(self, final: bool, failed: str | None = None) -> dict[str, Any]:
        return {"written": self.written, "encode_errors": self.encode_errors,
                "bytes": self._stream.tell(), "failed": failed, "final": final}


#: the recorder process reads the pipe at most this often while it keeps up: one wake-up per
#: 1 kHz cycle cost more CPU than the cycle's records (docs/performance.md "Recorder"); the
#: pipe holds seconds of records, the file is flushed every flush_interval_s anyway
READ_INTERVAL_S: Final = 0.05
_READ_SIZE: Final = 1 << 20
_F_GETPIPE_SZ: Final = 1032  # Linux fcntl: a pipe's buffer size


def _pipe_capacity(fd: int) -> int:
    try:
        return int(fcntl.fcntl(fd, _F_GETPIPE_SZ))
    except OSError:
        return 1 << 16  # not a pipe (a test's file) or not Linux: the kernel's default size


def serve(records_fd: int, stream: IO[bytes], report: Callable[[dict[str, Any]], None],
          parent_pid: int | None = None, close_stream: bool = True) -> None:
    """Read records from ``records_fd`` until EOF, write them to ``stream``; report status."""
    buf = bytearray()
    writer: McapRecordWriter | None = None
    failed: str | None = None
    # one buffer for every read: os.read(fd, 1 MiB) would allocate (mmap) a fresh MiB each time
    scratch = memoryview(bytearray(_READ_SIZE))
    pipe = open(records_fd, "rb", buffering=0, closefd=False)  # noqa: SIM115 - the fd is the caller's
    try:
        # a read that leaves less than this in the pipe lets the next wait for more (see READ_INTERVAL_S)
        unhurried = _pipe_capacity(records_fd) // 4
        flush_s = stats_s = 1.0
        next_flush = next_stats = 0.0
        eof = False
        while not eof:
            ready, _, _ = select.select([records_fd], [], [], 0.05)
            n = 0
            if ready:
                n = pipe.readinto(scratch) or 0
                eof = n == 0
                buf += scratch[:n]
            elif parent_pid is not None and os.getppid() != parent_pid:
                eof = True  # a child of the parent's (forked) may hold the pipe open; the parent is gone
            offset = 0
            if writer is None and len(buf) >= wire.HEADER.size:
                kind, length, _ = wire.HEADER.unpack_from(buf)
                if kind != wire.HELLO:
                    raise ValueError("record stream does not start with HELLO")
                if len(buf) >= wire.HEADER.size + length:
                    offset = wire.HEADER.size + length
                    settings = json.loads(bytes(buf[wire.HEADER.size:offset]))
                    writer = McapRecordWriter(stream, settings)
                    writer.begin()
                    flush_s, stats_s = settings["flush_interval_s"], settings["stats_interval_s"]
                    next_flush = time.monotonic() + flush_s
                    next_stats = time.monotonic() + stats_s
            if writer is not None:
                offset = writer.records(buf, offset)
            del buf[:offset]
            if writer is not None:
                now = time.monotonic()
                if now >= next_stats:
                    writer.stats_message(final=False)
                    next_stats = now + stats_s
                if now >= next_flush:
                    writer.flush()
                    next_flush = now + flush_s
                    report(writer.status(final=False))
            if 0 < n < unhurried:
                time.sleep(READ_INTERVAL_S)
        if writer is not None:
            writer.end()
    except OSError as exc:
        failed = f"write error: {exc}"
    except Exception as exc:  # noqa: BLE001 - the loop must keep controlling; say why
        failed = f"recorder internal error: {type(exc).__name__}: {exc}"
    finally:
        pipe.close()  # closefd=False: the descriptor stays the caller's
        status = {"written": writer.written if writer else [0, 0, 0, 0],
                  "encode_errors": writer.encode_errors if writer else 0,
                  "bytes": 0, "failed": failed, "final": True}
        try:
            status["bytes"] = stream.tell()
        except (OSError, ValueError):
            pass  # a failed stream may not know its position; the count is informative only
        if close_stream:
            try:
                stream.close()
            except OSError:
                pass  # the buffered tail cannot be written either; the reason is reported
        else:
            try:
                stream.flush()
            except OSError:
                pass
        report(status)


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    records_fd, file_fd, status_fd, parent_pid = (int(a) for a in argv)
    stream = open(file_fd, "wb", buffering=1 << 20)  # noqa: SIM115 - closed by serve

    def report(status: dict[str, Any]) -> None:
        try:
            os.write(status_fd, (json.dumps(status) + "\n").encode())
        except OSError:
            pass  # the parent is gone: nobody to tell

    serve(records_fd, stream, report, parent_pid)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
