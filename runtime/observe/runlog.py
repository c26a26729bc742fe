"""Run logs in MCAP: every Zenoh sample under a key expression, and the Foxglove scene it draws.

Each Zenoh key becomes an MCAP channel of the same topic name with JSON message encoding and a
JSON Schema (``jsonschema``) per message family; with the ROS 2 profile (``ros2``) each robot's
``cmd_vel`` and ``pose`` are logged on ``/<ns>/cmd_vel`` and ``/<ns>/pose`` as CDR with their
``ros2msg`` schemas (``geometry_msgs/msg/Twist``, ``geometry_msgs/msg/PoseStamped``). The
scene (``runtime.observe.scene_tap``, ``planner.views.scene``) goes on ``/scene/*``, ``/tf`` and ``/log`` in
Foxglove's protobuf schemas (``foxglove.SceneUpdate``, ``foxglove.FrameTransforms``,
``foxglove.Log``), so the 3D panel draws the corridor, walls, cells, links and the desired
shape. ``log_time`` is the receive time (UNIX ns), ``publish_time`` the payload's own time
(``t`` or ``t_exec``, UNIX s) when it has one. Callbacks only enqueue; one thread
(``runtime.observe.tap``) owns the writer.

Files: while running, records are written unchunked to ``.<name>.<pid>.tmp`` and flushed to
the OS at least every ``flush_s`` (0.2 s), so a logger killed at any moment (SIGKILL, crash)
leaves a partial file whose complete records are all valid; ``recover_runlog(path)`` turns it
into a finished ``path`` (atomic) and reports how many messages it kept. On ``close`` the file
is rewritten chunked (zstd) and indexed (chunk and message indexes, summary with statistics),
fsynced and renamed into place.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator

from planner.errors import BadInput

if TYPE_CHECKING:
    from runtime.observe.scene_tap import SceneSettings
    from runtime.observe.tap import ZenohTap
    from runtime.vehicle.ros2_profile import Ros2Settings

class McapSink:
    """The tap's sink writing an MCAP file (unchunked while running; see the module doc)."""

    def __init__(self, file: Any) -> None:
        from mcap.writer import Writer

        from planner.views.scene_mcap import FoxgloveChannels

        self.file = file
        self.writer = Writer(file, use_chunking=False)  # every record on disk as it comes
        self.writer.start(profile="", library="atugv runlog")
        self.fox = FoxgloveChannels(self.writer)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._seq = 0

    def raw(self, topic: str, message_encoding: str, schema: tuple[str, str, bytes], data: bytes, log_ns: int, publish_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            name, encoding, sdata = schema
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._schemas[name] = self.writer.register_schema(name=name, encoding=encoding, data=sdata)
            ch = self._channels[topic] = self.writer.register_channel(topic=topic, message_encoding=message_encoding, schema_id=sid)
        self.writer.add_message(ch, log_time=log_ns, data=data, publish_time=publish_ns, sequence=self._seq)
        self._seq += 1

    def scene(self, topic: str, message: Any, log_ns: int) -> None:
        self.fox.add(topic, message, log_ns)

    def idle(self) -> None:
        self.file.flush()  # to the OS: survives a kill of this process

    def salvage(self) -> bool:
        """After a failed write (a full disk): close the file, cut it back to its whole
        records and end it (``DataEnd``, ``Footer``, magic: 50 bytes, in room the cut freed);
        whether it is now a complete (unchunked, unindexed) MCAP file."""
        try:
            self.file.close()  # flushing the rest may fail again: the file is closed anyway
        except OSError:
            pass
        name = self.file.name
        good = whole_records(name)
        try:
            os.truncate(name, good)
            with open(name, "ab") as f:
                f.write(_MCAP_END)
                f.flush()
                os.fsync(f.fileno())
            return True
        except OSError:
            try:
                os.truncate(name, good)
            except OSError:
                pass
            return False

    def finish(self) -> None:
        self.writer.finish()
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()


def whole_records(path: str | Path) -> int:
    """The length (bytes) of the longest prefix of an unchunked MCAP file that ends with a
    whole record (a record is its opcode, its uint64 length and that many bytes)."""
    size = os.path.getsize(path)
    pos = 8  # the magic
    with open(path, "rb") as f:
        while pos + 9 <= size:
            f.seek(pos + 1)
            (length,) = struct.unpack("<Q", f.read(8))
            if pos + 9 + length > size:
                break
            pos += 9 + length
    return min(pos, size)


# an MCAP file's end without a summary: DataEnd (crc 0: not computed), Footer (no summary), magic
_MCAP_END = (b"\x0f" + struct.pack("<QI", 4, 0) + b"\x02" + struct.pack("<QQQI", 20, 0, 0, 0) + b"\x89MCAP0\r\n")


class RunLogger:
    """Logs every sample of ``key_expr`` on ``session`` (and, with ``ros2``, the robots' ROS 2
    topics) into the MCAP file ``path``, with the Foxglove scene unless ``scene`` is False.
    ``set_plan`` gives the scene a plan before it is armed; an armed plan it does not know is
    fetched from the service's archive."""

    def __init__(self, session: Any, path: str | Path, key_expr: str = "atugv/**", flush_s: float = 0.2, *, scene: bool = True,
                 ros2: "Ros2Settings | None" = None, scene_settings: "SceneSettings | None" = None,
                 on_error: "Callable[[BaseException], None] | None" = None) -> None:
        self.path = Path(path)
        self.on_error = on_error  # told at once when writing fails (a full disk); logging stops there
        self.flush_s = flush_s
        self.key_expr = key_expr
        self.session = session
        self._scene, self._ros2, self._scene_settings = scene, ros2, scene_settings
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._tap: ZenohTap | None = None
        self._sink: McapSink | None = None

    @property
    def count(self) -> int:
        """Samples logged (JSON and ROS 2), not counting the scene."""
        return self._tap.count if self._tap is not None else 0

    @property
    def skipped(self) -> int:
        return self._tap.skipped if self._tap is not None else 0

    @property
    def scene_count(self) -> int:
        return self._tap.scene_count if self._tap is not None else 0

    def start(self) -> "RunLogger":
        from runtime.observe.scene_tap import LiveScene, SceneSettings
        from runtime.observe.tap import ZenohTap

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._sink = McapSink(open(self._tmp, "wb"))
        scene = LiveScene(self._scene_settings or SceneSettings()) if self._scene else None
        self._tap = ZenohTap(self.session, self._sink, key_expr=self.key_expr, scene=scene, ros2=self._ros2, flush_s=self.flush_s,
                             on_error=self.on_error).start()
        return self

    @property
    def tmp(self) -> Path:
        """The file being written (renamed to ``path`` when the logger closes)."""
        return self._tmp

    def set_plan(self, plan: Any) -> None:
        if self._tap is not None:
            self._tap.set_plan(plan)

    def close(self) -> Path:
        """Stop logging, rewrite the file chunked and indexed, fsync it, rename it into place; the path."""
        if self._tap is None or self._sink is None:
            return self.path
        tap, sink = self._tap, self._sink
        self._sink = None
        try:
            tap.close()
        except OSError as exc:  # writing failed (a full disk): keep what was written
            return self._salvage(sink, exc)
        except BaseException:
            sink.finish()
            self._tmp.unlink(missing_ok=True)
            raise
        sink.finish()
        done = self.path.with_name(f".{self.path.name}.{os.getpid()}.chunked")
        _transcode(self._tmp, done, "atugv runlog")
        os.replace(done, self.path)
        self._tmp.unlink()
        return self.path

    def _salvage(self, sink: McapSink, exc: OSError) -> Path:
        """The file after a failed write: its whole records ended as a complete MCAP file at
        ``path`` (chunked when the disk has room for that, else as written); ``BadInput``
        saying what was kept, or where the partial file is when not even its end fits."""
        why = exc.strerror or str(exc)
        if not sink.salvage():
            raise BadInput(f"{self.path}: cannot write ({why}); the messages up to then are in {self._tmp} (unfinished: "
                           f"free some space, then `atugv record --recover -o {self.path}`)")
        done = self.path.with_name(f".{self.path.name}.{os.getpid()}.chunked")
        try:
            kept: int | None = _transcode(self._tmp, done, "atugv runlog")
            self._tmp.unlink()
        except OSError:  # no room for a chunked copy: the ended file as written
            done.unlink(missing_ok=True)
            done, kept = self._tmp, None
        os.chmod(done, 0o644)
        os.replace(done, self.path)
        raise BadInput(f"{self.path}: cannot write ({why}); recording stopped, "
                       + (f"{kept} messages" if kept is not None else "the messages up to then") + f" kept in {self.path}")

    def __enter__(self) -> "RunLogger":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _transcode(src: Path, dst: Path, library: str) -> int:
    """Copy every complete record of the MCAP file ``src`` (a torn tail is dropped) into ``dst``,
    chunked (zstd) and indexed, fsynced; the number of messages kept."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    kept = 0
    with open(src, "rb") as f, open(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="", library=library)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                # a finished file repeats its schemas and channels in the summary: once each
                if isinstance(rec, Schema) and rec.id not in schemas:
                    schemas[rec.id] = writer.register_schema(name=rec.name, encoding=rec.encoding, data=rec.data)
                elif isinstance(rec, Channel) and rec.schema_id in schemas and rec.id not in channels:
                    channels[rec.id] = writer.register_channel(topic=rec.topic, message_encoding=rec.message_encoding,
                                                               schema_id=schemas[rec.schema_id])
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    writer.add_message(channels[rec.channel_id], log_time=rec.log_time, data=rec.data,
                                       publish_time=rec.publish_time, sequence=rec.sequence)
                    kept += 1
        except (McapError, EOFError, ValueError, struct.error):
            pass  # the torn tail of a killed writer
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    os.chmod(dst, 0o644)
    return kept


def partial_runlogs(path: str | Path) -> list[Path]:
    """Partial files a killed ``RunLogger`` of ``path`` left behind, newest first."""
    path = Path(path)
    found = list(path.parent.glob(f".{path.name}.*.tmp"))
    return sorted(found, key=lambda p: p.stat().st_mtime, reverse=True)


def recover_runlog(path: str | Path) -> int | None:
    """Finish the newest partial file of ``path`` (a logger was killed): every complete record
    is kept, a torn last record dropped, the result written atomically to ``path`` and the
    partial removed. Returns the number of messages kept, or None when there is nothing to
    recover (``path`` exists, or no partial file)."""
    path = Path(path)
    partials = partial_runlogs(path)
    if path.exists() or not partials:
        return None
    src = partials[0]
    tmp = path.with_name(f".{path.name}.recover.tmp")
    kept = _transcode(src, tmp, "atugv runlog (recovered)")
    os.replace(tmp, path)
    src.unlink()
    return kept


def channel_counts(path: str | Path) -> dict[str, int]:
    """Messages per topic of a finished run log, from its own summary statistics."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        raise BadInput(f"{path}: no summary (not a finished run log; recover_runlog finishes a partial one)")
    counts = summary.statistics.channel_message_counts
    return {ch.topic: counts.get(cid, 0) for cid, ch in summary.channels.items()}


def iter_runlog(path: str | Path) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """(topic, log_time ns, message) of every JSON message of an MCAP run log, in log-time
    order (the scene and the ROS 2 CDR channels are left out)."""
    from mcap.reader import make_reader

    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise BadInput(f"{path}: file not found") from None
    with f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                yield channel.topic, message.log_time, json.loads(message.data)


def read_runlog(path: str | Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """Messages of a run log grouped by topic: topic -> [(log_time ns, message), ...]."""
    out: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    for topic, t, msg in iter_runlog(path):
        out.setdefault(topic, []).append((t, msg))
    return out


__all__ = ["McapSink", "RunLogger", "channel_counts", "iter_runlog", "partial_runlogs", "read_runlog", "recover_runlog"]
