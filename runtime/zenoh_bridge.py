"""The one place that opens Zenoh sessions.

Default (embedded): a peer listening on tcp/127.0.0.1:7447 with multicast scouting off, so the
demo needs no router. ``--config FILE.json5`` loads a Zenoh configuration (see configs/zenoh/);
``--listen``/``--connect`` override the endpoints. Always use ``open_session`` as a context
manager: zenoh-python hangs at interpreter exit if a session is left open.
"""

from __future__ import annotations

import argparse
import json
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence

if TYPE_CHECKING:
    import zenoh

from planner.errors import BadInput, Unreachable, one_line

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)
DEFAULT_CONNECT_TIMEOUT_S = 10.0  # one-shot commands (stream, check, goto, abort, sim --reset) give up after this
RETRY_NOTICE_S = 10.0  # long-running commands that wait for their router say so this often


@dataclass(frozen=True)
class ZenohSettings:
    """Where a session listens and connects. Empty ``listen`` and ``connect`` with no config
    file mean the embedded default."""

    config_file: Path | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: str | None = None
    insecure: bool = False  # accept listening beyond loopback without TLS and authentication
    # client mode: give up connecting after this (s); None keeps trying as the configuration
    # says (forever for the secure client), with a notice every RETRY_NOTICE_S
    connect_timeout_s: float | None = None
    retry_notice_s: float = RETRY_NOTICE_S  # how often a client that keeps trying says so (s)

    def to_config(self):
        """A ``zenoh.Config`` for these settings."""
        import zenoh

        for e in (*self.listen, *self.connect):
            _host(e)  # each endpoint well formed, named in the error otherwise

        if self.config_file is not None:
            try:
                conf = zenoh.Config.from_file(str(self.config_file))
            except Exception as exc:  # zenoh raises its own error type for parse errors
                raise BadInput(f"--config {self.config_file}: {exc}") from None
        else:
            conf = zenoh.Config()
            conf.insert_json5("mode", json.dumps(self.mode or "peer"))
            conf.insert_json5("scouting/multicast/enabled", "false")
            if not self.listen and not self.connect:
                conf.insert_json5("listen/endpoints", json.dumps(list(DEFAULT_LISTEN)))
            elif not self.listen:
                # a peer that only connects would otherwise listen on every interface
                conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        if self.mode is not None and self.config_file is not None:
            conf.insert_json5("mode", json.dumps(self.mode))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        return conf

    def as_client_of(self) -> "ZenohSettings":
        """Settings for a process that joins the session these settings listen on: it connects
        to the listen endpoints (or the default) and listens nowhere."""
        if self.config_file is not None:
            return self
        endpoints = self.connect or self.listen or DEFAULT_LISTEN
        return ZenohSettings(connect=tuple(endpoints), listen=(), mode=self.mode)

    def to_args(self) -> list[str]:
        """Command-line flags that reproduce these settings (for child processes)."""
        out: list[str] = []
        if self.config_file is not None:
            out += ["--config", str(self.config_file)]
        for e in self.listen:
            out += ["--listen", e]
        for e in self.connect:
            out += ["--connect", e]
        if self.mode is not None:
            out += ["--mode", self.mode]
        if self.insecure:
            out.append("--insecure")
        if self.connect_timeout_s is not None:
            out += ["--connect-timeout", f"{self.connect_timeout_s:g}"]
        return out


def peer_settings(listen: Sequence[str] = (), connect: Sequence[str] = ()) -> ZenohSettings:
    """Peer settings with explicit endpoints (tests use random loopback ports)."""
    return ZenohSettings(listen=tuple(listen), connect=tuple(connect))


def add_zenoh_arguments(parser: argparse.ArgumentParser, one_shot: bool = False) -> None:
    """The shared Zenoh flags of every runtime command. A ``one_shot`` command (it does one
    thing and exits) gives up connecting after ``DEFAULT_CONNECT_TIMEOUT_S`` by default; a
    long-running one keeps trying and says so."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--config", type=Path, default=None,
                   help="Zenoh JSON5 configuration file (default: the embedded loopback peer, configs/zenoh/peer_loopback.json5)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="repeatable, e.g. tcp/127.0.0.1:7447 (default: the configuration's; without --config tcp/127.0.0.1:7447)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="repeatable, e.g. tcp/192.0.2.1:7447 (default: the configuration's; without --config none)")
    g.add_argument("--mode", choices=("peer", "client", "router"), default=None, help="(default: the configuration's; without --config peer)")
    g.add_argument("--insecure", action="store_true",
                   help="allow listening beyond loopback without TLS and authentication (anyone on the network could command the robots)")
    g.add_argument("--connect-timeout", type=_connect_timeout, default=DEFAULT_CONNECT_TIMEOUT_S if one_shot else None,
                   metavar="SECONDS",
                   help="as a client, give up connecting to the router after this, exit 69; 0 = keep trying "
                        + (f"(default {DEFAULT_CONNECT_TIMEOUT_S:g})" if one_shot else
                           f"(default: keep trying, saying so every {RETRY_NOTICE_S:g} s)"))


def _connect_timeout(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be >= 0 s (0: keep trying), got {text}")
    return value


def settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    if args.config is not None and not Path(args.config).is_file():
        raise BadInput(f"--config: file not found: {args.config}")
    return ZenohSettings(
        config_file=args.config,
        listen=tuple(args.listen),
        connect=tuple(args.connect),
        mode=args.mode,
        insecure=bool(getattr(args, "insecure", False)),
        connect_timeout_s=getattr(args, "connect_timeout", None),
    )


def observer_settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    """Settings of a command that watches a running rig (``atugv view``, ``atugv record``):
    without ``--config``, ``--listen`` or ``--connect`` it joins the default endpoint
    (``DEFAULT_LISTEN``, where the rig's first process listens) instead of listening there."""
    settings = settings_from_args(args)
    if settings.config_file is None and not settings.listen and not settings.connect:
        return settings.as_client_of()
    return settings


def session_config_from_args(args: argparse.Namespace):
    """A ``zenoh.Config`` from the shared flags."""
    return settings_from_args(args).to_config()


def _host(endpoint: str) -> str | None:
    """The host of ``proto/host:port[?...][#...]``; None for endpoints without one."""
    if "/" not in endpoint:
        raise BadInput(f"zenoh endpoint '{endpoint}': expected PROTOCOL/HOST:PORT, e.g. tcp/127.0.0.1:7447")
    proto, rest = endpoint.split("/", 1)
    if proto.startswith("unixsock") or proto == "unixpipe":
        return None
    rest = rest.split("?", 1)[0].split("#", 1)[0]
    if ":" not in rest:
        raise BadInput(f"zenoh endpoint '{endpoint}': expected PROTOCOL/HOST:PORT, e.g. tcp/127.0.0.1:7447")
    host = rest.rsplit(":", 1)[0].strip("[]")
    return host


def _loopback(host: str | None) -> bool:
    import ipaddress

    if host is None or host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to any interface


def exposed_listen(config: Any) -> list[str]:
    """The listen endpoints of ``config`` reachable from other machines (Zenoh's default,
    when none are set, is every interface)."""
    raw = json.loads(config.get_json("listen/endpoints"))
    mode = json.loads(config.get_json("mode")) or "peer"
    endpoints = raw.get(mode, []) if isinstance(raw, dict) else (raw or [])
    return [e for e in endpoints if not _loopback(_host(e))]


def secured(config: Any, endpoints: Sequence[str]) -> bool:
    """TLS (or QUIC) on every one of ``endpoints`` and the peers authenticated (mutual TLS or
    user/password)."""
    if not all(e.split("/", 1)[0] in ("tls", "quic") for e in endpoints):
        return False
    mtls = json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    usrpwd = json.loads(config.get_json("transport/auth/usrpwd")) or {}
    return mtls or bool(usrpwd.get("dictionary_file") or usrpwd.get("user"))


def multicast_scouting(config: Any) -> bool:
    """Whether ``config`` scouts by UDP multicast (Zenoh's default when
    ``scouting/multicast/enabled`` is not set: 224.0.0.224:7446 on every interface, answering
    and connecting to the peers and routers it finds there)."""
    return json.loads(config.get_json("scouting/multicast/enabled")) is not False


def check_exposure(config: Any, insecure: bool) -> None:
    """Refuse to listen beyond loopback without TLS and authentication, or to scout by
    multicast (a plain peer on the network would be found and connected), unless ``insecure``
    (then warn once on stderr)."""
    import sys

    exposed = exposed_listen(config)
    open_listen = bool(exposed) and not secured(config, exposed)
    scouting = multicast_scouting(config)
    if not open_listen and not scouting:
        return
    what = []
    if open_listen:
        what.append(f"listening on {', '.join(exposed)} without TLS and authentication")
    if scouting:
        what.append("multicast scouting (scouting/multicast/enabled is not false: Zenoh's default, UDP 224.0.0.224:7446)")
    if not insecure:
        raise BadInput(f"zenoh: {' and '.join(what)} would let anyone on the network command the robots; use the secure "
                       "configuration (configs/zenoh/secure_router.json5, docs/runtime.md), listen on 127.0.0.1 with "
                       "scouting: { multicast: { enabled: false } }, or pass --insecure")
    print(f"atugv: warning: --insecure: {' and '.join(what)}", file=sys.stderr, flush=True)


@contextmanager
def open_session(config: Any) -> Iterator["zenoh.Session"]:
    """Open a session from a ``zenoh.Config`` or ``ZenohSettings``; closed on exit. A
    configuration that listens beyond loopback without TLS and authentication is refused
    unless the settings say ``insecure``. A client says on stderr where it connects and gives
    up after the settings' ``connect_timeout_s`` (``Unreachable``, exit 69); without one it
    keeps trying as its configuration says, with a notice every ``RETRY_NOTICE_S``. A command
    run under ``runtime.priority.role`` takes its niceness here, once its arguments are checked."""
    import zenoh

    insecure = False
    bound: float | None = None
    notice = RETRY_NOTICE_S
    if isinstance(config, ZenohSettings):
        insecure, bound, notice = config.insecure, config.connect_timeout_s, config.retry_notice_s
        config = config.to_config()
    check_exposure(config, insecure)
    from runtime.priority import apply_pending

    apply_pending()  # the command's role niceness (runtime.priority), before the session's threads start
    if _mode(config) == "client":
        session = _open_client(config, bound, notice)
    else:
        try:
            session = zenoh.open(config)
        except Exception as exc:
            raise BadInput(f"zenoh: cannot open session: {exc}") from None
    try:
        yield session
    finally:
        _close(session)


def _close(session: Any) -> None:
    """Close ``session``; a close that times out (seen on a machine with a load average of 30:
    ``ZError: close operation timed out!``, a traceback and exit 1 after a completed command)
    is a warning: the command's own result stands."""
    import sys

    import zenoh

    try:
        session.close()
    except zenoh.ZError as exc:
        print(f"atugv: warning: zenoh: closing the session: {one_line(str(exc))}", file=sys.stderr, flush=True)


def _mode(config: Any) -> str:
    return json.loads(config.get_json("mode")) or "peer"


def _configured_timeout_s(config: Any) -> float | None:
    """The client's own connect timeout (s; None: forever, as ``timeout_ms: -1``)."""
    raw = json.loads(config.get_json("connect/timeout_ms"))
    if isinstance(raw, dict):
        raw = raw.get("client")
    if raw is None:
        return 0.0  # Zenoh's client default: one try
    return None if raw < 0 else raw / 1000.0


def _open_client(config: Any, bound: float | None, notice_s: float = RETRY_NOTICE_S) -> Any:
    """Connect as a client: one attempt of ``bound`` s (> 0); or attempts of ``notice_s``
    until one succeeds, each failure said (``bound`` 0, or None with a configuration that
    retries forever); or (None) one attempt as configured."""
    import sys
    import time

    import zenoh

    raw = json.loads(config.get_json("connect/endpoints"))
    endpoints = ", ".join(raw.get("client", []) if isinstance(raw, dict) else (raw or [])) or "(no endpoint)"
    configured = _configured_timeout_s(config)
    forever = bound == 0 or (bound is None and configured is None)
    attempt = notice_s if forever else bound
    how = "until it answers (Ctrl-C to stop)" if forever else f"giving up after {attempt or configured:g} s"
    print(f"atugv: connecting to {endpoints} as a client, {how}...", file=sys.stderr, flush=True)
    if attempt is not None:
        config.insert_json5("connect/timeout_ms", json.dumps(max(1, int(attempt * 1000))))
        config.insert_json5("connect/exit_on_failure", "true")
    t0 = time.monotonic()
    while True:
        try:
            return zenoh.open(config)
        except Exception as exc:
            waited = time.monotonic() - t0
            why = ("no router answered, or it refused this client (wrong user, password or certificate: "
                   "check the router's log)")
            if not forever:
                raise Unreachable(f"zenoh: could not connect to {endpoints} within {attempt or configured:g} s: {why}; "
                                  f"--connect-timeout SECONDS waits longer ({type(exc).__name__})") from None
            print(f"atugv: still not connected to {endpoints} after {waited:.0f} s: {why}; still trying",
                  file=sys.stderr, flush=True)


def wait_matched(entity: Any, timeout: float) -> bool:
    """Wait up to ``timeout`` (s) until ``entity`` (a querier or a publisher) knows at least one
    matching queryable or subscriber: a fresh session does not know the routes to them yet, and a
    query or put before that reaches nobody. Whether one matched."""
    matched = threading.Event()
    listener = entity.declare_matching_listener(lambda status: matched.set() if status.matching else None)
    try:
        if entity.matching_status.matching:
            matched.set()
        return matched.wait(timeout)
    finally:
        listener.undeclare()


def trust_note(settings: ZenohSettings) -> str:
    """What a commanded process (agent, gateway) says at start about who may command it: with
    no authentication (the default loopback configuration) every process on this machine is
    trusted; with TLS and authentication only the identities the router's access rules allow."""
    conf = settings.to_config()
    mtls = json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    usrpwd = json.loads(conf.get_json("transport/auth/usrpwd")) or {}
    if mtls or usrpwd.get("user") or usrpwd.get("dictionary_file"):
        return "authenticated: only the identities the router's access rules allow may command it"
    return ("no authentication: every process on this machine may arm, switch and abort it (the default loopback "
            "configuration trusts this machine; docs/runtime.md, 'Trust')")
