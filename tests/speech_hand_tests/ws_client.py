"""A minimal Foxglove WebSocket client on the standard library, for tests.

No WebSocket package is installed, and the protocol a test needs is small: the RFC 6455
handshake with the ``foxglove.sdk.v1`` subprotocol (``speech_hand_tests.websocket``), and the
server's JSON ``serverInfo``/``advertise`` text frames and binary ``messageData`` frames
(opcode 1: subscription id u32 LE, log time u64 LE, payload).
"""

from __future__ import annotations

import json
import re
import struct
import time
from dataclasses import dataclass

from speech_hand_tests.websocket import TEXT, WebSocket

SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk 0.30 speaks this one
# foxglove-sdk 0.30 can advertise a channel a moment before it accepts subscriptions to it,
# and answers such a subscription with this status: the client asks again
UNKNOWN_CHANNEL = re.compile(r"Unknown channel ID: (\d+)")
MAX_RESUBSCRIBES = 20  # per channel: a channel that stays unknown is not asked for forever


@dataclass
class MessageData:
    """One binary message the server sent on a subscription."""

    subscription_id: int
    log_time_ns: int
    payload: bytes


class FoxgloveClient:
    """Connect, read advertisements, subscribe, receive messages."""

    def __init__(self, host: str, port: int, timeout_s: float = 10.0) -> None:
        self.ws = WebSocket(host, port, "/", SUBPROTOCOL, timeout_s)
        self.channels: dict[int, dict] = {}
        self.server_info: dict | None = None
        self.asked: dict[int, int] = {}  # subscription id -> channel id
        self.resubscribed: dict[int, int] = {}  # channel id -> times asked again

    def send_frame(self, opcode: int, payload: bytes) -> None:
        """One frame (opcode 1 text, 2 binary)."""
        self.ws.send(opcode, payload)

    def send_json(self, data: dict) -> None:
        """A text frame with ``data`` as JSON."""
        self.ws.send(TEXT, json.dumps(data).encode())

    def poll(self) -> MessageData | dict:
        """The next frame: a decoded JSON operation, or a message on a subscription."""
        opcode, payload = self.ws.read_frame()
        if opcode == 0x1:
            op = json.loads(payload)
            if op.get("op") == "serverInfo":
                self.server_info = op
            elif op.get("op") == "advertise":
                for channel in op["channels"]:
                    self.channels[channel["id"]] = channel
            elif op.get("op") == "unadvertise":
                for cid in op["channelIds"]:
                    self.channels.pop(cid, None)
            elif op.get("op") == "status":
                self._resubscribe_if_unknown(op)
            return op
        if payload[:1] == b"\x01":
            sub, log_time = struct.unpack("<IQ", payload[1:13])
            return MessageData(sub, log_time, payload[13:])
        return {"op": f"binary-{payload[:1].hex()}"}

    def channel_for(self, topic: str) -> dict | None:
        """The advertised channel of ``topic``, if any."""
        return next((c for c in self.channels.values() if c["topic"] == topic), None)

    def wait_for_channels(self, topics: list[str], timeout_s: float) -> bool:
        """Read frames until every topic is advertised."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(self.channel_for(t) for t in topics):
                return True
            try:
                self.poll()
            except TimeoutError:
                pass
        return all(self.channel_for(t) for t in topics)

    def subscribe(self, subscriptions: dict[int, int]) -> None:
        """``{subscription_id: channel_id}``."""
        self.asked.update(subscriptions)
        self.send_json({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": cid} for sid, cid in subscriptions.items()]})

    def _resubscribe_if_unknown(self, status: dict) -> None:
        """Ask again for an advertised channel the server did not know yet."""
        match = UNKNOWN_CHANNEL.fullmatch(str(status.get("message", "")))
        if match is None:
            return
        cid = int(match.group(1))
        again = {sid: c for sid, c in self.asked.items() if c == cid}
        if again and cid in self.channels and self.resubscribed.get(cid, 0) < MAX_RESUBSCRIBES:
            self.resubscribed[cid] = self.resubscribed.get(cid, 0) + 1
            self.subscribe(again)

    def close(self) -> None:
        """Close the connection (no closing handshake: tests only)."""
        self.ws.close()
