"""Thin Zenoh wiring of the servo gateway: subscribers, publishers, liveliness token."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Mapping

from firmware_iface.servo_map import ServoMap
from runtime import keys
from runtime.abort import LatchKeeper
from runtime.gateway.core import Gateway, GatewayConfig, NodeHandle
from runtime.wire import dumps


def serve_gateway(session, servo_map: ServoMap, nodes: Mapping[int, NodeHandle],
                  stop: threading.Event, *, config: GatewayConfig = GatewayConfig(),
                  on_status: Callable[[dict], None] | None = None,
                  on_ready: Callable[[Gateway], None] | None = None) -> Gateway:
    """Run a gateway on an open ``zenoh.Session`` until ``stop``; everything is undeclared after."""
    with contextlib.ExitStack() as stack:
        pub_state = session.declare_publisher(keys.ELBOW_STATE)
        stack.callback(pub_state.undeclare)
        pub_status = session.declare_publisher(keys.GATEWAY_STATUS)
        stack.callback(pub_status.undeclare)

        def publish_status(status: dict) -> None:
            pub_status.put(dumps(status))
            if on_status is not None:
                on_status(status)

        gateway = Gateway(servo_map, nodes, lambda d: pub_state.put(dumps(d)), publish_status,
                          config=config)
        for key, handler in ((keys.ELBOW_SETPOINTS, gateway.on_setpoint),
                             (keys.CONTROL_ARM, gateway.on_arm),
                             (keys.CONTROL_ABORT, gateway.on_abort)):
            sub = session.declare_subscriber(
                key, lambda sample, h=handler: h(sample.payload.to_bytes()))
            stack.callback(sub.undeclare)
        latch = LatchKeeper(session, "gateway", gateway.abort_in_force, gateway.on_latched_abort,
                            lambda: gateway.last_arm_wall).start()
        stack.callback(latch.close)
        token = session.liveliness().declare_token(keys.ALIVE_GATEWAY)
        stack.callback(token.undeclare)
        if on_ready is not None:
            on_ready(gateway)
        gateway.run(stop)
        return gateway
