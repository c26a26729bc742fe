"""Foxglove messages into MCAP (``mcap`` writer, chunked and indexed), and ``atugv export``.

``FoxgloveChannels`` registers, on an ``mcap.writer.Writer``, one channel per topic with the
message's own Foxglove schema (``foxglove.<Name>``, protobuf ``FileDescriptorSet``) and adds
encoded messages. ``export_plan`` turns a plan into a scene animation (``planner.views.scene``)
written atomically (temporary name, fsync, rename).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from planner.atomic import check_writable
from planner.documents.plan_document import PlanDocument
from planner.errors import BadInput


class FoxgloveChannels:
    """Channels of Foxglove messages on an open ``mcap`` ``Writer``: ``add(topic, message,
    log_ns)`` registers the topic's channel on first use (schema from the message's class)."""

    def __init__(self, writer: Any) -> None:
        self.writer = writer
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.count = 0

    def channel(self, topic: str, message: Any) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            schema = type(message).get_schema()
            sid = self._schemas.get(schema.name)
            if sid is None:
                sid = self.writer.register_schema(name=schema.name, encoding=schema.encoding, data=bytes(schema.data))
                self._schemas[schema.name] = sid
            ch = self.writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid)
            self._channels[topic] = ch
        return ch

    def add(self, topic: str, message: Any, log_ns: int, publish_ns: int | None = None) -> None:
        self.writer.add_message(self.channel(topic, message), log_time=log_ns, data=message.encode(),
                                publish_time=log_ns if publish_ns is None else publish_ns, sequence=self.count)
        self.count += 1


@dataclass(frozen=True)
class ExportSettings:
    """``atugv export``: the animation's frame rate (Hz) and the UNIX time (s) of its start
    (0: plan time, shown from 0 s in Foxglove)."""

    rate_hz: float = 20.0
    t0: float = 0.0


MAX_T0 = 4e9  # UNIX s (year 2096): the animation's nanosecond times stay within 64 bits


def check_export_options(rate_hz: float, t0: float) -> None:
    """``BadInput`` naming the flag for a frame rate outside (0, 1000] Hz or a start time
    outside [0, ``MAX_T0``] UNIX s (NaN and infinities included)."""
    if not (isinstance(rate_hz, (int, float)) and 0 < rate_hz <= 1000):
        raise BadInput(f"--rate: must be in (0, 1000] Hz, got {rate_hz}")
    if not (isinstance(t0, (int, float)) and 0 <= t0 <= MAX_T0):
        raise BadInput(f"--t0: must be a UNIX time in [0, {MAX_T0:g}] s (0: plan time), got {t0}")


def export_plan(plan: PlanDocument, out: str | Path, *, rate_hz: float = ExportSettings.rate_hz, t0: float = ExportSettings.t0) -> int:
    """Write ``plan`` as a Foxglove scene animation to ``out`` (MCAP, atomic), its clock starting
    at ``t0`` (UNIX s; 0: plan time); the number of messages written."""
    from mcap.writer import CompressionType, Writer

    from planner.views.scene import plan_animation

    check_export_options(rate_hz, t0)
    out = check_writable(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            writer = Writer(f, compression=CompressionType.ZSTD)
            writer.start(profile="", library="atugv export")
            channels = FoxgloveChannels(writer)
            for topic, t, msg in plan_animation(plan, rate_hz, t0):
                channels.add(topic, msg, int(round(t * 1e9)))
            writer.finish()
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return channels.count


__all__ = ["ExportSettings", "FoxgloveChannels", "MAX_T0", "check_export_options", "export_plan"]
