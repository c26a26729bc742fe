"""The live view accepts both names of the Foxglove WebSocket protocol (runtime/observe/ws_front.py):
the handshake rewrites as a table, then the real ``LiveView`` (foxglove-sdk behind the front) with
a WebSocket client offering each name; the front's bounds (head size, handshake time, clients).
tests/runtime/test_node_clients.py connects @foxglove/ws-protocol's own client from npm."""

from __future__ import annotations

import asyncio
import json
import socket
import time

import pytest
from conftest import free_port

from planner.errors import BadInput
from runtime.observe.view import LiveView, ViewSettings
from runtime.observe.ws_front import MAX_HEAD, WsFront, rewrite_reply, rewrite_request
from runtime.zenoh_bridge import open_session, peer_settings


def _req(protocols: str) -> bytes:
    return (b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nSec-WebSocket-Key: abc\r\n"
            + (f"Sec-WebSocket-Protocol: {protocols}\r\n".encode() if protocols else b"") + b"\r\n")


@pytest.mark.parametrize("offer, forwarded, renamed", [
    ("foxglove.websocket.v1", "foxglove.sdk.v1", True),
    ("other, foxglove.websocket.v1", "other, foxglove.sdk.v1", True),
    ("foxglove.sdk.v1", "foxglove.sdk.v1", False),
    ("foxglove.websocket.v1, foxglove.sdk.v1", "foxglove.websocket.v1, foxglove.sdk.v1", False),  # the server picks sdk.v1
    ("bogus", "bogus", False),  # the SDK answers 400
    ("", None, False),
])
def test_request_rewrite(offer, forwarded, renamed):
    rw = rewrite_request(_req(offer))
    assert rw.renamed is renamed
    assert rw.head == (_req(forwarded) if forwarded is not None else _req(""))
    assert rw.head.endswith(b"\r\n\r\n")


def test_request_rewrite_takes_any_header_case_and_split_headers():
    head = b"GET / HTTP/1.1\r\nsec-websocket-protocol: a\r\nSEC-WEBSOCKET-PROTOCOL:foxglove.websocket.v1\r\n\r\n"
    rw = rewrite_request(head)
    assert rw.renamed and rw.head == b"GET / HTTP/1.1\r\nsec-websocket-protocol: a\r\nSEC-WEBSOCKET-PROTOCOL: foxglove.sdk.v1\r\n\r\n"


def test_reply_rewrite_renames_the_chosen_protocol_only():
    reply = b"HTTP/1.1 101 Switching Protocols\r\nSec-WebSocket-Accept: k\r\nsec-websocket-protocol: foxglove.sdk.v1\r\n\r\n"
    assert rewrite_reply(reply) == reply.replace(b"foxglove.sdk.v1", b"foxglove.websocket.v1")
    other = b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n"
    assert rewrite_reply(other) == other


async def _first_message(url, protocols):
    import websockets

    async with websockets.connect(url, subprotocols=protocols, open_timeout=20) as ws:
        msg = json.loads(await asyncio.wait_for(ws.recv(), 20))
        return ws.subprotocol, msg


@pytest.mark.timeout(60)
def test_live_view_speaks_both_protocol_names():
    import websockets

    with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{free_port()}"])) as s:
        with LiveView(s, ViewSettings(port=free_port())) as view:
            for offer, chosen in ((["foxglove.websocket.v1"], "foxglove.websocket.v1"), (["foxglove.sdk.v1"], "foxglove.sdk.v1"),
                                  (["foxglove.websocket.v1", "foxglove.sdk.v1"], "foxglove.sdk.v1")):
                got, msg = asyncio.run(_first_message(view.url, offer))
                assert got == chosen, offer
                assert msg["op"] == "serverInfo" and msg["name"] == "atugv", offer
            with pytest.raises(websockets.exceptions.InvalidStatus, match="400"):
                asyncio.run(_first_message(view.url, ["bogus.v1"]))


def test_live_view_port_in_use_is_bad_input():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{free_port()}"])) as s:
            with pytest.raises(BadInput, match=f"--view-port {port}: cannot serve on 127.0.0.1"):
                LiveView(s, ViewSettings(port=port)).start()


@pytest.fixture()
def echo_backend():
    """A backend that answers any head with a 101 and then echoes."""
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)

    def run():
        while True:
            try:
                c, _ = srv.accept()
            except OSError:
                return
            with c:
                buf = b""
                while b"\r\n\r\n" not in buf:
                    chunk = c.recv(4096)
                    if not chunk:
                        break
                    buf += chunk
                c.sendall(b"HTTP/1.1 101 Switching Protocols\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n")
                while data := c.recv(4096):
                    c.sendall(data)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    yield srv.getsockname()[1]
    srv.close()


def _recv_until_closed(sock, limit=1 << 20):
    out = b""
    while len(out) < limit:
        chunk = sock.recv(4096)
        if not chunk:
            break
        out += chunk
    return out


@pytest.mark.timeout(30)
def test_front_bounds_the_handshake(echo_backend):
    front = WsFront("127.0.0.1", 0, echo_backend, handshake_timeout_s=0.5).start()
    try:
        with socket.create_connection(("127.0.0.1", front.port), timeout=10) as c:  # a head that never ends
            c.sendall(b"GET / HTTP/1.1\r\n" + b"X: " + b"y" * (MAX_HEAD + 10))
            assert _recv_until_closed(c) == b""
        t0 = time.monotonic()
        with socket.create_connection(("127.0.0.1", front.port), timeout=10) as c:  # a client that says nothing
            assert _recv_until_closed(c) == b""
        assert time.monotonic() - t0 < 5
        with socket.create_connection(("127.0.0.1", front.port), timeout=10) as c:  # a legacy client, then bytes both ways
            c.sendall(_req("foxglove.websocket.v1"))
            head = b""
            while b"\r\n\r\n" not in head:
                head += c.recv(4096)
            assert b"Sec-WebSocket-Protocol: foxglove.websocket.v1" in head
            c.sendall(b"ping")
            assert c.recv(4) == b"ping"
    finally:
        front.close()


@pytest.mark.timeout(30)
def test_front_refuses_clients_beyond_its_limit(echo_backend):
    front = WsFront("127.0.0.1", 0, echo_backend, max_clients=1).start()
    try:
        with socket.create_connection(("127.0.0.1", front.port), timeout=10) as a:
            a.sendall(_req("foxglove.sdk.v1"))
            head = b""
            while b"\r\n\r\n" not in head:
                head += a.recv(4096)
            with socket.create_connection(("127.0.0.1", front.port), timeout=10) as b:
                assert _recv_until_closed(b).startswith(b"HTTP/1.1 503")
    finally:
        front.close()
