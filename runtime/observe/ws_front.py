"""The live view's front door: one TCP port that accepts both names of the Foxglove WebSocket
protocol, ``foxglove.websocket.v1`` (ws-protocol's clients, Lichtblick before its support of the
new name, older Foxglove releases) and ``foxglove.sdk.v1`` (its successor: the same messages).

foxglove-sdk's server (``foxglove.start_server``, 0.30) answers only ``foxglove.sdk.v1`` and
refuses every other offer with HTTP 400, with no setting to change it
(``rust/foxglove/src/websocket/handshake.rs``). ``WsFront`` listens on the user's host and port
and relays each connection to the SDK's server on a loopback port: in a client's upgrade request
that offers ``foxglove.websocket.v1`` but not ``foxglove.sdk.v1`` the offer is renamed
``foxglove.sdk.v1``, and the name the server chose is renamed back in its reply (a WebSocket
client fails a connection whose subprotocol it did not offer); ``Sec-WebSocket-Accept`` depends
on the key only, so nothing else changes. After the handshake bytes are relayed unchanged, both
ways (the SDK's per-client backlog handles a slow client). Bounded: a request head of at most
``MAX_HEAD`` bytes within ``handshake_timeout_s``, at most ``max_clients`` connections (more are
answered 503), two relay threads per connection.
"""

from __future__ import annotations

import socket
import threading
from dataclasses import dataclass

LEGACY = "foxglove.websocket.v1"
CURRENT = "foxglove.sdk.v1"
MAX_HEAD = 16384  # bytes of an HTTP request or response head
_HEADER = b"sec-websocket-protocol"


@dataclass(frozen=True)
class Rewrite:
    """The request head to forward and whether the reply's subprotocol is to be renamed back."""

    head: bytes
    renamed: bool


def rewrite_request(head: bytes) -> Rewrite:
    """``head`` (through the blank line) with a ``foxglove.websocket.v1`` offer renamed, when
    the client does not offer ``foxglove.sdk.v1`` too."""
    lines = head.split(b"\r\n")
    offered = [t.strip() for ln in lines[1:] if _is_protocol(ln) for t in ln.split(b":", 1)[1].split(b",")]
    if CURRENT.encode() in offered or LEGACY.encode() not in offered:
        return Rewrite(head, False)
    out = []
    for ln in lines:
        if ln and _is_protocol(ln):
            tokens = [t.strip() for t in ln.split(b":", 1)[1].split(b",")]
            ln = ln.split(b":", 1)[0] + b": " + b", ".join(CURRENT.encode() if t == LEGACY.encode() else t for t in tokens)
        out.append(ln)
    return Rewrite(b"\r\n".join(out), True)


def rewrite_reply(head: bytes) -> bytes:
    """The server's reply head with its chosen ``foxglove.sdk.v1`` named ``foxglove.websocket.v1``."""
    out = []
    for ln in head.split(b"\r\n"):
        if _is_protocol(ln) and ln.split(b":", 1)[1].strip() == CURRENT.encode():
            ln = ln.split(b":", 1)[0] + b": " + LEGACY.encode()
        out.append(ln)
    return b"\r\n".join(out)


def _is_protocol(line: bytes) -> bool:
    return b":" in line and line.split(b":", 1)[0].strip().lower() == _HEADER


def _read_head(sock: socket.socket) -> tuple[bytes, bytes] | None:
    """(head through ``\\r\\n\\r\\n``, bytes after it), or None (closed, too long, timed out)."""
    buf = b""
    while b"\r\n\r\n" not in buf:
        if len(buf) > MAX_HEAD:
            return None
        try:
            chunk = sock.recv(4096)
        except OSError:
            return None
        if not chunk:
            return None
        buf += chunk
    end = buf.index(b"\r\n\r\n") + 4
    return buf[:end], buf[end:]


def _pipe(src: socket.socket, dst: socket.socket) -> None:
    try:
        while True:
            data = src.recv(65536)
            if not data:
                break
            dst.sendall(data)
    except OSError:
        pass
    finally:
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


class WsFront:
    """Listens on (host, port) and relays to the server at 127.0.0.1:``backend_port``;
    ``start()`` binds (raises ``OSError``), ``close()`` ends every connection."""

    def __init__(self, host: str, port: int, backend_port: int, *, max_clients: int = 32,
                 handshake_timeout_s: float = 10.0) -> None:
        self.host, self.backend_port = host, backend_port
        self.max_clients, self.handshake_timeout_s = max_clients, handshake_timeout_s
        self._want_port = port
        self.port: int | None = None
        self._listener: socket.socket | None = None
        self._lock = threading.Lock()
        self._conns: set[socket.socket] = set()
        self._threads: list[threading.Thread] = []
        self._closing = threading.Event()

    def start(self) -> "WsFront":
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        lst = socket.socket(family, socket.SOCK_STREAM)
        try:
            lst.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            lst.bind((self.host, self._want_port))
            lst.listen(16)
        except OSError:
            lst.close()
            raise
        self._listener = lst
        self.port = int(lst.getsockname()[1])
        self._spawn(self._accept_loop)
        return self

    def _spawn(self, target, *args) -> None:
        th = threading.Thread(target=target, args=args, name="ws-front", daemon=True)
        with self._lock:
            self._threads = [t for t in self._threads if t.is_alive()] + [th]
        th.start()

    def _accept_loop(self) -> None:
        assert self._listener is not None
        while not self._closing.is_set():
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            with self._lock:
                full = len(self._conns) >= 2 * self.max_clients
                if not full:
                    self._conns.add(client)
            if full:
                try:
                    client.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
                finally:
                    client.close()
                continue
            self._spawn(self._serve, client)

    def _serve(self, client: socket.socket) -> None:
        backend = None
        try:
            client.settimeout(self.handshake_timeout_s)
            got = _read_head(client)
            if got is None:
                return
            head, rest = got
            rw = rewrite_request(head)
            backend = socket.create_connection(("127.0.0.1", self.backend_port), timeout=self.handshake_timeout_s)
            with self._lock:
                if self._closing.is_set():
                    return
                self._conns.add(backend)
            backend.sendall(rw.head + rest)
            reply = _read_head(backend)
            if reply is None:
                return
            rhead, rrest = reply
            client.sendall((rewrite_reply(rhead) if rw.renamed else rhead) + rrest)
            for sock in (client, backend):  # relay each frame at once, as the SDK's own sockets do
                sock.settimeout(None)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            up = threading.Thread(target=_pipe, args=(client, backend), name="ws-front-up", daemon=True)
            up.start()
            _pipe(backend, client)
            up.join()
        except OSError:
            pass
        finally:
            with self._lock:
                for s in (client, backend):
                    if s is not None:
                        self._conns.discard(s)
                        s.close()

    def close(self) -> None:
        self._closing.set()
        if self._listener is not None:
            try:
                self._listener.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._listener.close()
            self._listener = None
        with self._lock:
            conns, threads = list(self._conns), list(self._threads)
        for s in conns:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for th in threads:
            th.join(timeout=5.0)


__all__ = ["CURRENT", "LEGACY", "MAX_HEAD", "Rewrite", "WsFront", "rewrite_reply", "rewrite_request"]
