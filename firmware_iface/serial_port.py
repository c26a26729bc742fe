"""Opening a real serial port without resetting the ESP32-C3, and the port interface used."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Protocol

DEFAULT_BAUDRATE = 115200


class SerialLike(Protocol):
    """What the driver needs of a port (``serial.Serial`` has all of it)."""

    in_waiting: int

    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes) -> int | None: ...

    def close(self) -> None: ...


PortFactory = Callable[[], SerialLike]


def open_serial(path: str, baudrate: int = DEFAULT_BAUDRATE, timeout_s: float = 0.02) -> SerialLike:
    """Open ``path`` with DTR and RTS low *before* opening (no ESP32 auto-reset).

    ``path`` may also be a pyserial URL (``socket://127.0.0.1:PORT``: an emulated node on a
    loopback TCP line, see ``firmware_iface.emulator.SocketEmulator``).
    """
    import serial

    if "://" in path:
        port = serial.serial_for_url(path, do_not_open=True)
    else:
        port = serial.Serial()
        port.port = path
    port.baudrate = baudrate
    port.timeout = timeout_s
    port.write_timeout = 0.5
    port.dtr = False
    port.rts = False
    port.open()
    sock = getattr(port, "_socket", None)  # pyserial's socket handler: send each frame at once
    if sock is not None:
        import socket

        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return port


def serial_factory(path: str, baudrate: int = DEFAULT_BAUDRATE, timeout_s: float = 0.02) -> PortFactory:
    """A port factory for the driver: each call opens ``path`` anew (used to reconnect)."""
    return functools.partial(open_serial, path, baudrate, timeout_s)
