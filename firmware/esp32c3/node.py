"""The node's protocol state machine (docs/firmware_protocol.md, section 5).

``Node`` is the decoder's sink: it checks each frame, applies or refuses the command and
writes the reply to the line. ``tick(now_ms)`` runs the host watchdog and the slew;
``send_state()`` streams STATE. Time is ``time.ticks_ms()`` (wrapping, compared with
``ticks_diff``). An optional ``observer`` (host tests only; ``None`` on the board) is told of
applied targets, contacts, NAKs, watchdog trips and the commanded angles.
"""

import time

import wire
from micropython import const
from wire import (
    BROADCAST,
    E_CRC,
    HEADER,
    NO_CHANNEL,
    T_ACK,
    T_CONFIG,
    T_ESTOP,
    T_HEARTBEAT,
    T_NAK,
    T_PING,
    T_PONG,
    T_SET_ANGLES,
    T_STATE,
    VERSION,
    i16,
    put16,
    u16,
)

_NEVER = const(-1)


class Node:
    """Protocol behaviour of one node with ``len(channels)`` servo channels."""

    def __init__(self, node_id, channels, pots, encoder, line, watchdog_ms, observer=None):
        self.node_id = node_id
        self.ch = channels  # list of Channel
        self.pots = pots  # list of hw.Pot, one per channel
        self.count = len(channels)
        self.encoder = encoder
        self.line = line
        self.watchdog_ms = watchdog_ms
        self.observer = observer
        self.estop = False
        self.watchdog = True  # at boot: the host has not spoken yet (not a trip)
        self.contacted = False
        self.last_contact = 0
        self.last_tick = _NEVER
        self.seq = 0
        self.target_valid = False
        self.watchdog_trips = 0
        self.naks_sent = 0

    # --- decoder sink -------------------------------------------------------------------------
    def on_error(self, kind, frame, n):
        """An untrusted (COBS/CRC/length/oversize) error, or a checked one from ``on_frame``."""
        if kind <= E_CRC:
            self._nak(0, 0, wire.BAD_CRC, NO_CHANNEL)
            return
        dest = frame[2]
        if dest != self.node_id and dest != BROADCAST:
            return
        seq = u16(frame, HEADER) if n - HEADER >= 2 else 0
        self._nak(frame[1], seq, wire.nak_code(kind), NO_CHANNEL)

    def on_frame(self, frame, n):
        """A frame whose CRC passed: ``frame[:n]`` is header + body."""
        err = wire.check_body(frame, n)
        if err:
            self.on_error(err, frame, n)
            return
        dest = frame[2]
        if dest != self.node_id and dest != BROADCAST:
            return
        t = frame[1]
        now = time.ticks_ms()
        if t == T_PING:
            p = self._header(T_PONG)
            p[3] = VERSION
            p[4] = self.node_id
            p[5] = self.count
            self._send(6)
        elif t == T_HEARTBEAT:
            self._contact(now)
        elif t == T_SET_ANGLES:
            self._contact(now)
            self._set_angles(frame, n)
        elif t == T_CONFIG:
            self._config(frame)
        elif t == T_ESTOP:
            seq = u16(frame, HEADER)
            self.estop = frame[HEADER + 2] == 1
            if self.estop:
                self._hold()
            self._ack(T_ESTOP, seq)
        # node -> host types (PONG, STATE, ACK, NAK) are ignored

    # --- control loop -------------------------------------------------------------------------
    def tick(self, now):
        """Advance to ``now`` (ms): host watchdog, then slew every channel."""
        dt = 0 if self.last_tick == _NEVER else time.ticks_diff(now, self.last_tick)
        if dt < 0:
            dt = 0
        self.last_tick = now
        silent = not self.contacted or time.ticks_diff(now, self.last_contact) > self.watchdog_ms
        if silent and not self.watchdog:
            self.watchdog = True
            if self.contacted:
                self.watchdog_trips += 1
                if self.observer is not None:
                    self.observer.tripped(now, self.last_contact)
            self._hold()
        for c in self.ch:
            if c.configured:
                c.slew(dt)

    def read_pots(self):
        """Read every configured channel's potentiometer into ``measured`` / ``pot_fault``."""
        k = 0
        for c in self.ch:
            if c.configured:
                c.read_pot(self.pots[k].read())
            k += 1

    def flags(self):
        f = 0
        configured = True
        fault = False
        moving = False
        for c in self.ch:
            if not c.configured:
                configured = False
            elif c.pot_fault:
                fault = True
            if c.has_target and c.target != c.commanded:
                moving = True
        if configured:
            f |= wire.F_CONFIGURED
        if self.watchdog:
            f |= wire.F_WATCHDOG
        if self.estop:
            f |= wire.F_ESTOP
        if moving:
            f |= wire.F_MOVING
        if self.target_valid:
            f |= wire.F_TARGET_VALID
        if fault:
            f |= wire.F_POT_FAULT
        return f

    def send_state(self):
        """Read the pots and stream one STATE."""
        self.read_pots()
        p = self._header(T_STATE)
        flags = self.flags()
        put16(p, 3, self.seq)
        put16(p, 5, flags)
        k = 7
        for c in self.ch:
            put16(p, k, c.measured if c.configured else 0)
            k += 2
        if self.observer is not None:  # before the reply: a test that saw it sees this too
            self.observer.state(self.last_tick, flags, self.ch)
        self._send(k)

    # --- commands -----------------------------------------------------------------------------
    def _contact(self, now):
        self.contacted = True
        self.last_contact = now
        self.watchdog = False
        if self.observer is not None:
            self.observer.contact(now)

    def _hold(self):
        for c in self.ch:
            c.hold()

    def _set_angles(self, frame, n):
        seq = u16(frame, HEADER)
        if n - HEADER - 2 != 2 * self.count:
            self._nak(T_SET_ANGLES, seq, wire.BAD_LENGTH, NO_CHANNEL)
            return
        if self.estop:
            self._nak(T_SET_ANGLES, seq, wire.ESTOPPED, NO_CHANNEL)
            return
        k = 0
        for c in self.ch:
            if not c.configured:
                self._nak(T_SET_ANGLES, seq, wire.NOT_CONFIGURED, k)
                return
            k += 1
        k = 0
        for c in self.ch:
            if not c.accepts(i16(frame, HEADER + 2 + 2 * k)):
                self._nak(T_SET_ANGLES, seq, wire.OUT_OF_RANGE, k)
                return
            k += 1
        k = 0
        for c in self.ch:  # every check passed: replace all targets at once
            c.set_target(i16(frame, HEADER + 2 + 2 * k))
            k += 1
        self.seq = seq
        self.target_valid = True
        if self.observer is not None:
            self.observer.applied(time.ticks_ms(), seq, frame, HEADER + 2, self.count)
        self._ack(T_SET_ANGLES, seq)

    def _config(self, frame):
        b = HEADER
        seq = u16(frame, b)
        channel = frame[b + 2]
        if channel >= self.count:
            self._nak(T_CONFIG, seq, wire.OUT_OF_RANGE, channel)
            return
        ok = self.ch[channel].configure(
            u16(frame, b + 3), u16(frame, b + 5), i16(frame, b + 7), i16(frame, b + 9),
            i16(frame, b + 11), u16(frame, b + 13), u16(frame, b + 15), u16(frame, b + 17))
        if ok:
            self.read_pots()  # a first target slews from the measured angle
            self._ack(T_CONFIG, seq)
        else:
            self._nak(T_CONFIG, seq, wire.OUT_OF_RANGE, channel)

    # --- replies ------------------------------------------------------------------------------
    def _header(self, t):
        p = self.encoder.payload
        p[0] = VERSION
        p[1] = t
        p[2] = self.node_id
        return p

    def _send(self, n):
        self.line.write(self.encoder.frame(n))

    def _ack(self, ref, seq):
        p = self._header(T_ACK)
        p[3] = ref
        put16(p, 4, seq)
        self._send(6)

    def _nak(self, ref, seq, code, channel):
        self.naks_sent += 1
        p = self._header(T_NAK)
        p[3] = ref
        put16(p, 4, seq)
        p[6] = code
        p[7] = channel
        if self.observer is not None:
            self.observer.nak(code)
        self._send(8)
