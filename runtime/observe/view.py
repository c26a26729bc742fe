"""``atugv view``: the run's Foxglove scene served live over the Foxglove WebSocket protocol.

A ``ZenohTap`` (``runtime.observe.tap``) on the Zenoh traffic feeds a ``foxglove-sdk`` WebSocket
server (the Foxglove WebSocket protocol) through its own ``foxglove.Context``. The SDK's server
listens on a loopback port of its own; viewers connect to ``runtime.observe.ws_front``, which
accepts both names of the protocol (``foxglove.websocket.v1``, ``foxglove.sdk.v1``: foxglove-sdk
0.30 alone refuses the first) and relays to it. The same
channels as the run log (``runtime.observe.runlog``): the scene (``/scene/corridor``,
``/scene/vehicle``, ``/scene/desired``, ``/tf``, ``/log``, Foxglove's protobuf schemas), every
``atugv/**`` message in JSON with its JSON Schema and, with ``--ros2``, the robots' ROS 2 CDR
topics. The static scene is re-sent every ``static_every_s`` for viewers that connect late.
Loopback by default; the server accepts no messages from viewers (no client publish, no
services), it only shows. In Foxglove: Open connection, Foxglove WebSocket, ``ws://HOST:PORT``.
"""

from __future__ import annotations

import ipaddress
import signal
import sys
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping

from planner.documents.plan_document import PlanDocument
from planner.errors import BadInput

if TYPE_CHECKING:
    from runtime.observe.tap import ZenohTap
    from runtime.observe.ws_front import WsFront
    from runtime.vehicle.ros2_profile import Ros2Settings


@dataclass(frozen=True)
class ViewSettings:
    """Where the server listens (host, TCP port), the scene rate (Hz) and how often the static
    scene is re-sent (s)."""

    host: str = "127.0.0.1"
    port: int = 8765
    scene_hz: float = 20.0
    static_every_s: float = 2.0

    def __post_init__(self) -> None:
        if not (isinstance(self.port, int) and 0 <= self.port <= 65535):
            raise BadInput(f"--view-port: must be in 0..65535, got {self.port!r}")
        if not self.host:
            raise BadInput("--host: must not be empty")

    @property
    def loopback(self) -> bool:
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False


class FoxgloveSink:
    """The tap's sink logging to the channels of a ``foxglove.Context``."""

    def __init__(self, context: Any) -> None:
        self.context = context
        self._channels: dict[str, Any] = {}

    def declare_scene(self) -> None:
        """Advertise every scene topic at once, so a viewer subscribes before the first message."""
        from planner.views.scene import TOPIC_SCHEMAS

        for topic, cls in TOPIC_SCHEMAS.items():
            self._channel(topic, cls.get_schema(), "protobuf")

    def _channel(self, topic: str, schema: Any, encoding: str) -> Any:
        import foxglove

        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding=encoding, context=self.context)
        return ch

    def raw(self, topic: str, message_encoding: str, schema: tuple[str, str, bytes], data: bytes, log_ns: int, publish_ns: int) -> None:
        import foxglove

        name, encoding, sdata = schema
        self._channel(topic, foxglove.Schema(name=name, encoding=encoding, data=sdata), message_encoding).log(data, log_time=log_ns)

    def scene(self, topic: str, message: Any, log_ns: int) -> None:
        self._channel(topic, type(message).get_schema(), "protobuf").log(message.encode(), log_time=log_ns)

    def idle(self) -> None:
        pass

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()
        self._channels = {}


class LiveView:
    """The live scene of the traffic on ``session``, served at ``ws://host:port``; ``start()`` /
    ``close()`` or ``with``."""

    def __init__(self, session: Any, settings: ViewSettings = ViewSettings(), *, ros2: "Ros2Settings | None" = None,
                 plan: PlanDocument | Mapping[str, Any] | None = None) -> None:
        self.session, self.settings, self.ros2, self.plan = session, settings, ros2, plan
        self._server: Any = None
        self._front: WsFront | None = None
        self._tap: ZenohTap | None = None
        self._sink: FoxgloveSink | None = None
        self.port: int | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.settings.host}:{self.port}"

    def start(self) -> "LiveView":
        import foxglove

        from runtime.observe.scene_tap import LiveScene, SceneSettings
        from runtime.observe.tap import ZenohTap
        from runtime.observe.ws_front import WsFront

        context = foxglove.Context()
        try:  # the SDK's server on a loopback port of its own, behind the front that takes both protocol names
            self._server = foxglove.start_server(name="atugv", host="127.0.0.1", port=0, context=context)
        except Exception as exc:  # the SDK raises its own error types
            raise BadInput(f"--view-port {self.settings.port}: cannot start the Foxglove server: {exc}") from None
        try:
            self._front = WsFront(self.settings.host, self.settings.port, int(self._server.port)).start()
        except OSError as exc:  # address in use, bad host
            self._server.stop()
            self._server = None
            raise BadInput(f"--view-port {self.settings.port}: cannot serve on {self.settings.host}: {exc.strerror or exc}") from None
        self.port = self._front.port
        self._sink = FoxgloveSink(context)
        self._sink.declare_scene()
        scene = LiveScene(SceneSettings(scene_hz=self.settings.scene_hz, static_every_s=self.settings.static_every_s))
        self._tap = ZenohTap(self.session, self._sink, scene=scene, ros2=self.ros2).start()
        if self.plan is not None:
            self._tap.set_plan(self.plan)
        return self

    def set_plan(self, plan: PlanDocument | Mapping[str, Any]) -> None:
        if self._tap is not None:
            self._tap.set_plan(plan)

    def close(self) -> None:
        if self._tap is not None:
            self._tap.close()
            self._tap = None
        if self._sink is not None:
            self._sink.close()
            self._sink = None
        if self._front is not None:
            self._front.close()
            self._front = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> "LiveView":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()


def run_view(args: Any) -> int:
    """``atugv view [--host H] [--view-port PORT] [--plan PLAN.json] [--ros2 ...]``: serve until Ctrl-C/SIGTERM."""
    from planner.documents.plan_document import read_plan
    from runtime.termination import wait_for_termination
    from runtime.vehicle.ros2_profile import settings_from_args as ros2_settings_from_args
    from runtime.zenoh_bridge import observer_settings_from_args, open_session

    settings = ViewSettings(host=args.host, port=args.port)
    plan = read_plan(args.plan) if args.plan is not None else None
    ros2 = ros2_settings_from_args(args) if args.ros2 else None
    if not settings.loopback:
        print(f"atugv view: warning: serving on {settings.host}: anyone who reaches it sees the run (read only)", file=sys.stderr)
    with open_session(observer_settings_from_args(args)) as session:
        with LiveView(session, settings, ros2=ros2, plan=plan) as view:
            stop = threading.Event()
            early = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
            try:  # a signal right after the line below (a niced process may wait there) still stops it cleanly
                print(f"atugv view: serving the live scene on {view.url} (Foxglove: Open connection > Foxglove WebSocket > "
                      f"{view.url}); Ctrl-C to stop", file=sys.stderr, flush=True)
                wait_for_termination(stop)
            finally:
                for sig, h in early.items():
                    signal.signal(sig, h)
    return 0


__all__ = ["FoxgloveSink", "LiveView", "ViewSettings", "run_view"]
