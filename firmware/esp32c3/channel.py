"""One servo channel: calibration (CONFIG), target, slew and the angle/pulse/ADC conversions.

Integer arithmetic only (no float boxing on the C3): angles in protocol units (1e-4 rad), the
slewed command in fine units (1e-6 rad), rate in 1e-3 rad/s, time in ms, pulses in ns. All
products stay within 30-bit small ints for any servo whose angle range is under 3.27 rad and
whose ADC band is 12-bit, so the control tick allocates nothing.
"""

from micropython import const

_FINE = const(100)  # fine units (1e-6 rad) per protocol unit (1e-4 rad)
POT_FAULT_MARGIN = const(100)  # counts outside the calibrated band that raise POT_FAULT
ADC_FULL = const(4095)


class Channel:
    """Calibration and motion state of one channel (see the module docstring for units)."""

    def __init__(self):
        self.configured = False
        self.pulse_min = 0
        self.pulse_max = 0
        self.angle_min = 0
        self.angle_max = 0
        self.offset = 0
        self.rate = 0
        self.adc_min = 0
        self.adc_max = 0
        self._q = 0  # pulse ns per unit: quotient and remainder over the angle span
        self._r = 0
        self.has_target = False
        self.target = 0  # fine units
        self.commanded = 0  # fine units
        self.measured = 0  # protocol units, from the last pot reading
        self.pot_fault = False

    # --- CONFIG -------------------------------------------------------------------------------
    def configure(self, pmin, pmax, amin, amax, offset, rate, adc_min, adc_max):
        """Apply a CONFIG; False (nothing changed) when it is inconsistent or excludes the hold."""
        if not (pmin < pmax and amin < amax and rate > 0 and adc_min != adc_max):
            return False
        if self.has_target:
            held = (self.commanded + _FINE // 2) // _FINE
            if not (amin <= held <= amax and amin <= held + offset <= amax):
                return False
        self.pulse_min = pmin
        self.pulse_max = pmax
        self.angle_min = amin
        self.angle_max = amax
        self.offset = offset
        self.rate = rate
        self.adc_min = adc_min
        self.adc_max = adc_max
        self._q, self._r = divmod((pmax - pmin) * 1000, amax - amin)
        self.configured = True
        return True

    def accepts(self, units):
        """True when a target (protocol units) is within the angle and the pulse range."""
        return (self.angle_min <= units <= self.angle_max
                and self.angle_min <= units + self.offset <= self.angle_max)

    # --- motion -------------------------------------------------------------------------------
    def set_target(self, units):
        if not self.has_target:  # first target: slew from where the pot says the servo is
            start = self.measured
            if start < self.angle_min:
                start = self.angle_min
            elif start > self.angle_max:
                start = self.angle_max
            self.commanded = start * _FINE
            self.has_target = True
        self.target = units * _FINE

    def hold(self):
        """Target := the current command (stop where it is)."""
        if self.has_target:
            self.target = self.commanded

    def slew(self, dt_ms):
        """Move the command toward the target by at most rate * dt; True while still moving."""
        if not self.has_target:
            return False
        err = self.target - self.commanded
        step = self.rate * dt_ms  # 1e-3 rad/s * ms = 1e-6 rad
        if err > step:
            self.commanded += step
        elif err < -step:
            self.commanded -= step
        else:
            self.commanded = self.target
        return self.commanded != self.target

    def pulse_ns(self):
        """PWM pulse (ns) of the current command, 0 when the servo is not driven."""
        if not (self.configured and self.has_target):
            return 0
        d = (self.commanded + _FINE // 2) // _FINE + self.offset - self.angle_min
        return self.pulse_min * 1000 + d * self._q + (d * self._r) // (self.angle_max - self.angle_min)

    # --- feedback -----------------------------------------------------------------------------
    def read_pot(self, adc):
        """Convert a 12-bit reading to ``measured`` (protocol units) and update ``pot_fault``."""
        lo = self.adc_min
        hi = self.adc_max
        if lo > hi:
            lo, hi = hi, lo
        self.pot_fault = adc < lo - POT_FAULT_MARGIN or adc > hi + POT_FAULT_MARGIN
        num = (adc - self.adc_min) * (self.angle_max - self.angle_min)
        den = self.adc_max - self.adc_min
        if den < 0:
            num = -num
            den = -den
        v = self.angle_min - self.offset + (2 * num + den) // (2 * den)
        self.measured = -32768 if v < -32768 else (32767 if v > 32767 else v)
