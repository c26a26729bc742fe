"""Per-channel servo calibration: elbow angle (rad) <-> pulse width (us) <-> potentiometer (ADC).

The map is linear: ``angle_min`` (+ offset) gives ``pulse_min_us``, ``angle_max`` gives
``pulse_max_us``; the potentiometer reads ``adc_min`` at ``pulse_min_us`` and ``adc_max`` at
``pulse_max_us``. Targets outside ``[angle_min, angle_max]``, or whose pulse falls outside the
pulse range because of the offset, raise ``AngleOutOfRange`` naming the channel; nothing is
clamped. Values are kept on the wire grid (``quantized``) so host and node agree to the count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from firmware_iface.errors import AngleOutOfRange
from firmware_iface.messages import Config
from firmware_iface.protocol import (
    ANGLE_UNIT_RAD,
    INT16_MAX,
    INT16_MIN,
    RATE_UNIT_RAD_S,
    UINT16_MAX,
    rad_to_units,
    units_to_rad,
)
from planner.errors import BadInput


@dataclass(frozen=True)
class ChannelCalibration:
    """Calibration of one servo channel (us, rad, rad/s, ADC counts); ``name`` labels errors."""

    pulse_min_us: int
    pulse_max_us: int
    angle_min_rad: float
    angle_max_rad: float
    offset_rad: float = 0.0
    rate_limit_rad_s: float = 1.0
    adc_min: int = 0
    adc_max: int = 4095
    name: str = "channel"

    def __post_init__(self) -> None:
        def bad(field: str, why: str) -> BadInput:
            return BadInput(f"{self.name}: {field} {why}")

        for field in ("pulse_min_us", "pulse_max_us", "adc_min", "adc_max"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= UINT16_MAX:
                raise bad(field, f"={value!r} must be an integer in [0, {UINT16_MAX}]")
        if not self.pulse_min_us < self.pulse_max_us:
            raise bad("pulse range", f"[{self.pulse_min_us}, {self.pulse_max_us}] us must be increasing")
        if self.adc_min == self.adc_max:
            raise bad("adc range", f"[{self.adc_min}, {self.adc_max}] must not be empty")
        for field in ("angle_min_rad", "angle_max_rad", "offset_rad", "rate_limit_rad_s"):
            value = getattr(self, field)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise bad(field, f"={value!r} must be a finite number")
        for field in ("angle_min_rad", "angle_max_rad", "offset_rad"):
            if not INT16_MIN <= rad_to_units(getattr(self, field)) <= INT16_MAX:
                raise bad(field, f"={getattr(self, field)!r} rad outside the wire range +-3.2767 rad")
        if not self.angle_min_rad < self.angle_max_rad:
            raise bad("angle range", f"[{self.angle_min_rad}, {self.angle_max_rad}] rad must be increasing")
        if not 0 < round(self.rate_limit_rad_s / RATE_UNIT_RAD_S) <= UINT16_MAX:
            raise bad("rate_limit_rad_s", f"={self.rate_limit_rad_s!r} must be in (0, 65.5] rad/s")

    # --- wire form -------------------------------------------------------------------------
    def quantized(self) -> "ChannelCalibration":
        """The same calibration with every value on the wire grid."""
        return replace(
            self,
            angle_min_rad=units_to_rad(rad_to_units(self.angle_min_rad)),
            angle_max_rad=units_to_rad(rad_to_units(self.angle_max_rad)),
            offset_rad=units_to_rad(rad_to_units(self.offset_rad)),
            rate_limit_rad_s=round(self.rate_limit_rad_s / RATE_UNIT_RAD_S) * RATE_UNIT_RAD_S,
        )

    def to_config(self, channel: int, seq: int) -> Config:
        """The CONFIG message carrying this calibration for ``channel``."""
        return Config(
            seq=seq, channel=channel, pulse_min_us=self.pulse_min_us, pulse_max_us=self.pulse_max_us,
            angle_min=rad_to_units(self.angle_min_rad), angle_max=rad_to_units(self.angle_max_rad),
            offset=rad_to_units(self.offset_rad),
            rate_limit=int(round(self.rate_limit_rad_s / RATE_UNIT_RAD_S)),
            adc_min=self.adc_min, adc_max=self.adc_max,
        )

    @classmethod
    def from_config(cls, msg: Config, name: str = "channel") -> "ChannelCalibration":
        """Calibration from a CONFIG message; raises ``BadInput`` if its values are inconsistent."""
        return cls(
            pulse_min_us=msg.pulse_min_us, pulse_max_us=msg.pulse_max_us,
            angle_min_rad=units_to_rad(msg.angle_min), angle_max_rad=units_to_rad(msg.angle_max),
            offset_rad=units_to_rad(msg.offset), rate_limit_rad_s=msg.rate_limit * RATE_UNIT_RAD_S,
            adc_min=msg.adc_min, adc_max=msg.adc_max, name=name,
        )

    # --- conversions -------------------------------------------------------------------------
    def check(self, angle_rad: float) -> int:
        """Wire units of a target (rad), or ``AngleOutOfRange`` naming this channel."""
        if not isinstance(angle_rad, (int, float)) or not math.isfinite(angle_rad):
            raise AngleOutOfRange(self.name, float("nan"), self.angle_min_rad, self.angle_max_rad)
        units = rad_to_units(angle_rad)
        if not self.accepts_units(units):
            raise AngleOutOfRange(self.name, angle_rad, *self.commandable_range_rad())
        return units

    def accepts_units(self, units: int) -> bool:
        """True when a target in wire units is within the angle range and the pulse range."""
        lo, hi = rad_to_units(self.angle_min_rad), rad_to_units(self.angle_max_rad)
        if not lo <= units <= hi:
            return False
        pulse = self._pulse(units * ANGLE_UNIT_RAD)
        return self.pulse_min_us - 1e-9 <= pulse <= self.pulse_max_us + 1e-9

    def commandable_range_rad(self) -> tuple[float, float]:
        """Targets accepted (rad): the angle range, narrowed by the offset if non-zero."""
        lo = max(self.angle_min_rad, self.angle_min_rad - self.offset_rad)
        hi = min(self.angle_max_rad, self.angle_max_rad - self.offset_rad)
        return lo, hi

    def pulse_us(self, angle_rad: float) -> float:
        """Pulse width (us) for an elbow angle (rad); raises ``AngleOutOfRange``."""
        self.check(angle_rad)
        return self._pulse(angle_rad)

    def pulse_from_angle(self, angle_rad: float) -> float:
        """Pulse width (us) of an elbow angle (rad); no range check (the commanded angle)."""
        return self._pulse(angle_rad)

    def _pulse(self, angle_rad: float) -> float:
        span = self.angle_max_rad - self.angle_min_rad
        frac = (angle_rad + self.offset_rad - self.angle_min_rad) / span
        return self.pulse_min_us + frac * (self.pulse_max_us - self.pulse_min_us)

    def angle_from_pulse(self, pulse_us: float) -> float:
        """Elbow angle (rad) of a pulse width (us); no range check (measurements)."""
        frac = (pulse_us - self.pulse_min_us) / (self.pulse_max_us - self.pulse_min_us)
        return self.angle_min_rad + frac * (self.angle_max_rad - self.angle_min_rad) - self.offset_rad

    def angle_from_adc(self, adc: float) -> float:
        """Elbow angle (rad) from a potentiometer reading (ADC counts)."""
        frac = (adc - self.adc_min) / (self.adc_max - self.adc_min)
        return self.angle_from_pulse(self.pulse_min_us + frac * (self.pulse_max_us - self.pulse_min_us))

    def adc_from_angle(self, angle_rad: float) -> float:
        """Potentiometer reading (ADC counts, unrounded) at an elbow angle (rad)."""
        frac = (self._pulse(angle_rad) - self.pulse_min_us) / (self.pulse_max_us - self.pulse_min_us)
        return self.adc_min + frac * (self.adc_max - self.adc_min)
