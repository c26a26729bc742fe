"""The board behind a small interface: servos (PWM), potentiometers (ADC), the serial line,
the status LED and the hardware watchdog. Only this module imports ``machine``."""

import select
import sys

import machine


class Servo:
    """One 50 Hz servo output; ``set_ns(0)`` stops the pulses (the servo is not driven)."""

    def __init__(self, pin, freq_hz):
        self.pwm = machine.PWM(machine.Pin(pin), freq=freq_hz, duty_ns=0)
        self.ns = 0

    def set_ns(self, ns):
        if ns != self.ns:
            self.pwm.duty_ns(ns)
            self.ns = ns


class Pot:
    """One feedback potentiometer on an ADC1 pin; ``read()`` is a 12-bit count (0..4095)."""

    def __init__(self, pin):
        self.adc = machine.ADC(machine.Pin(pin), atten=machine.ADC.ATTN_11DB)

    def read(self):
        return self.adc.read_u16() >> 4


class UartLine:
    """The gateway line on a hardware UART: non-blocking reads (``timeout=0``)."""

    def __init__(self, uart_id, baudrate, tx, rx):
        self.uart = machine.UART(uart_id, baudrate=baudrate, tx=tx, rx=rx, timeout=0,
                                 rxbuf=512, txbuf=512)
        self.poller = select.poll()
        self.poller.register(self.uart, select.POLLIN)

    def readinto(self, buf):
        """Bytes now available into ``buf``; their count (0 if none)."""
        n = self.uart.readinto(buf)
        return n or 0

    def write(self, data):
        self.uart.write(data)

    def wait(self, ms):
        """Block up to ``ms`` for input (no allocation: ``ipoll``)."""
        for _ in self.poller.ipoll(ms):
            break


class UsbLine:
    """The gateway line on USB-Serial/JTAG (``sys.stdin``/``sys.stdout``).

    A blocking stream: ``readinto`` waits for the whole buffer, so bytes are read one at a time
    while ``poll`` says one is there (``chunk`` = 1 on the board).
    """

    def __init__(self, chunk=1):
        import micropython

        micropython.kbd_intr(-1)  # 0x03 in a frame must not raise KeyboardInterrupt
        self.rx = sys.stdin.buffer
        self.tx = sys.stdout.buffer
        self.one = bytearray(chunk)
        self.poller = select.poll()
        self.poller.register(sys.stdin, select.POLLIN)

    def readinto(self, buf):
        n = 0
        one = self.one
        size = len(one)
        while n + size <= len(buf):
            got = 0
            for _ in self.poller.ipoll(0):
                got = self.rx.readinto(one) or 0  # type: ignore[union-attr]  # MicroPython stdio streams have it
                break
            if not got:
                break
            for k in range(got):
                buf[n + k] = one[k]
            n += got
        return n

    def write(self, data):
        self.tx.write(data)

    def wait(self, ms):
        for _ in self.poller.ipoll(ms):
            break


class Led:
    """Status LED (``on`` True lights it, whatever the polarity)."""

    def __init__(self, pin, active_low):
        self.pin = machine.Pin(pin, machine.Pin.OUT)
        self.active_low = active_low
        self.lit = None

    def set(self, on):
        if on != self.lit:
            self.pin.value(not on if self.active_low else on)
            self.lit = on


class Watchdog:
    """The hardware watchdog: resets the chip unless ``feed`` is called every ``ms``."""

    def __init__(self, ms):
        self.wdt = machine.WDT(timeout=ms)

    def feed(self):
        self.wdt.feed()


def safe_mode(pin):
    """True when the BOOT button (``pin``, active low) is held at start-up."""
    return machine.Pin(pin, machine.Pin.IN, machine.Pin.PULL_UP).value() == 0
