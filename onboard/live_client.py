"""A minimal Foxglove WebSocket client on a plain socket (subprotocol ``foxglove.sdk.v1``, the name
foxglove-sdk's server takes; ``foxglove.websocket.v1``, the older servers'): the
viewer of the tests and benchmarks/bench_live.py, and a headless check of a live view::

    python -m onboard.live_client ws://127.0.0.1:8765     # the channels, then a count per topic

RFC 6455 framing (masked client frames, fragments, ping/pong, close) and the protocol's messages:
``serverInfo`` and ``advertise`` (JSON text), ``subscribe`` from the client, then binary message
data (opcode 0x01: ``uint32`` subscription id, ``uint64`` log time [ns], the CDR payload).
Stdlib only, so the robot's install needs nothing for it.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import os
import socket
import struct
import sys
import time
from dataclasses import dataclass
from urllib.parse import urlparse

__all__ = ["FoxgloveClient", "Message", "ConnectionClosed", "SUBPROTOCOLS"]

#: offered in this order; the server picks one (foxglove-sdk 0.30 takes only the first)
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"  # RFC 6455's handshake constant
_MESSAGE_DATA = 0x01


class ConnectionClosed(ConnectionError):
    """The server closed the connection (or it broke)."""


@dataclass(frozen=True)
class Message:
    """One message received on a subscription."""

    topic: str
    channel_id: int
    log_time_ns: int
    data: bytes


class FoxgloveClient:
    """A connection to a Foxglove WebSocket server.

    Args:
        host, port: the server.
        timeout_s: for the connection and the handshake.
        receive_buffer_bytes: the socket's receive buffer (small: a slow viewer's window fills soon).
    """

    def __init__(self, host: str, port: int, timeout_s: float = 10.0, receive_buffer_bytes: int | None = None):
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        if receive_buffer_bytes is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer_bytes)
        self.sock.settimeout(timeout_s)
        self.sock.connect((host, port))
        self._buf = bytearray()
        self.channels: dict[int, dict] = {}  # advertised: id -> {"topic", "schemaName", "schema", "encoding", ...}
        self.server_info: dict | None = None
        self._subscriptions: dict[int, int] = {}  # subscription id -> channel id
        self._handshake(host, port)

    @classmethod
    def connect(cls, host: str, port: int, timeout_s: float = 30.0, **kwargs) -> FoxgloveClient:
        """Connect, retrying while the server is not up yet (a connection refused) for ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return cls(host, port, **kwargs)
            except (ConnectionRefusedError, ConnectionResetError):
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.1)

    def _handshake(self, host: str, port: int) -> None:
        key = base64.b64encode(os.urandom(16)).decode()
        request = (f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                   f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {', '.join(SUBPROTOCOLS)}\r\n\r\n")
        self.sock.sendall(request.encode())
        while b"\r\n\r\n" not in self._buf:
            self._fill()
        head, _, rest = bytes(self._buf).partition(b"\r\n\r\n")
        self._buf = bytearray(rest)
        lines = head.decode("latin-1").split("\r\n")
        if " 101 " not in lines[0] + " ":
            raise ConnectionError(f"the server refused the WebSocket upgrade: {lines[0]!r}")
        headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
        accept = base64.b64encode(hashlib.sha1((key + _GUID).encode()).digest()).decode()
        if headers.get("sec-websocket-accept") != accept:
            raise ConnectionError("the server's Sec-WebSocket-Accept does not match the key")
        self.subprotocol = headers.get("sec-websocket-protocol")
        if self.subprotocol not in SUBPROTOCOLS:
            raise ConnectionError(f"the server took none of the subprotocols {', '.join(SUBPROTOCOLS)} (got {self.subprotocol!r})")

    # -- framing ------------------------------------------------------------------------------------

    def _fill(self) -> None:
        chunk = self.sock.recv(1 << 16)
        if not chunk:
            raise ConnectionClosed("the server closed the connection")
        self._buf += chunk

    def _take(self, n: int) -> bytes:
        while len(self._buf) < n:
            self._fill()
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def _frame(self) -> tuple[int, bool, bytes]:
        b0, b1 = self._take(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._take(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._take(8))[0]
        mask = self._take(4) if b1 & 0x80 else None
        data = self._take(n)
        if mask is not None:
            data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
        return b0 & 0x0F, bool(b0 & 0x80), data

    def _send(self, opcode: int, payload: bytes) -> None:
        n = len(payload)
        head = bytearray([0x80 | opcode])
        if n < 126:
            head.append(0x80 | n)
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        masked = bytes(c ^ mask[i % 4] for i, c in enumerate(payload))
        self.sock.sendall(bytes(head) + mask + masked)

    def _message(self) -> tuple[int, bytes]:
        """The next data message (fragments joined; pings answered): (opcode, payload)."""
        parts: list[bytes] = []
        first = None
        while True:
            opcode, fin, data = self._frame()
            if opcode == 0x9:
                self._send(0xA, data)
                continue
            if opcode == 0xA:
                continue
            if opcode == 0x8:
                raise ConnectionClosed(f"the server closed the connection ({data[2:].decode(errors='replace') or 'no reason'})")
            if first is None:
                first = opcode
            parts.append(data)
            if fin:
                return first, b"".join(parts)

    # -- the protocol -------------------------------------------------------------------------------

    def receive(self, timeout_s: float | None = 10.0) -> Message | dict:
        """The next message: a :class:`Message`, or a JSON operation (``{"op": ...}``, also kept:
        ``serverInfo`` in :attr:`server_info`, ``advertise`` in :attr:`channels`). Raises
        ``TimeoutError`` after ``timeout_s``."""
        self.sock.settimeout(timeout_s)
        opcode, data = self._message()
        if opcode == 0x1:
            op = json.loads(data)
            if op.get("op") == "serverInfo":
                self.server_info = op
            elif op.get("op") == "advertise":
                for ch in op["channels"]:
                    self.channels[int(ch["id"])] = ch
            elif op.get("op") == "unadvertise":
                for cid in op["channelIds"]:
                    self.channels.pop(int(cid), None)
            return op
        if data[:1] == bytes([_MESSAGE_DATA]):
            sub, log_time = struct.unpack_from("<IQ", data, 1)
            cid = self._subscriptions.get(sub, -1)
            return Message(self.channels.get(cid, {}).get("topic", "?"), cid, log_time, data[13:])
        return {"op": "binary", "opcode": data[:1].hex(), "size": len(data)}

    def wait_for_channels(self, topics: int | set[str], timeout_s: float = 30.0) -> dict[int, dict]:
        """Read until ``topics`` (a set of names, or a count) are advertised; the channels by id."""
        deadline = time.monotonic() + timeout_s

        def done() -> bool:
            have = {c["topic"] for c in self.channels.values()}
            return len(have) >= topics if isinstance(topics, int) else topics <= have

        while not done():
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"advertised {sorted(c['topic'] for c in self.channels.values())}, waiting for {topics}")
            self.receive(left)
        return dict(self.channels)

    def subscribe(self, channel_ids) -> None:
        """Subscribe to these channels (ids from :attr:`channels`)."""
        subs = []
        for cid in channel_ids:
            sid = len(self._subscriptions) + 1
            self._subscriptions[sid] = int(cid)
            subs.append({"id": sid, "channelId": int(cid)})
        self._send(0x1, json.dumps({"op": "subscribe", "subscriptions": subs}).encode())

    def close(self) -> None:
        try:
            self._send(0x8, struct.pack(">H", 1000))
        except OSError:
            pass
        self.sock.close()

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m onboard.live_client", description="Connect to a live view (Foxglove WebSocket), "
                                "subscribe to every channel and count the messages per topic (until --seconds or the server closes).")
    p.add_argument("url", nargs="?", default="ws://127.0.0.1:8765", help="the live view (default ws://127.0.0.1:8765)")
    p.add_argument("--seconds", type=float, default=5.0, help="how long to count [s] (default 5)")
    p.add_argument("--connect-timeout", type=float, default=5.0, help="how long to retry while the server is not up [s]")
    p.add_argument("--json", action="store_true", help="print the counts as JSON")
    args = p.parse_args(argv)
    u = urlparse(args.url)
    try:
        client = FoxgloveClient.connect(u.hostname or "127.0.0.1", u.port or 8765, timeout_s=args.connect_timeout)
    except OSError as exc:
        print(f"live_client: cannot connect to {args.url} ({exc})", file=sys.stderr)
        return 2
    counts: dict[str, int] = {}
    size: dict[str, int] = {}
    closed = False
    with client:
        deadline = time.monotonic() + args.seconds
        subscribed = False
        while (left := deadline - time.monotonic()) > 0:
            try:
                m = client.receive(min(left, 0.5))
            except TimeoutError:
                m = None
            except ConnectionClosed:
                closed = True
                break
            if not subscribed and client.channels:
                client.subscribe(client.channels)
                subscribed = True
            if isinstance(m, Message):
                counts[m.topic] = counts.get(m.topic, 0) + 1
                size[m.topic] = size.get(m.topic, 0) + len(m.data)
    channels = sorted(client.channels.values(), key=lambda c: c["topic"])
    if args.json:
        print(json.dumps({"url": args.url, "server_closed": closed, "topics": {c["topic"]: {
            "schema": c["schemaName"], "messages": counts.get(c["topic"], 0), "bytes": size.get(c["topic"], 0)} for c in channels}}))
    else:
        for c in channels:
            print(f"{c['topic']:32s} {c['schemaName']:44s} {counts.get(c['topic'], 0):6d} messages {size.get(c['topic'], 0):10d} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
