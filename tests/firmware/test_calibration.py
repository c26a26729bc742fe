"""Calibration: angle <-> pulse <-> ADC, limits refused with the channel named, never clamped."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_iface.calibration import ChannelCalibration
from firmware_iface.errors import AngleOutOfRange
from planner.errors import BadInput

pytestmark = pytest.mark.timeout(30)

LO, HI = math.radians(20), math.radians(170)


def cal(**kw) -> ChannelCalibration:
    args = dict(pulse_min_us=500, pulse_max_us=2500, angle_min_rad=LO, angle_max_rad=HI,
                rate_limit_rad_s=1.0, adc_min=200, adc_max=3900, name="link 4-1 (node 4 channel 0)")
    args.update(kw)
    return ChannelCalibration(**args).quantized()


def test_endpoints_map_to_the_pulse_range() -> None:
    c = cal()
    assert c.pulse_us(c.angle_min_rad) == pytest.approx(500)
    assert c.pulse_us(c.angle_max_rad) == pytest.approx(2500)
    assert c.pulse_us((c.angle_min_rad + c.angle_max_rad) / 2) == pytest.approx(1500)


@pytest.mark.parametrize("angle", [LO - 0.01, HI + 0.01, -1.0, 4.0, float("nan"), float("inf")])
def test_targets_outside_the_limits_raise_naming_the_channel(angle: float) -> None:
    with pytest.raises(AngleOutOfRange, match=r"^link 4-1 \(node 4 channel 0\): target"):
        cal().pulse_us(angle)


def test_offset_shifts_the_pulse_and_narrows_the_range_without_clamping() -> None:
    c = cal(offset_rad=0.05)
    assert c.pulse_us(c.angle_min_rad) == pytest.approx(500 + 0.05 / (c.angle_max_rad - c.angle_min_rad) * 2000)
    lo, hi = c.commandable_range_rad()
    assert (lo, hi) == pytest.approx((c.angle_min_rad, c.angle_max_rad - 0.05))
    assert c.check(hi) > 0
    with pytest.raises(AngleOutOfRange):
        c.check(hi + 0.001)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.floats(LO, HI), st.floats(-0.1, 0.1))
def test_angle_pulse_adc_round_trip(angle: float, offset: float) -> None:
    c = cal(offset_rad=offset)
    assert c.angle_from_pulse(c._pulse(angle)) == pytest.approx(angle, abs=1e-9)
    assert c.angle_from_adc(c.adc_from_angle(angle)) == pytest.approx(angle, abs=1e-9)


def test_config_message_round_trips_on_the_wire_grid() -> None:
    c = cal(offset_rad=-0.0123, rate_limit_rad_s=1.5)
    back = ChannelCalibration.from_config(c.to_config(1, 9), name=c.name)
    assert back == c


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(pulse_min_us=2500, pulse_max_us=500), "pulse range"),
        (dict(pulse_min_us=-1), "pulse_min_us"),
        (dict(angle_min_rad=HI, angle_max_rad=LO), "angle range"),
        (dict(angle_max_rad=4.0), "angle_max_rad"),
        (dict(rate_limit_rad_s=0.0), "rate_limit_rad_s"),
        (dict(adc_min=5, adc_max=5), "adc range"),
        (dict(offset_rad=float("nan")), "offset_rad"),
    ],
)
def test_bad_calibration_is_bad_input_naming_the_field(kw: dict, field: str) -> None:
    with pytest.raises(BadInput, match=f"link 4-1 .*{field}"):
        cal(**kw)
