"""The servo and potentiometer of an emulated node as built: properties of the hardware, not of
the CONFIG the host sends.

The shaft position is kept as the pulse width (us) that drives the servo there; the servo turns
toward its pulse at ``speed_us_s`` (a finite speed: it arrives after the command); the pot reads
``pot_lo`` counts at ``pot_us_lo`` and ``pot_hi`` at ``pot_us_hi``, linearly, whatever
calibration the node was given. A calibration whose ``adc`` band differs from the pot's
therefore reads wrong angles, on a board as here. The defaults are those of the MicroPython
firmware's board stand-in (``Sim`` in firmware/host/machine.py; tests/firmware/test_doc_client.py
checks they agree) and match the shipped calibration (configs/servo_map.toml).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from planner.errors import BadInput

ADC_MAX_COUNT = 4095  # 12-bit ADC of the ESP32-C3


@dataclass(frozen=True)
class BoardPhysics:
    """Pot band (pulse-equivalent us -> 12-bit counts), pot noise (counts, 1 sigma), the
    shaft position at power-up (us) and the servo's speed (us of pulse per s; 8000: ~10 rad/s)."""

    pot_us_lo: int = 500
    pot_us_hi: int = 2500
    pot_lo: int = 200
    pot_hi: int = 3900
    noise_counts: float = 2.8
    start_us: int = 1433
    speed_us_s: int = 8000

    def __post_init__(self) -> None:
        for field in ("pot_us_lo", "pot_us_hi", "pot_lo", "pot_hi", "start_us", "speed_us_s"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise BadInput(f"board physics: {field}={value!r} must be a non-negative integer")
        for lo, hi in (("pot_us_lo", "pot_us_hi"), ("pot_lo", "pot_hi")):
            if getattr(self, lo) == getattr(self, hi):
                raise BadInput(f"board physics: {lo} and {hi} must differ")
        if self.speed_us_s == 0:
            raise BadInput("board physics: speed_us_s must be > 0")
        if not math.isfinite(self.noise_counts) or self.noise_counts < 0:
            raise BadInput(f"board physics: noise_counts={self.noise_counts!r} must be >= 0")

    def pot_counts(self, shaft_us: float) -> float:
        """Noise-free pot reading (counts, unrounded) with the shaft at ``shaft_us``."""
        frac = (shaft_us - self.pot_us_lo) / (self.pot_us_hi - self.pot_us_lo)
        return self.pot_lo + frac * (self.pot_hi - self.pot_lo)

    def servo_step_us(self, shaft_us: float, pulse_us: float, dt_s: float) -> float:
        """Where the shaft is ``dt_s`` later, turning toward ``pulse_us`` at ``speed_us_s``."""
        reach = self.speed_us_s * dt_s
        err = pulse_us - shaft_us
        return pulse_us if abs(err) <= reach else shaft_us + math.copysign(reach, err)

    def sim_settings(self) -> str:
        """The same board for the firmware's stand-in (``ATUGV_SIM``, MicroPythonEmulator ``sim``)."""
        return (f"pot_us_lo={self.pot_us_lo},pot_us_hi={self.pot_us_hi},pot_lo={self.pot_lo},"
                f"pot_hi={self.pot_hi},noise_x10={round(self.noise_counts * 10)},start_us={self.start_us},"
                f"speed_us_s={self.speed_us_s}")
