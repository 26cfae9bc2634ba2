"""Just enough of an RFC 6455 WebSocket client for the tests, on the standard library.

The Foxglove client (``ws_client``) and the Chromium driver (``cdp``) both use it: the
handshake (with an optional subprotocol), masked client frames, and server frames with
pings answered and fragments joined.
"""

from __future__ import annotations

import base64
import os
import socket
import struct

TEXT, BINARY, CLOSE, PING, PONG = 0x1, 0x2, 0x8, 0x9, 0xA


class WebSocket:
    """One client connection to ``ws://host:port/path``."""

    def __init__(self, host: str, port: int, path: str = "/", subprotocol: str | None = None,
                 timeout_s: float = 10.0, peer: str = "the server") -> None:
        self.peer = peer
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        protocol = f"Sec-WebSocket-Protocol: {subprotocol}\r\n" if subprotocol else ""
        self.sock.sendall((
            f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            f"Sec-WebSocket-Version: 13\r\n{protocol}\r\n").encode())
        response = b""
        while b"\r\n\r\n" not in response:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError(f"{peer} closed the connection during the handshake")
            response += chunk
        head, _, self.buffer = response.partition(b"\r\n\r\n")
        if not head.startswith(b"HTTP/1.1 101"):
            raise ConnectionError(f"handshake refused: {head.decode(errors='replace')}")

    def _exact(self, n: int) -> bytes:
        while len(self.buffer) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError(f"{self.peer} closed the connection")
            self.buffer += chunk
        out, self.buffer = self.buffer[:n], self.buffer[n:]
        return out

    def send(self, opcode: int, payload: bytes) -> None:
        """One masked frame (a client must mask)."""
        mask, n = os.urandom(4), len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack("!H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack("!Q", n)
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def read_frame(self) -> tuple[int, bytes]:
        """The next data message (opcode, payload), fragments joined, pings answered."""
        opcode, parts = None, []
        while True:
            b0, b1 = self._exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack("!H", self._exact(2))[0]
            elif n == 127:
                n = struct.unpack("!Q", self._exact(8))[0]
            mask = self._exact(4) if b1 & 0x80 else b""
            payload = self._exact(n)
            if mask:
                payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            kind = b0 & 0x0F
            if kind == PING:
                self.send(PONG, payload)
                continue
            if kind == CLOSE:
                raise ConnectionError(f"{self.peer} closed the WebSocket")
            if kind in (TEXT, BINARY) or (kind == 0x0 and opcode is not None):
                opcode = kind if kind else opcode
                parts.append(payload)
                if b0 & 0x80:
                    return opcode, b"".join(parts)

    def close(self) -> None:
        """Close the socket (no closing handshake: tests only)."""
        self.sock.close()
