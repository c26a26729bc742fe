"""Helpers shared by the firmware tests and the codec bench (not used by the product)."""

from __future__ import annotations

import math
import socket

from firmware_iface.calibration import ChannelCalibration


def default_calibrations(count: int = 2, *, rate_limit_rad_s: float = 5.0, node: int = 4,
                         ) -> tuple[ChannelCalibration, ...]:
    """``count`` channels of 500-2500 us over 20-170 deg, quantized."""
    return tuple(
        ChannelCalibration(500, 2500, math.radians(20), math.radians(170),
                           rate_limit_rad_s=rate_limit_rad_s, adc_min=200, adc_max=3900,
                           name=f"node {node} channel {k}").quantized()
        for k in range(count)
    )


def free_tcp_port() -> int:
    """A currently free TCP port on 127.0.0.1 (never 7447)."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port != 7447:
            return port


def zenoh_config_json5(*, listen: list[str] | None = None, connect: list[str] | None = None) -> str:
    """A peer config on loopback with multicast scouting off."""
    import json

    return json.dumps({
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}},
        "listen": {"endpoints": listen or []},
        "connect": {"endpoints": connect or []},
    })
