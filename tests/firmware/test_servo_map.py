"""The servo map file: shipped maps match the shipped vehicles; bad files are one-line BadInput."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

import atugv_cli
from firmware_iface.servo_map import load_servo_map, parse_servo_map
from planner.errors import BadInput
from runtime.gateway.cli import parse_ports

pytestmark = pytest.mark.timeout(30)
ROOT = Path(__file__).resolve().parents[2]
MAP = ROOT / "configs" / "servo_map.toml"


@pytest.mark.parametrize("vehicle", ["four_cell", "seven_cell"])
def test_shipped_map_covers_exactly_the_motorized_links_of_the_shipped_vehicle(vehicle) -> None:
    spec = tomllib.loads((ROOT / "configs" / "vehicles" / f"{vehicle}.toml").read_text())
    motorized = {f"{c['id']}-{j}" for c in spec["cells"] if not c.get("powered", True)
                 for j in c["motorized"]}
    smap = load_servo_map(MAP, vehicle)
    assert {a.link for a in smap.links} == motorized
    limits = spec["limits"]
    for a in smap.links:
        cal = a.calibration
        assert (cal.pulse_min_us, cal.pulse_max_us) == (500, 2500)
        # The firmware limits contain the planner's elbow limits (never tighter).
        assert cal.angle_min_rad <= math.radians(limits["elbow_min_deg"]) + 1e-4
        assert cal.angle_max_rad >= math.radians(limits["elbow_max_deg"]) - 1e-4
        assert cal.rate_limit_rad_s == pytest.approx(limits["elbow_rate_max"])
        assert a.node == int(a.link.split("-")[0])  # one controller per unpowered cell


def test_default_vehicle_and_channel_order() -> None:
    smap = load_servo_map(MAP)
    assert smap.vehicle == "four_cell"
    assert [(a.link, a.node, a.channel) for a in smap.links] == [("4-1", 4, 0), ("4-2", 4, 1)]


BASE = {
    "default_vehicle": "v",
    "calibration": {"pulse_us": [500, 2500], "angle_deg": [20.0, 170.0], "offset_deg": 0.0,
                    "rate_limit_rad_s": 1.0, "adc": [200, 3900]},
    "vehicles": {"v": {"links": {"4-1": {"node": 4, "channel": 0}, "4-2": {"node": 4, "channel": 1}}}},
}


def variant(path: tuple, value) -> dict:
    import copy

    data = copy.deepcopy(BASE)
    table = data
    for key in path[:-1]:
        table = table[key]
    if value is KeyError:
        del table[path[-1]]
    else:
        table[path[-1]] = value
    return data


@pytest.mark.parametrize("path, value, needle", [
    (("colour",), "red", "top level: unknown key 'colour' (allowed: default_vehicle, calibration, vehicles)"),
    (("vehicles", "v", "links", "4-1", "chanel"), 0, 'links."4-1": unknown key \'chanel\' (allowed: node, channel,'),
    (("calibration", "pulse"), 1, "calibration: unknown key 'pulse'"),
    (("vehicles", "v", "links", "4-1", "channel"), 1, "node 4 channels [1, 1]"),
    (("vehicles", "v", "links", "4-1", "node"), "four", 'links."4-1".node: \'four\' must be an integer'),
    (("vehicles", "v", "links", "4-1", "node"), KeyError, 'links."4-1".node: missing'),
    (("vehicles", "v", "links", "4-4"), {"node": 4, "channel": 2}, 'links."4-4": link name must be'),
    (("vehicles", "v", "links", "4-1", "angle_deg"), [170.0, 20.0], "link 4-1 (node 4 channel 0): angle range"),
    (("vehicles", "v", "links", "4-2", "pulse_us"), [500], 'links."4-2".pulse_us: [500] must be a list of two'),
    (("calibration", "rate_limit_rad_s"), KeyError, "calibration key 'rate_limit_rad_s' missing"),
    (("default_vehicle",), "w", "no vehicle 'w' (have: v)"),
])
def test_bad_map_is_one_line_bad_input_naming_the_key(path, value, needle) -> None:
    with pytest.raises(BadInput) as err:
        parse_servo_map(variant(path, value), source="m.toml")
    message = str(err.value)
    assert needle in message and "\n" not in message and message.startswith("servo map m.toml: ")


def test_cli_exits_2_with_one_line_naming_the_key(tmp_path, capsys) -> None:
    bad = tmp_path / "map.toml"
    bad.write_text(MAP.read_text().replace("channel = 1", "channel = 1\nchanel = 3", 1))
    assert atugv_cli.main(["gateway", "--emulate", "--map", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown key 'chanel'" in err and '"4-2"' in err


def test_port_specs() -> None:
    assert parse_ports(["/dev/ttyACM0"], (4,)) == {4: "/dev/ttyACM0"}
    assert parse_ports(["5=/dev/a", "6=/dev/b", "7=/dev/c"], (5, 6, 7)) == {5: "/dev/a", 6: "/dev/b", 7: "/dev/c"}
    with pytest.raises(BadInput, match="give NODE=DEVICE"):
        parse_ports(["/dev/a"], (5, 6, 7))
    with pytest.raises(BadInput, match="no device for node 7"):
        parse_ports(["5=/dev/a", "6=/dev/b"], (5, 6, 7))
    with pytest.raises(BadInput, match="node '9' not in the map"):
        parse_ports(["9=/dev/a"], (5, 6, 7))
