"""A minimal client of the Foxglove WebSocket protocol (``foxglove.websocket.v1``), for the tests.

Written from the protocol's message spec, independent of the SDK under test: JSON text
messages ``serverInfo``, ``advertise``, ``subscribe``; binary ``messageData`` = opcode 0x01,
uint32 subscription id, uint64 log time (ns), payload (all little-endian). The SDK's server
negotiates the protocol under its current name ``foxglove.sdk.v1`` (the same messages), so
the client offers both names.
"""

from __future__ import annotations

import json
import struct
import time
from dataclasses import dataclass
from typing import Any

from websockets.sync.client import connect

SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")


@dataclass(frozen=True)
class Message:
    topic: str
    log_time_ns: int
    payload: bytes

    def json(self) -> Any:
        return json.loads(self.payload)


class FoxgloveClient:
    def __init__(self, url: str, timeout_s: float = 30.0) -> None:
        self._connection = connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=timeout_s)  # type: ignore[arg-type]
        self.ws = self._connection.__enter__()
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict[str, Any] = {}
        self.channels: dict[int, dict[str, Any]] = {}
        self._subscriptions: dict[int, str] = {}
        self.inbox: list[Message] = []

    def _handle(self, raw: str | bytes) -> None:
        if isinstance(raw, str):
            msg = json.loads(raw)
            if msg["op"] == "serverInfo":
                self.server_info = msg
            elif msg["op"] == "advertise":
                self.channels.update({c["id"]: c for c in msg["channels"]})
            elif msg["op"] == "unadvertise":
                for cid in msg["channelIds"]:
                    self.channels.pop(cid, None)
            return
        op, sub_id, log_time = _HEADER.unpack_from(raw)
        assert op == MESSAGE_DATA, f"unexpected binary opcode {op}"
        self.inbox.append(Message(self._subscriptions[sub_id], log_time, bytes(raw[_HEADER.size:])))

    def pump(self, until: Any, timeout_s: float, what: str) -> None:
        """Read frames until ``until()`` holds; AssertionError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not until():
            left = deadline - time.monotonic()
            assert left > 0, f"timed out waiting for {what}"
            try:
                self._handle(self.ws.recv(timeout=min(left, 0.2)))
            except TimeoutError:
                continue

    def by_topic(self) -> dict[str, dict[str, Any]]:
        return {c["topic"]: c for c in self.channels.values()}

    def subscribe(self, topics: list[str]) -> None:
        channels = self.by_topic()
        subs = []
        for k, topic in enumerate(topics, start=1):
            self._subscriptions[k] = topic
            subs.append({"id": k, "channelId": channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def messages(self, topic: str) -> list[Message]:
        return [m for m in self.inbox if m.topic == topic]

    def close(self) -> None:
        self._connection.__exit__(None, None, None)

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
