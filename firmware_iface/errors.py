"""Typed errors of the elbow-controller interface (all are ``planner.errors.AtugvError``)."""

from __future__ import annotations

from planner.errors import AtugvError


class FirmwareError(AtugvError):
    """Base of the failures of the serial link, the nodes and the gateway. Exit code 4."""

    kind = "firmware"


class MessageError(FirmwareError, ValueError):
    """A message field does not fit its wire type (e.g. a seq above 65535)."""


class AngleOutOfRange(FirmwareError):
    """A target angle outside a channel's elbow limits; never clamped. ``channel`` names it."""

    def __init__(self, channel: str, angle_rad: float, lo_rad: float, hi_rad: float) -> None:
        self.channel, self.angle_rad, self.lo_rad, self.hi_rad = channel, angle_rad, lo_rad, hi_rad
        super().__init__(
            f"{channel}: target {angle_rad:.4f} rad outside elbow limits "
            f"[{lo_rad:.4f}, {hi_rad:.4f}] rad"
        )


class LinkDown(FirmwareError):
    """The serial port is gone or the node did not answer within the retries."""


class NodeRejected(FirmwareError):
    """The node answered NAK with a code other than BAD_CRC (not retried)."""

    def __init__(self, node: int, code: int, channel: int, what: str) -> None:
        from firmware_iface.protocol import NO_CHANNEL, ErrorCode

        self.node, self.code, self.channel = node, code, channel
        where = "" if channel == NO_CHANNEL else f" channel {channel}"
        try:
            name = ErrorCode(code).name
        except ValueError:
            name = str(code)
        super().__init__(f"node {node}{where}: {what} refused with {name}")


class NodeMismatch(FirmwareError):
    """The node on a port is not the one the map expects (id, channel count, version)."""
