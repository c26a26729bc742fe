"""Firmware emulator on a pseudo-terminal: the host opens ``path`` with pyserial like a real port.

``path`` is a symlink that the emulator points at the slave side of its current pty;
``close_line()`` closes the pty and removes the link (the port disappears, as when a USB cable
is pulled), ``reopen_line()`` makes a new pty and re-points the link. Optional line corruption
XORs a fraction of the bytes in both directions (seeded). Runs as a thread (``start``/``stop``,
or ``with``) or as a process: ``python -m firmware_iface.emulator --link PATH --node 4``.
``SocketEmulator`` serves the same node on a loopback TCP line (``socket://127.0.0.1:PORT``),
which a loaded machine does not stall as it stalls ptys (see its docstring).
"""

from __future__ import annotations

import argparse
import os
import random
import select
import signal
import socket
import sys
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass

from firmware_iface.board_physics import BoardPhysics
from firmware_iface.codec import StreamDecoder, encode_packet
from firmware_iface.firmware_model import FirmwareNode
from firmware_iface.protocol import STATE_PERIOD_S


@dataclass(frozen=True)
class LineStats:
    """Bytes through the emulated line and how many were corrupted or dropped."""

    bytes_in: int
    bytes_out: int
    corrupted: int
    dropped_out: int
    reopen_count: int


class _Corrupter:
    """XORs each byte with a random non-zero value with probability ``rate`` (seeded)."""

    def __init__(self, rate: float, seed: int) -> None:
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"corrupt rate {rate} must be in [0, 1)")
        self.rate = rate
        self._rng = random.Random(seed)
        self.count = 0

    def __call__(self, data: bytes) -> bytes:
        if self.rate == 0.0 or not data:
            return data
        out = bytearray(data)
        rng = self._rng
        for k in range(len(out)):
            if rng.random() < self.rate:
                out[k] ^= rng.randrange(1, 256)
                self.count += 1
        return bytes(out)


class PtyEmulator:
    """One emulated node on one pty line, served by a background thread."""

    def __init__(self, link_path: str, node: FirmwareNode, *, corrupt: float = 0.0, seed: int = 0,
                 tick_s: float = 0.002, state_period_s: float = STATE_PERIOD_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.path = link_path
        self.node = node
        self.tick_s = tick_s
        self.state_period_s = state_period_s
        self._clock = clock
        self._corrupt = _Corrupter(corrupt, seed)
        self._cond = threading.Condition()
        self._master: int | None = None
        self._slave: int | None = None
        self._decoder = StreamDecoder()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        self._bytes_in = self._bytes_out = self._dropped = 0
        self._reopens = 0
        self.error: BaseException | None = None

    # --- life cycle --------------------------------------------------------------------------
    def start(self) -> "PtyEmulator":
        self._open_line()
        self._thread = threading.Thread(target=self._run, name=f"emulator-{self.node.node_id}",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._cond:
            self._close_fds()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "PtyEmulator":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def close_line(self) -> None:
        """Close the pty and remove the link: the host sees its port vanish."""
        with self._cond:
            self._close_fds()
            self._cond.notify_all()
        os.write(self._wake_w, b"x")

    def reopen_line(self, node: FirmwareNode | None = None) -> None:
        """Open a new pty and point the link at it (a port that comes back).

        With ``node``, the emulated firmware is replaced too (a node that was power-cycled).
        """
        with self._cond:
            self._close_fds()
            if node is not None:
                self.node = node
            self._open_line()
            self._reopens += 1
            self._cond.notify_all()
        os.write(self._wake_w, b"x")

    @property
    def line_open(self) -> bool:
        return self._master is not None

    # --- observation (thread-safe) -----------------------------------------------------------
    def call(self, fn: Callable[[FirmwareNode], object]) -> object:
        """Run ``fn(node)`` under the emulator lock (consistent snapshot)."""
        with self._cond:
            return fn(self.node)

    def wait_for(self, predicate: Callable[[FirmwareNode], bool], timeout: float) -> bool:
        """Wait until ``predicate(node)`` holds (checked every loop turn); False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.node) or self.error is not None,
                                       timeout) and self.error is None

    def line_stats(self) -> LineStats:
        with self._cond:
            return LineStats(self._bytes_in, self._bytes_out, self._corrupt.count, self._dropped,
                             self._reopens)

    # --- internals ---------------------------------------------------------------------------
    def _open_line(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo / line editing before the host configures the port
        os.set_blocking(master, False)
        tmp = f"{self.path}.tmp{os.getpid()}"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)
        self._master, self._slave = master, slave
        self._decoder = StreamDecoder()  # a new line starts a new stream

    def _close_fds(self) -> None:
        if self._master is None:
            return
        try:
            if os.path.islink(self.path):
                os.unlink(self.path)
        except OSError:
            pass
        for fd in (self._master, self._slave):
            if fd is None:
                continue
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = None

    def _write(self, data: bytes) -> None:
        if self._master is None:
            return
        data = self._corrupt(data)
        try:
            n = os.write(self._master, data)
        except (BlockingIOError, OSError):
            n = 0
        self._bytes_out += n
        self._dropped += len(data) - n

    def _run(self) -> None:
        try:
            next_state = self._clock()
            while not self._stop.is_set():
                master = self._master
                fds = [self._wake_r, *self._line_fds()]
                try:
                    readable, _, _ = select.select(fds, [], [], self.tick_s)
                except (OSError, ValueError):  # the line was closed under us: next turn
                    readable = []
                if self._wake_r in readable:
                    os.read(self._wake_r, 64)
                with self._cond:
                    now = self._clock()
                    self._service_line(readable, master, now)
                    self.node.tick(now)
                    if now >= next_state:
                        next_state = max(next_state + self.state_period_s, now)
                        self._write(encode_packet(self.node.state()))
                    self._cond.notify_all()
        except BaseException as exc:  # surfaced to tests through wait_for / error
            with self._cond:
                self.error = exc
                self._cond.notify_all()
            raise

    def _line_fds(self) -> list[int]:
        """File descriptors of the line to wait on."""
        return [self._master] if self._master is not None else []

    def _service_line(self, readable: list[int], master: int | None, now: float) -> None:
        """Handle what ``select`` found readable on the line (caller holds ``_cond``)."""
        if self._master is not None and self._master == master and master in readable:
            self._receive(master, now)

    def _receive(self, master: int, now: float) -> None:
        try:
            data = os.read(master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EIO: the host side is not open right now
            return
        self._bytes_in += len(data)
        for item in self._decoder.feed(self._corrupt(data)):
            for reply in self.node.handle(item, now):
                self._write(encode_packet(reply))


class SocketEmulator(PtyEmulator):
    """The same emulated node on a loopback TCP line: the host opens ``path``, a pyserial URL
    ``socket://127.0.0.1:PORT`` (``port=0``: a free port, chosen once and kept across
    ``reopen_line``).

    Why a second line: a pty hands every write to a kernel worker thread that a busy machine can
    starve; with both cores loaded, 20-byte round trips through a pty took up to 1.9 s (p99
    9.6 ms) against 2.4 ms over loopback TCP (bench/RESULTS.md, "Emulated serial lines"). The
    gateway's 50 ms reply timeout then fails a healthy emulated node. ``close_line`` closes the
    listener and the connection (the host's next open is refused, as a pulled cable);
    ``reopen_line`` listens again on the same port. A new connection replaces the old one.
    """

    def __init__(self, node: FirmwareNode, *, port: int = 0, **kwargs: object) -> None:
        self._port = port
        self._listener: socket.socket | None = None
        self._conn: socket.socket | None = None
        super().__init__("", node, **kwargs)  # type: ignore[arg-type]

    def _open_line(self) -> None:
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self._port))
        listener.listen(1)
        listener.setblocking(False)
        self._port = listener.getsockname()[1]
        self.path = f"socket://127.0.0.1:{self._port}"
        self._listener = listener
        self._decoder = StreamDecoder()

    @property
    def line_open(self) -> bool:
        return self._listener is not None

    def _close_fds(self) -> None:
        self._drop_connection()
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def _drop_connection(self) -> None:
        if self._conn is not None:
            self._conn.close()
        self._conn, self._master = None, None

    def _line_fds(self) -> list[int]:
        return [s.fileno() for s in (self._listener, self._conn) if s is not None]

    def _service_line(self, readable: list[int], master: int | None, now: float) -> None:
        if self._listener is not None and self._listener.fileno() in readable:
            try:
                conn, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                conn = None
            if conn is not None:
                self._drop_connection()  # a host that reconnects replaces its old connection
                conn.setblocking(False)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._conn, self._master = conn, conn.fileno()
                self._decoder = StreamDecoder()
                return
        if self._conn is None or self._master != master or master not in readable:
            return
        try:
            data = self._conn.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:  # the host closed its port
            self._drop_connection()
            return
        self._bytes_in += len(data)
        for item in self._decoder.feed(self._corrupt(data)):
            for reply in self.node.handle(item, now):
                self._write(encode_packet(reply))


def main(argv: list[str] | None = None) -> int:
    """Run one emulated node as a process until SIGTERM/SIGINT; prints ``ready PATH``."""
    parser = argparse.ArgumentParser(prog="python -m firmware_iface.emulator")
    parser.add_argument("--link", required=True, help="symlink path the host opens")
    parser.add_argument("--node", type=int, required=True, help="node id")
    parser.add_argument("--channels", type=int, default=2)
    parser.add_argument("--corrupt", type=float, default=0.0, help="fraction of bytes corrupted")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=BoardPhysics.noise_counts,
                        help="potentiometer noise (ADC counts, 1 sigma)")
    args = parser.parse_args(argv)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    node = FirmwareNode(args.node, args.channels, physics=BoardPhysics(noise_counts=args.noise), seed=args.seed)
    with PtyEmulator(args.link, node, corrupt=args.corrupt, seed=args.seed):
        print(f"ready {args.link}", flush=True)
        done.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
