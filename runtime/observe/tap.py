"""A tap on a run's Zenoh traffic: every sample, and the Foxglove scene it draws, to a sink.

``ZenohTap`` subscribes ``key_expr`` (default ``atugv/**``) and, with ``ros2`` settings, the
robots' ROS 2 topics in every namespace (``cmd_vel`` Twist, ``pose`` PoseStamped, CDR).
Callbacks only enqueue (receive time, UNIX ns); one worker thread hands each sample to the
sink (``Sink.raw``: JSON objects with their JSON Schema, ROS 2 CDR with its ``ros2msg``
schema; payloads that are neither are counted in ``skipped``) and to a ``LiveScene`` whose
messages go to ``Sink.scene``. When an armed plan is unknown to the scene, it is fetched on a
helper thread from the streamer that armed it (``keys.stream_plan_key``, ``runtime.streaming.plan_share``)
or else from the planner service's archive (``keys.archive_key``). The run log
(``runtime.observe.runlog``) and the live view (``runtime.observe.view``) are its two sinks.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from typing import Any, Callable, Mapping, Protocol

from planner.documents.plan_document import PlanDocument
from planner.errors import AtugvError
from planner.views.scene import TOPIC_LOG, log_message
from runtime.observe.scene_tap import LiveScene, SceneMessage
from runtime.vehicle.ros2_profile import POSE_STAMPED, TWIST, Ros2Settings, msg_definition

ROS2_TOPICS = (("cmd_vel", TWIST), ("pose", POSE_STAMPED))  # (topic name, message type) of each robot


class Sink(Protocol):
    def raw(self, topic: str, message_encoding: str, schema: tuple[str, str, bytes], data: bytes, log_ns: int, publish_ns: int) -> None:
        """One sample: ``schema`` is (name, encoding, data)."""

    def scene(self, topic: str, message: Any, log_ns: int) -> None:
        """One Foxglove message (``foxglove.messages``)."""

    def idle(self) -> None:
        """Called at least every ``flush_s`` by the worker (e.g. to flush a file)."""


_STOP = object()


def json_schema(topic: str) -> tuple[str, str, bytes]:
    from runtime.observe.schemas import schema_for

    name, schema = schema_for(topic)
    return name, "jsonschema", json.dumps(schema).encode()


class ZenohTap:
    """Samples of ``session`` to ``sink`` (and through ``scene``); ``start()``/``close()``."""

    def __init__(self, session: Any, sink: Sink, *, key_expr: str = "atugv/**", scene: LiveScene | None = None,
                 ros2: Ros2Settings | None = None, fetch_plans: bool = True, flush_s: float = 0.2,
                 on_error: Callable[[BaseException], None] | None = None) -> None:
        self.session, self.sink, self.key_expr = session, sink, key_expr
        self.on_error = on_error  # told at once when the sink fails (e.g. a full disk); the tap then stops taking samples
        self.failed = threading.Event()
        self.scene, self.ros2, self.fetch_plans, self.flush_s = scene, ros2, fetch_plans, flush_s
        self.count = 0  # samples given to the sink
        self.skipped = 0  # payloads neither a JSON object nor a ROS 2 message
        self.scene_count = 0
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._subs: list[Any] = []
        self._fetching: dict[str, threading.Thread] = {}
        self._schemas: dict[str, tuple[str, str, bytes]] = {}
        self.error: BaseException | None = None

    def start(self) -> "ZenohTap":
        self._thread = threading.Thread(target=self._run, name="zenoh-tap", daemon=True)
        self._thread.start()
        self._subs = [self.session.declare_subscriber(self.key_expr, self._on_sample)]
        if self.ros2 is not None:
            for name, msgtype in ROS2_TOPICS:
                self._subs.append(self.session.declare_subscriber(self.ros2.any_namespace(name, msgtype), self._on_ros2(name, msgtype)))
        return self

    def set_plan(self, plan: PlanDocument | Mapping[str, Any]) -> None:
        """Tell the scene the plan (e.g. the demo's, before it is armed)."""
        self._queue.put(("plan", PlanDocument.of(plan), time.time_ns()))

    def _on_sample(self, sample: Any) -> None:
        if self.failed.is_set():
            return
        self._queue.put(("json", str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def _on_ros2(self, name: str, msgtype: str):
        def cb(sample: Any) -> None:
            if self.failed.is_set():
                return
            self._queue.put(("cdr", str(sample.key_expr), sample.payload.to_bytes(), time.time_ns(), name, msgtype))

        return cb

    def _emit(self, messages: list[SceneMessage], log_ns: int) -> None:
        for topic, msg in messages:
            self.sink.scene(topic, msg, log_ns)
            self.scene_count += 1

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "json":
            _, topic, data, recv_ns = item
            try:
                msg = json.loads(data)
            except (UnicodeDecodeError, ValueError):
                msg = None
            if not isinstance(msg, dict):
                self.skipped += 1
                return
            stamp = msg.get("t", msg.get("t_exec"))
            publish_ns = recv_ns
            if isinstance(stamp, (int, float)) and not isinstance(stamp, bool) and 0 < stamp < 1e11:
                publish_ns = int(stamp * 1e9)
            schema = self._schemas.get(topic)
            if schema is None:
                schema = self._schemas[topic] = json_schema(topic)
            self.sink.raw(topic, "json", schema, data, recv_ns, publish_ns)
            self.count += 1
            if self.scene is not None:
                self._emit(self.scene.on_sample(topic, data, recv_ns / 1e9), recv_ns)
        elif kind == "cdr":
            _, key, data, recv_ns, name, msgtype = item
            assert self.ros2 is not None
            ns = self.ros2.namespace_of(key, name, msgtype)
            topic = f"/{ns}/{name}" if ns else f"/{name}"
            self.sink.raw(topic, "cdr", (msgtype, "ros2msg", msg_definition(msgtype).encode()), data, recv_ns, recv_ns)
            self.count += 1
            cell = self.ros2.cell_of(key, name, msgtype)
            if self.scene is not None and msgtype == POSE_STAMPED and cell is not None:
                self._emit(self.scene.on_pose_stamped(cell, data, recv_ns / 1e9), recv_ns)
        elif kind == "plan" and self.scene is not None:
            _, doc, now_ns = item
            self._emit(self.scene.set_plan(doc, now_ns / 1e9), now_ns)
        elif kind == "log":
            _, level, text, now_ns = item
            self._emit([(TOPIC_LOG, log_message(now_ns / 1e9, level, text))], now_ns)

    def _fetch(self, plan_id: str) -> None:
        from runtime.streaming.plan_share import fetch_armed_plan

        try:
            self._queue.put(("plan", fetch_armed_plan(self.session, plan_id, timeout=2.0), time.time_ns()))
        except AtugvError as exc:
            self._queue.put(("log", "warning", f"no scene for plan {plan_id}: {exc}", time.time_ns()))

    def _run(self) -> None:
        last_idle = time.monotonic()
        try:
            while True:
                try:
                    item = self._queue.get(timeout=self.flush_s)
                except queue.Empty:
                    item = None
                if time.monotonic() - last_idle >= self.flush_s:
                    self.sink.idle()
                    last_idle = time.monotonic()
                if item is None:
                    continue
                if item is _STOP:
                    return
                self._handle(item)
                wanted = self.scene.wanted if self.scene is not None else None
                if wanted is not None and self.fetch_plans and wanted not in self._fetching:
                    th = threading.Thread(target=self._fetch, args=(wanted,), name="tap-fetch", daemon=True)
                    th.start()
                    self._fetching[wanted] = th
        except BaseException as exc:  # surfaced by close(), and told at once to on_error
            self.error = exc
            self.failed.set()
            if self.on_error is not None:
                self.on_error(exc)

    def close(self) -> None:
        """Stop taking samples, drain the queue, wait for the worker (raises its error)."""
        for s in self._subs:
            s.undeclare()
        self._subs = []
        started = self._thread is not None
        if self._thread is not None:  # first the worker, the only one that starts fetches
            self._queue.put(_STOP)
            self._thread.join()
            self._thread = None
        for th in self._fetching.values():
            th.join(timeout=7.0)  # a fetch takes 6 s at most: never leave a get running on a closing session
        if started and self.error is not None:
            raise self.error


__all__ = ["ROS2_TOPICS", "Sink", "ZenohTap", "json_schema"]
