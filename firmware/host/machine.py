"""Host stand-in for MicroPython's ``machine`` on the ESP32-C3 (used only under the unix port).

It simulates the board that config.py describes: servo ``k`` on ``SERVO_PINS[k]`` turns toward
its commanded pulse at a limited speed (limp while no pulse), its potentiometer on
``POT_PINS[k]`` reads the shaft position through a linear 12-bit ADC with noise. ``UART`` is
the host line: file descriptor 0, a non-blocking socket the harness bridges to loopback TCP, or
with ``ATUGV_SIM_LISTEN=PORT`` a loopback TCP listener of its own (``TcpUart``: the host connects
straight to the firmware process; ``L PORT`` on stderr once it listens).
Settings come from the environment (``ATUGV_SIM``: ``key=value,...``, see ``Sim``); pot faults
are switched at run time through the file ``ATUGV_SIM_CONTROL`` (lines ``pot K ok|stuck|open``).
Integer arithmetic on the paths the control tick calls (PWM, Pin), so allocation measurements
of the tick see the firmware's own allocations only.
"""

import io
import os
import random
import select
import socket
import sys
import time

import config


class Sim:
    """Simulation settings: servo speed (us/s of pulse), start position (us), pot band
    (us -> counts), pot noise (counts, 1 sigma, x10), WDT reset on a late feed (0/1)."""

    def __init__(self, text):
        v = {"speed_us_s": 8000, "start_us": 1433, "pot_us_lo": 500, "pot_us_hi": 2500,
             "pot_lo": 200, "pot_hi": 3900, "noise_x10": 28, "seed": 1, "wdt_reset": 0}
        for item in text.split(","):
            if "=" in item:
                k, _, val = item.partition("=")
                if k.strip() not in v:
                    raise ValueError("ATUGV_SIM: unknown key " + k.strip())
                v[k.strip()] = int(val)
        self.v = v


class SimServo:
    """Shaft position in pulse-equivalent ns, moving toward the command at ``speed`` ns/ms."""

    def __init__(self, sim):
        self.pos = sim.v["start_us"] * 1000
        self.cmd = 0
        self.speed = sim.v["speed_us_s"]  # us/s == ns/ms
        self.t = time.ticks_ms()

    def advance(self):
        now = time.ticks_ms()
        dt = time.ticks_diff(now, self.t)
        self.t = now
        if self.cmd == 0 or dt <= 0:
            return
        step = self.speed * dt
        err = self.cmd - self.pos
        self.pos = self.cmd if -step <= err <= step else self.pos + (step if err > 0 else -step)


class SimPot:
    """The potentiometer of one servo: ok, stuck (frozen reading) or open (reads ~0)."""

    def __init__(self, sim, servo):
        v = sim.v
        self.servo = servo
        self.us_lo, self.us_hi, self.lo, self.hi = v["pot_us_lo"], v["pot_us_hi"], v["pot_lo"], v["pot_hi"]
        self.noise_x10 = v["noise_x10"]
        self.mode = "ok"
        self.frozen = 0

    def counts(self):
        self.servo.advance()
        if self.mode == "open":
            return random.getrandbits(2)
        if self.mode == "stuck":
            return self.frozen
        span_ns = (self.us_hi - self.us_lo) * 1000
        c = self.lo + (self.servo.pos - self.us_lo * 1000) * (self.hi - self.lo) // span_ns
        # ~Gaussian (Irwin-Hall of 4 bytes: sigma 147.8) scaled to noise_x10 / 10 counts, rounded
        # half away from zero on both sides (floor division of a negative rounds toward -inf)
        s = random.getrandbits(8) + random.getrandbits(8) + random.getrandbits(8) + random.getrandbits(8) - 510
        k = s * self.noise_x10
        c += (k + 739) // 1478 if k >= 0 else -((739 - k) // 1478)
        c = 0 if c < 0 else (4095 if c > 4095 else c)
        self.frozen = c
        return c


class Board:
    """The simulated board: one servo and pot per configured channel, the line, the clock."""

    def __init__(self):
        self.sim = Sim(os.getenv("ATUGV_SIM") or "")
        random.seed(self.sim.v["seed"])
        self.servos = {}
        self.pots = {}
        for k in range(config.CHANNELS):
            servo = SimServo(self.sim)
            self.servos[config.SERVO_PINS[k]] = servo
            self.pots[config.POT_PINS[k]] = SimPot(self.sim, servo)
        self.control = os.getenv("ATUGV_SIM_CONTROL")
        self.control_seen = None
        self.control_checked = time.ticks_ms()
        self.line = None

    def check_control(self):
        """Apply the fault file when it changed (checked at most every 100 ms)."""
        now = time.ticks_ms()
        if self.control is None or time.ticks_diff(now, self.control_checked) < 100:
            return
        self.control_checked = now
        try:
            with open(self.control) as f:
                text = f.read()
        except OSError:
            return
        if text == self.control_seen:
            return
        self.control_seen = text
        pins = config.POT_PINS
        for row in text.split("\n"):
            parts = row.split()
            if len(parts) == 3 and parts[0] == "pot":
                self.pots[pins[int(parts[1])]].mode = parts[2]
                sys.stderr.write("F pot %s %s\n" % (parts[1], parts[2]))


_board = Board()


class Pin:
    IN = 0
    OUT = 1
    PULL_UP = 2

    def __init__(self, pin_id, mode=-1, pull=-1):
        self.id = pin_id
        self.v = 1 if pull == Pin.PULL_UP else 0

    def value(self, v=None):
        if v is None:
            return self.v
        self.v = 1 if v else 0


class PWM:
    def __init__(self, pin, freq=50, duty_ns=0):
        self.servo = _board.servos[pin.id]
        self.freq = freq
        self.duty_ns(duty_ns)

    def duty_ns(self, ns=None):
        if ns is None:
            return self.servo.cmd
        self.servo.advance()
        self.servo.cmd = ns

    def deinit(self):
        self.duty_ns(0)


class ADC:
    ATTN_11DB = 3

    def __init__(self, pin, atten=ATTN_11DB):
        self.pot = _board.pots[pin.id]

    def read_u16(self):
        _board.check_control()
        return self.pot.counts() * 65535 // 4095


class TcpUart(io.IOBase):
    """A UART whose far end is a loopback TCP client (one at a time; a new one replaces it).
    Pollable (``ioctl`` MP_STREAM_POLL), non-blocking ``readinto``/``write`` as ``UART(timeout=0)``."""

    def __init__(self, port):
        ls = socket.socket()
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind(socket.getaddrinfo("127.0.0.1", port)[0][-1])
        ls.listen(1)
        ls.setblocking(False)
        self.listener = ls
        self.conn = None
        self.poller = select.poll()
        self.poller.register(ls, select.POLLIN)

    def ioctl(self, req, arg):
        if req != 3:  # MP_STREAM_POLL
            return -1
        ready = 0
        for obj, _ in self.poller.ipoll(0):
            if obj is self.listener:
                self._accept()
            else:
                ready = arg & select.POLLIN
        return ready

    def _accept(self):
        try:
            conn, _ = self.listener.accept()
        except OSError:
            return
        self._drop()
        conn.setblocking(False)
        conn.setsockopt(6, 1, 1)  # IPPROTO_TCP, TCP_NODELAY (not named in the unix port)
        self.conn = conn
        self.poller.register(conn, select.POLLIN)

    def _drop(self):
        if self.conn is not None:
            self.poller.unregister(self.conn)
            self.conn.close()
            self.conn = None

    def readinto(self, buf):
        if self.conn is None:
            return None
        try:
            n = self.conn.readinto(buf)
        except OSError:
            n = 0
        if n == 0:  # the host closed its port
            self._drop()
            return None
        return n

    def write(self, data):
        if self.conn is None:
            return len(data)  # nobody on the line: the bytes are lost, as on a real UART
        try:
            return self.conn.write(data)
        except OSError:
            self._drop()
            return len(data)


def UART(uart_id, baudrate=115200, tx=-1, rx=-1, timeout=0, rxbuf=256, txbuf=256):
    """The host line: ``readinto`` returns what is there (``timeout=0``), as on the board."""
    if _board.line is None:
        listen = os.getenv("ATUGV_SIM_LISTEN")
        if listen:
            _board.line = TcpUart(int(listen))
            sys.stderr.write("L %s\n" % listen)
        else:
            _board.line = open(0, "r+b")
    return _board.line


class WDT:
    """Hardware watchdog: a late feed is reported on stderr (and resets with wdt_reset=1)."""

    def __init__(self, timeout=5000):
        self.timeout = timeout
        self.last = time.ticks_ms()
        self.worst = 0

    def feed(self):
        now = time.ticks_ms()
        gap = time.ticks_diff(now, self.last)
        self.last = now
        if gap > self.worst:
            self.worst = gap
        if gap > self.timeout:
            sys.stderr.write("WDT late %d\n" % gap)
            if _board.sim.v["wdt_reset"]:
                sys.exit(75)
