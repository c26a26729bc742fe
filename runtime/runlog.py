"""Run logs in MCAP: every Zenoh sample under a key expression, stamped with its receive time.

Each Zenoh key becomes an MCAP channel of the same topic name with JSON message encoding and a
JSON Schema (``jsonschema``) per message family, so the file opens in Foxglove. ``log_time``
is the receive time (UNIX ns), ``publish_time`` the payload's own time (``t`` or ``t_exec``,
UNIX s) when it has one. Callbacks only enqueue; one writer thread owns the MCAP writer. The
file is written under a temporary name and renamed on ``close`` (atomic). Payloads that are
not JSON objects (e.g. ROS 2 CDR) are counted in ``skipped`` and not logged.

Kill-safety: records are written unchunked and the file is flushed to the OS at least every
``flush_s`` (0.2 s), so a logger killed at any moment (SIGKILL, crash) leaves a partial file
``.<name>.<pid>.tmp`` whose complete records are all valid; ``recover_runlog(path)`` turns it
into a finished ``path`` (atomic) and reports how many messages it kept. Only the last
``flush_s`` of messages can be lost, never the file.
"""

from __future__ import annotations

import json
import os
import queue
import struct
import threading
import time
from pathlib import Path
from typing import Any, Iterator

from planner.errors import BadInput

_NUM = {"type": "number"}
_VEC = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}
_ANGLES = {"type": "object", "additionalProperties": _NUM}


def _obj(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props}


# (key prefix, schema name, JSON schema); the first matching prefix wins.
SCHEMAS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("atugv/mocap/cell/", "atugv.MocapPose", _obj("MocapPose", {"t": _NUM, "p": _VEC, "yaw": _NUM})),
    ("atugv/setpoint/cell/", "atugv.CellSetpoint", _obj("CellSetpoint", {
        "plan_id": {"type": "string"}, "seq": {"type": "integer"}, "t_exec": _NUM, "p": _VEC, "v": _VEC, "a": _VEC})),
    ("atugv/setpoint/elbows", "atugv.ElbowSetpoints", _obj("ElbowSetpoints", {
        "plan_id": {"type": "string"}, "seq": {"type": "integer"}, "t_exec": _NUM, "angles": _ANGLES})),
    ("atugv/sim/cmd/", "atugv.SimCommand", _obj("SimCommand", {"t": _NUM, "v": _VEC})),
    ("atugv/state/agent/", "atugv.AgentState", _obj("AgentState", {
        "t": _NUM, "cell": {"type": "integer"}, "mode": {"type": "string"}, "plan_id": {"type": ["string", "null"]},
        "seq": {"type": "integer"}, "v": _VEC, "error": {"type": ["number", "null"]},
        "dropped": {"type": "integer"}, "ignored": {"type": "integer"}, "refused": {"type": "integer"},
        "bad": {"type": "integer"}})),
    ("atugv/state/elbows", "atugv.ElbowState", _obj("ElbowState", {"t": _NUM, "angles": _ANGLES, "ok": {"type": "boolean"}})),
    ("atugv/control/arm", "atugv.Arm", _obj("Arm", {"plan_id": {"type": "string"}, "t_start": _NUM})),
    ("atugv/control/abort", "atugv.Abort", _obj("Abort", {"reason": {"type": "string"}})),
    ("", "atugv.Json", {"title": "Json", "type": "object"}),
)


def schema_for(topic: str) -> tuple[str, dict[str, Any]]:
    for prefix, name, schema in SCHEMAS:
        if topic.startswith(prefix):
            return name, schema
    raise AssertionError("unreachable: the last prefix matches every topic")


_STOP = object()


class RunLogger:
    """Logs every sample of ``key_expr`` on ``session`` into the MCAP file ``path``."""

    def __init__(self, session: Any, path: str | Path, key_expr: str = "atugv/**", flush_s: float = 0.2) -> None:
        self.path = Path(path)
        self.flush_s = flush_s
        self.key_expr = key_expr
        self.session = session
        self.count = 0
        self.skipped = 0
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._thread: threading.Thread | None = None
        self._sub: Any = None
        self._error: BaseException | None = None
        self._file: Any = None

    def start(self) -> "RunLogger":
        from mcap.writer import Writer

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self._tmp, "wb")
        self._writer = Writer(self._file, use_chunking=False)  # every record on disk as it comes
        self._writer.start(profile="", library="atugv runlog")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._thread = threading.Thread(target=self._run, name="runlog", daemon=True)
        self._thread.start()
        self._sub = self.session.declare_subscriber(self.key_expr, self._on_sample)
        return self

    def _on_sample(self, sample: Any) -> None:
        self._queue.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def _channel(self, topic: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            name, schema = schema_for(topic)
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
                self._schemas[name] = sid
            ch = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = ch
        return ch

    def _run(self) -> None:
        seq = 0
        last_flush = time.monotonic()
        try:
            while True:
                try:
                    item = self._queue.get(timeout=self.flush_s)
                except queue.Empty:
                    item = None
                if time.monotonic() - last_flush >= self.flush_s:
                    self._file.flush()  # to the OS: survives a kill of this process
                    last_flush = time.monotonic()
                if item is None:
                    continue
                if item is _STOP:
                    return
                topic, data, recv_ns = item
                try:
                    msg = json.loads(data)
                except (UnicodeDecodeError, ValueError):
                    msg = None
                if not isinstance(msg, dict):
                    self.skipped += 1
                    continue
                stamp = msg.get("t", msg.get("t_exec"))
                pub_ns = int(stamp * 1e9) if isinstance(stamp, (int, float)) and not isinstance(stamp, bool) and stamp > 0 else recv_ns
                self._writer.add_message(self._channel(topic), log_time=recv_ns, data=data, publish_time=pub_ns, sequence=seq)
                seq += 1
                self.count += 1
        except BaseException as exc:  # surfaced by close()
            self._error = exc

    def close(self) -> Path:
        """Stop logging, finish and fsync the file, rename it into place; the path."""
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._thread is None:
            return self.path
        self._queue.put(_STOP)
        self._thread.join()
        self._thread = None
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        if self._error is not None:
            self._tmp.unlink(missing_ok=True)
            raise self._error
        os.replace(self._tmp, self.path)
        return self.path

    def __enter__(self) -> "RunLogger":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()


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
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    path = Path(path)
    partials = partial_runlogs(path)
    if path.exists() or not partials:
        return None
    src = partials[0]
    tmp = path.with_name(f".{path.name}.recover.tmp")
    kept = 0
    with open(src, "rb") as f, open(tmp, "wb") as out:
        writer = Writer(out)
        writer.start(profile="", library="atugv runlog (recovered)")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = writer.register_schema(name=rec.name, encoding=rec.encoding, data=rec.data)
                elif isinstance(rec, Channel) and rec.schema_id in schemas:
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
    os.replace(tmp, path)
    src.unlink()
    return kept


def iter_runlog(path: str | Path) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """(topic, log_time ns, message) of every message of an MCAP run log, in log-time order."""
    from mcap.reader import make_reader

    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise BadInput(f"{path}: file not found") from None
    with f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            yield channel.topic, message.log_time, json.loads(message.data)


def read_runlog(path: str | Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """Messages of a run log grouped by topic: topic -> [(log_time ns, message), ...]."""
    out: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    for topic, t, msg in iter_runlog(path):
        out.setdefault(topic, []).append((t, msg))
    return out


__all__ = ["RunLogger", "SCHEMAS", "iter_runlog", "partial_runlogs", "read_runlog", "recover_runlog", "schema_for"]
