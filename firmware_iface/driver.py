"""Host driver of one elbow-controller node over a serial port (pyserial or any ``SerialLike``).

A reader thread owns the port: it (re)opens it through the injected factory, decodes frames,
keeps the latest STATE and hands ACK/NAK/PONG to the waiting request. Requests (PING, CONFIG,
SET_ANGLES, ESTOP) wait ``reply_timeout_s`` for their reply and are resent up to ``retries``
times on timeout or NAK BAD_CRC; any other NAK raises ``NodeRejected``. After every (re)connect
the next request first redoes the handshake (PING, then CONFIG of every channel).
"""

from __future__ import annotations

import enum
import functools
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from firmware_iface.calibration import ChannelCalibration
from firmware_iface.codec import StreamDecoder, encode_packet
from firmware_iface.errors import LinkDown, NodeMismatch, NodeRejected
from firmware_iface.messages import (
    Ack,
    Estop,
    Heartbeat,
    Message,
    Nak,
    Packet,
    Ping,
    Pong,
    SetAngles,
    State,
)
from firmware_iface.protocol import PROTOCOL_VERSION, UINT16_MAX, ErrorCode, StatusFlag
from firmware_iface.serial_port import PortFactory, SerialLike


class LinkState(enum.Enum):
    """Connection state of the driver's port."""

    DISCONNECTED = "disconnected"
    CONNECTED = "connected"
    CLOSED = "closed"


@dataclass(frozen=True)
class NodeReading:
    """One STATE from the node: host receive time (monotonic s), seq, flags, angles (rad)."""

    t: float
    seq: int
    flags: StatusFlag
    angles_rad: tuple[float, ...]


@dataclass(frozen=True)
class LinkStats:
    """Counters of one driver."""

    frames: int
    frame_errors: int
    resends: int
    timeouts: int
    naks: int
    connects: int


class NodeDriver:
    """Driver of node ``node_id`` whose channels have ``calibrations`` (in channel order)."""

    def __init__(self, port_factory: PortFactory, node_id: int,
                 calibrations: Sequence[ChannelCalibration], *, reply_timeout_s: float = 0.05,
                 retries: int = 3, reconnect_s: float = 0.1,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._factory = port_factory
        self.node_id = node_id
        self.calibrations = tuple(calibrations)
        self.reply_timeout_s = reply_timeout_s
        self.retries = retries
        self.reconnect_s = reconnect_s
        self._clock = clock
        self._cond = threading.Condition()
        self._request_lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._port: SerialLike | None = None
        self._broken = False
        self._state = LinkState.DISCONNECTED
        self._generation = 0
        self._ready_generation = -1
        self._pending: Callable[[Message], bool] | None = None
        self._reply: Message | None = None
        self._latest: NodeReading | None = None
        self._seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._decoder = StreamDecoder()
        self._n = {"frames": 0, "frame_errors": 0, "resends": 0, "timeouts": 0, "naks": 0,
                   "connects": 0}
        self.last_error: str = ""

    # --- life cycle --------------------------------------------------------------------------
    def start(self) -> "NodeDriver":
        """Start the reader thread (once); it opens the port and keeps reopening it."""
        if self._thread is not None:
            raise RuntimeError(f"node {self.node_id}: driver already started")
        self._thread = threading.Thread(target=self._run, name=f"driver-{self.node_id}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._cond:
            self._close_port()
            self._state = LinkState.CLOSED
            self._cond.notify_all()

    def __enter__(self) -> "NodeDriver":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- observation -------------------------------------------------------------------------
    @property
    def link_state(self) -> LinkState:
        return self._state

    @property
    def connected(self) -> bool:
        return self._state is LinkState.CONNECTED

    @property
    def generation(self) -> int:
        """Number of successful opens of the port so far."""
        return self._generation

    def wait_connected(self, timeout: float, *, generation: int = 0) -> bool:
        """Wait until connected with at least ``generation`` opens; False on timeout."""
        with self._cond:
            return self._cond.wait_for(
                lambda: self.connected and self._generation >= generation, timeout)

    def latest(self) -> NodeReading | None:
        """The last STATE received, or None."""
        return self._latest

    def wait_reading(self, predicate: Callable[[NodeReading], bool], timeout: float) -> NodeReading | None:
        """Wait for a STATE satisfying ``predicate``; None on timeout."""
        with self._cond:
            ok = self._cond.wait_for(lambda: self._latest is not None and predicate(self._latest), timeout)
            return self._latest if ok else None

    def stats(self) -> LinkStats:
        with self._cond:
            return LinkStats(**self._n)

    # --- commands ----------------------------------------------------------------------------
    def handshake(self) -> Pong:
        """PING the node, check who it is, send every channel's CONFIG."""
        with self._request_lock:
            return self._handshake()

    def set_angles(self, angles_rad: Sequence[float]) -> int:
        """Send targets (rad, one per channel); returns the seq the node ACKed.

        Raises ``AngleOutOfRange`` (nothing sent), ``NodeRejected`` or ``LinkDown``.
        """
        if len(angles_rad) != len(self.calibrations):
            raise ValueError(f"node {self.node_id}: {len(angles_rad)} angles for "
                             f"{len(self.calibrations)} channels")
        units = tuple(cal.check(a) for cal, a in zip(self.calibrations, angles_rad, strict=True))
        with self._request_lock:
            self._ensure_ready()
            try:
                return self._request(lambda seq: SetAngles(seq, units), "SET_ANGLES")
            except NodeRejected as exc:
                if exc.code != ErrorCode.NOT_CONFIGURED:
                    raise
                self._handshake()  # the node lost its calibration (reset): configure, retry once
                return self._request(lambda seq: SetAngles(seq, units), "SET_ANGLES")

    def estop(self, engage: bool = True) -> int:
        """Engage (hold position, refuse targets) or release ESTOP; returns the ACKed seq."""
        with self._request_lock:
            return self._request(lambda seq: Estop(seq, engage), "ESTOP")

    def heartbeat(self) -> None:
        """Feed the node's watchdog (no reply). Raises ``LinkDown`` when disconnected."""
        self._send(Heartbeat())

    # --- internals: requests -----------------------------------------------------------------
    def _ensure_ready(self) -> None:
        if self._ready_generation != self._generation or not self.connected:
            self._handshake()

    def _handshake(self) -> Pong:
        if not self.connected:
            raise LinkDown(f"node {self.node_id}: port not connected ({self.last_error or 'not opened yet'})")
        generation = self._generation
        pong = self._exchange(Ping(), lambda m: isinstance(m, Pong), "PING")
        assert isinstance(pong, Pong)  # the only reply the matcher accepts
        if (pong.node_id, pong.channel_count, pong.protocol_version) != (
                self.node_id, len(self.calibrations), PROTOCOL_VERSION):
            raise NodeMismatch(
                f"node {self.node_id}: port answers as node {pong.node_id} with "
                f"{pong.channel_count} channels, protocol {pong.protocol_version} (expected "
                f"{len(self.calibrations)} channels, protocol {PROTOCOL_VERSION})")
        for channel, cal in enumerate(self.calibrations):
            self._request(functools.partial(cal.to_config, channel), f"CONFIG channel {channel}")
        self._ready_generation = generation
        return pong

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & UINT16_MAX
        return self._seq

    def _request(self, make: Callable[[int], Message], what: str) -> int:
        seq = self._next_seq()
        msg = make(seq)
        ref = int(msg.TYPE)

        def matches(reply: Message) -> bool:
            if isinstance(reply, (Ack, Nak)) and reply.ref_type == ref and reply.seq == seq:
                return True
            return isinstance(reply, Nak) and reply.code == ErrorCode.BAD_CRC

        reply = self._exchange(msg, matches, what)
        if isinstance(reply, Nak):
            raise NodeRejected(self.node_id, int(reply.code), reply.channel, what)
        return seq

    def _exchange(self, msg: Message, matches: Callable[[Message], bool], what: str) -> Message:
        """Send ``msg`` until a matching reply (not NAK BAD_CRC) arrives; bounded retries."""
        for attempt in range(self.retries + 1):
            with self._cond:
                self._pending, self._reply = matches, None
            if attempt:
                self._count("resends")
            self._send(msg)
            with self._cond:
                got = self._cond.wait_for(lambda: self._reply is not None or not self.connected,
                                          self.reply_timeout_s)
                reply, self._pending, self._reply = self._reply, None, None
            if not got:
                self._count("timeouts")
                continue
            if reply is None:
                raise LinkDown(f"node {self.node_id}: port lost during {what}")
            if isinstance(reply, Nak) and reply.code == ErrorCode.BAD_CRC:
                continue  # our frame (or another) arrived corrupt: send again
            return reply
        raise LinkDown(f"node {self.node_id}: no valid reply to {what} after {self.retries + 1} attempts")

    def _send(self, msg: Message) -> None:
        data = encode_packet(Packet(self.node_id, msg))
        with self._write_lock:
            port = self._port
            if port is None or self._broken:
                raise LinkDown(f"node {self.node_id}: port not connected ({self.last_error or 'not opened yet'})")
            try:
                port.write(data)
            except Exception as exc:  # SerialException, OSError, write timeout
                self._broken = True
                self.last_error = f"write failed: {exc}"
                raise LinkDown(f"node {self.node_id}: {self.last_error}") from exc

    def _count(self, name: str, k: int = 1) -> None:
        with self._cond:
            self._n[name] += k

    # --- internals: reader thread ------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            if self._port is None or self._broken:
                with self._cond:
                    self._close_port()
                if not self._open():
                    self._stop.wait(self.reconnect_s)
                continue
            try:
                data = self._port.read(max(1, self._port.in_waiting))
            except Exception as exc:  # SerialException / OSError when the device vanishes
                self.last_error = f"read failed: {exc}"
                self._broken = True
                continue
            if data:
                self._dispatch(data)

    def _open(self) -> bool:
        try:
            port = self._factory()
        except Exception as exc:  # the device path is missing or busy
            self.last_error = f"open failed: {exc}"
            return False
        with self._write_lock:
            self._port, self._broken = port, False
            try:
                port.write(b"\x00")  # terminate any partial frame in the node's buffer
            except Exception as exc:
                self._broken = True
                self.last_error = f"write failed: {exc}"
                return False
        with self._cond:
            self._decoder = StreamDecoder()
            self._generation += 1
            self._n["connects"] += 1
            self._state = LinkState.CONNECTED
            self._cond.notify_all()
        return True

    def _close_port(self) -> None:
        """Close the port (caller holds ``_cond``)."""
        with self._write_lock:
            port, self._port = self._port, None
            self._broken = False
        if port is not None:
            try:
                port.close()
            except Exception:
                pass
        if self._state is LinkState.CONNECTED:
            self._state = LinkState.DISCONNECTED
        self._cond.notify_all()

    def _dispatch(self, data: bytes) -> None:
        now = self._clock()
        with self._cond:
            for item in self._decoder.feed(data):
                if not isinstance(item, Packet):
                    self._n["frame_errors"] += 1
                    continue
                if item.node != self.node_id:
                    continue
                self._n["frames"] += 1
                msg = item.message
                if isinstance(msg, State):
                    self._latest = NodeReading(now, msg.seq, msg.flags, msg.angles_rad)
                elif self._pending is not None and self._reply is None and self._pending(msg):
                    if isinstance(msg, Nak):
                        self._n["naks"] += 1
                    self._reply = msg
            self._cond.notify_all()
