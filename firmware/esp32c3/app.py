"""The node firmware's main loop: read the line, tick at ``TICK_MS``, STATE at ``STATE_MS``,
LED, hardware watchdog. ``run`` takes its collaborators so the host harness can observe it."""

import gc
import time

import config
import hw
from channel import Channel
from framing import Crc16, Decoder, Encoder
from node import Node
from wire import F_ESTOP, F_POT_FAULT, F_WATCHDOG, MAX_WIRE


def led_on(flags, now):
    """LED pattern (ms clock): fast blink on pot fault, slow blink on ESTOP, short flash every
    second on watchdog hold (host silent), steady on when following the host."""
    if flags & F_POT_FAULT:
        return now % 200 < 100
    if flags & F_ESTOP:
        return now % 1000 < 500
    if flags & F_WATCHDOG:
        return now % 1000 < 50
    return True


class Firmware:
    """All objects of a running node, allocated once at start-up."""

    def __init__(self, line, observer=None):
        if len(config.SERVO_PINS) < config.CHANNELS or len(config.POT_PINS) < config.CHANNELS:
            raise ValueError("config.py: CHANNELS = %d needs as many SERVO_PINS and POT_PINS"
                             % config.CHANNELS)
        crc = Crc16()
        self.line = line
        self.decoder = Decoder(crc)
        self.servos = [hw.Servo(p, config.PWM_FREQ_HZ) for p in config.SERVO_PINS[:config.CHANNELS]]
        pots = [hw.Pot(p) for p in config.POT_PINS[:config.CHANNELS]]
        channels = [Channel() for _ in range(config.CHANNELS)]
        self.node = Node(config.NODE_ID, channels, pots, Encoder(crc), line,
                         config.HOST_WATCHDOG_MS, observer)
        self.led = hw.Led(config.LED_PIN, config.LED_ACTIVE_LOW)
        self.rx = bytearray(MAX_WIRE)

    def step(self, now):
        """One control tick at ``now`` (ms): slew, PWM, LED. Allocates nothing."""
        node = self.node
        node.tick(now)
        k = 0
        for c in node.ch:
            self.servos[k].set_ns(c.pulse_ns())
            k += 1
        self.led.set(led_on(node.flags(), now))

    def poll_line(self):
        """Decode and answer every byte the line has now."""
        n = self.line.readinto(self.rx)
        while n:
            self.decoder.feed(self.rx, n, self.node)
            n = self.line.readinto(self.rx)

    def run(self, wdt, running=None):
        """Serve forever (or while ``running()``); ``wdt`` is fed every loop turn."""
        gc.collect()
        now = time.ticks_ms()
        next_tick = now
        next_state = now
        while running is None or running():
            self.poll_line()
            now = time.ticks_ms()
            if time.ticks_diff(now, next_tick) >= 0:
                self.step(now)
                next_tick = time.ticks_add(next_tick, config.TICK_MS)
                if time.ticks_diff(now, next_tick) > 0:  # fell behind: do not burst
                    next_tick = time.ticks_add(now, config.TICK_MS)
            if time.ticks_diff(now, next_state) >= 0:
                self.node.send_state()
                next_state = time.ticks_add(next_state, config.STATE_MS)
                if time.ticks_diff(now, next_state) > 0:
                    next_state = time.ticks_add(now, config.STATE_MS)
            wdt.feed()
            wait = time.ticks_diff(next_tick, time.ticks_ms())
            if wait > 0:
                self.line.wait(wait)


def make_line():
    """The gateway line chosen in config.py."""
    if config.LINE == "uart":
        return hw.UartLine(config.UART_ID, config.BAUDRATE, config.UART_TX_PIN, config.UART_RX_PIN)
    return hw.UsbLine()


def main(observer=None):
    """Start the node (called by main.py; the host harness passes an observer)."""
    fw = Firmware(make_line(), observer)
    fw.run(hw.Watchdog(config.HARDWARE_WDT_MS))
