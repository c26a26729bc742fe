"""The servo map file: link "i-j" -> (node id, channel) and each channel's calibration.

Schema in ``docs/firmware_protocol.md`` ("Servo map") and in ``configs/servo_map.toml``.
Every problem is one ``BadInput`` line naming the file and the key path.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from firmware_iface.calibration import ChannelCalibration
from firmware_iface.protocol import BROADCAST_NODE, MAX_CHANNELS
from planner.errors import BadInput

TOP_KEYS = ("default_vehicle", "calibration", "vehicles")
VEHICLE_KEYS = ("calibration", "links")
CALIBRATION_KEYS = ("pulse_us", "angle_deg", "offset_deg", "rate_limit_rad_s", "adc")
LINK_KEYS = ("node", "channel", *CALIBRATION_KEYS)
_LINK_RE = re.compile(r"^([1-9][0-9]*)-([1-9][0-9]*)$")


@dataclass(frozen=True)
class LinkAssignment:
    """One motorized link and the servo channel that drives it."""

    link: str
    node: int
    channel: int
    calibration: ChannelCalibration


@dataclass(frozen=True)
class ServoMap:
    """The assignments of one vehicle, sorted by (node, channel)."""

    vehicle: str
    links: tuple[LinkAssignment, ...]

    @property
    def nodes(self) -> tuple[int, ...]:
        return tuple(sorted({a.node for a in self.links}))

    def channels(self, node: int) -> tuple[LinkAssignment, ...]:
        """Assignments of ``node`` in channel order."""
        return tuple(a for a in self.links if a.node == node)

    def calibrations(self, node: int) -> tuple[ChannelCalibration, ...]:
        return tuple(a.calibration for a in self.channels(node))


def load_servo_map(path: str | Path, vehicle: str | None = None) -> ServoMap:
    """Read and validate a servo map file; ``vehicle`` defaults to its ``default_vehicle``."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise BadInput(f"servo map {path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"servo map {path}: not valid TOML: {exc}") from None
    return parse_servo_map(data, vehicle, source=str(path))


def parse_servo_map(data: Mapping, vehicle: str | None = None, *, source: str = "<map>") -> ServoMap:
    """Validate the parsed TOML of a servo map (see ``load_servo_map``)."""

    def bad(where: str, why: str) -> BadInput:
        return BadInput(f"servo map {source}: {where}: {why}")

    _keys(data, TOP_KEYS, "top level", bad)
    vehicles = data.get("vehicles")
    if not isinstance(vehicles, Mapping) or not vehicles:
        raise bad("vehicles", "missing or empty table")
    name = vehicle if vehicle is not None else data.get("default_vehicle")
    if not isinstance(name, str):
        raise bad("default_vehicle", "missing: give --vehicle or set default_vehicle")
    if name not in vehicles:
        raise bad("vehicles", f"no vehicle {name!r} (have: {', '.join(sorted(vehicles))})")
    base = _table(data.get("calibration", {}), "calibration", bad)
    _keys(base, CALIBRATION_KEYS, "calibration", bad)
    veh = _table(vehicles[name], f"vehicles.{name}", bad)
    _keys(veh, VEHICLE_KEYS, f"vehicles.{name}", bad)
    vcal = _table(veh.get("calibration", {}), f"vehicles.{name}.calibration", bad)
    _keys(vcal, CALIBRATION_KEYS, f"vehicles.{name}.calibration", bad)
    links = _table(veh.get("links"), f"vehicles.{name}.links", bad)
    if not links:
        raise bad(f"vehicles.{name}.links", "no links")
    out: list[LinkAssignment] = []
    for link, entry in links.items():
        where = f'vehicles.{name}.links."{link}"'
        m = _LINK_RE.match(link)
        if m is None or m.group(1) == m.group(2):
            raise bad(where, 'link name must be "i-j" with cell ids i != j')
        entry = _table(entry, where, bad)
        _keys(entry, LINK_KEYS, where, bad)
        node = _int(entry, "node", 0, BROADCAST_NODE - 1, where, bad)
        channel = _int(entry, "channel", 0, MAX_CHANNELS - 1, where, bad)
        merged = {**base, **vcal, **{k: v for k, v in entry.items() if k in CALIBRATION_KEYS}}
        cal = _calibration(merged, f"link {link} (node {node} channel {channel})", where, bad)
        out.append(LinkAssignment(link, node, channel, cal))
    out.sort(key=lambda a: (a.node, a.channel))
    for node in sorted({a.node for a in out}):
        chans = [a for a in out if a.node == node]
        got = [a.channel for a in chans]
        if got != list(range(len(got))):
            raise bad(f"vehicles.{name}.links", f"node {node} channels {got} (links "
                      f"{', '.join(a.link for a in chans)}) must be 0..{len(got) - 1}, each once")
    return ServoMap(name, tuple(out))


def _keys(table: Mapping, allowed: tuple[str, ...], where: str, bad) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise bad(where, f"unknown key {unknown[0]!r} (allowed: {', '.join(allowed)})")


def _table(value: object, where: str, bad) -> Mapping:
    if not isinstance(value, Mapping):
        raise bad(where, "must be a table")
    return value


def _int(table: Mapping, key: str, lo: int, hi: int, where: str, bad) -> int:
    if key not in table:
        raise bad(f"{where}.{key}", "missing")
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise bad(f"{where}.{key}", f"{value!r} must be an integer in [{lo}, {hi}]")
    return value


def _number(value: object, where: str, bad) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise bad(where, f"{value!r} must be a finite number")
    return float(value)


def _pair(table: Mapping, key: str, where: str, bad, *, integer: bool) -> tuple:
    value = table.get(key)
    if not isinstance(value, list) or len(value) != 2:
        raise bad(f"{where}.{key}", f"{value!r} must be a list of two numbers")
    if integer:
        if any(isinstance(v, bool) or not isinstance(v, int) for v in value):
            raise bad(f"{where}.{key}", f"{value!r} must be two integers")
        return tuple(value)
    return tuple(_number(v, f"{where}.{key}", bad) for v in value)


def _calibration(table: Mapping, name: str, where: str, bad) -> ChannelCalibration:
    missing = [k for k in CALIBRATION_KEYS if k not in table]
    if missing:
        raise bad(where, f"calibration key {missing[0]!r} missing (set it in [calibration])")
    pulse = _pair(table, "pulse_us", where, bad, integer=True)
    angle = _pair(table, "angle_deg", where, bad, integer=False)
    adc = _pair(table, "adc", where, bad, integer=True)
    try:
        return ChannelCalibration(
            pulse_min_us=pulse[0], pulse_max_us=pulse[1],
            angle_min_rad=math.radians(angle[0]), angle_max_rad=math.radians(angle[1]),
            offset_rad=math.radians(_number(table["offset_deg"], f"{where}.offset_deg", bad)),
            rate_limit_rad_s=_number(table["rate_limit_rad_s"], f"{where}.rate_limit_rad_s", bad),
            adc_min=adc[0], adc_max=adc[1], name=name,
        ).quantized()
    except BadInput as exc:
        raise bad(where, str(exc)) from None
