"""A minimal Foxglove WebSocket client on the standard library, for tests.

No WebSocket package is installed, and the protocol a test needs is small: the RFC 6455
handshake with the ``foxglove.sdk.v1`` subprotocol, masked client frames, and the
server's JSON ``serverInfo``/``advertise`` text frames and binary ``messageData`` frames
(opcode 1: subscription id u32 LE, log time u64 LE, payload).
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time
from dataclasses import dataclass

SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk 0.30 speaks this one


@dataclass
class MessageData:
    """One binary message the server sent on a subscription."""

    subscription_id: int
    log_time_ns: int
    payload: bytes


class FoxgloveClient:
    """Connect, read advertisements, subscribe, receive messages."""

    def __init__(self, host: str, port: int, timeout_s: float = 10.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((
            f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
        ).encode())
        response = b""
        while b"\r\n\r\n" not in response:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("the server closed the connection during the handshake")
            response += chunk
        head, _, self._buffer = response.partition(b"\r\n\r\n")
        if not head.startswith(b"HTTP/1.1 101"):
            raise ConnectionError(f"handshake refused: {head.decode(errors='replace')}")
        self.channels: dict[int, dict] = {}
        self.server_info: dict | None = None

    def _recv_exact(self, n: int) -> bytes:
        while len(self._buffer) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("the server closed the connection")
            self._buffer += chunk
        out, self._buffer = self._buffer[:n], self._buffer[n:]
        return out

    def _send(self, opcode: int, payload: bytes) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack("!H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack("!Q", n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(head + mask + masked)

    def send_json(self, data: dict) -> None:
        """A text frame with ``data`` as JSON."""
        self._send(0x1, json.dumps(data).encode())

    def read_frame(self) -> tuple[int, bytes]:
        """The next data frame (opcode, payload); answers pings on the way."""
        while True:
            b0, b1 = self._recv_exact(2)
            opcode, n = b0 & 0x0F, b1 & 0x7F
            if n == 126:
                n = struct.unpack("!H", self._recv_exact(2))[0]
            elif n == 127:
                n = struct.unpack("!Q", self._recv_exact(8))[0]
            mask = self._recv_exact(4) if b1 & 0x80 else b""
            payload = self._recv_exact(n)
            if mask:
                payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            if opcode == 0x9:  # ping
                self._send(0xA, payload)
                continue
            if opcode == 0x8:
                raise ConnectionError("the server closed the WebSocket")
            return opcode, payload

    def poll(self) -> MessageData | dict:
        """The next frame: a decoded JSON operation, or a message on a subscription."""
        opcode, payload = self.read_frame()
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
        self.send_json({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": cid} for sid, cid in subscriptions.items()]})

    def close(self) -> None:
        """Close the socket (no closing handshake: tests only)."""
        self.sock.close()
