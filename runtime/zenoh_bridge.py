"""The one place that opens Zenoh sessions.

Default (embedded): a peer listening on tcp/127.0.0.1:7447 with multicast scouting off, so the
demo needs no router. ``--config FILE.json5`` loads a Zenoh configuration (see configs/zenoh/);
``--listen``/``--connect`` override the endpoints. Always use ``open_session`` as a context
manager: zenoh-python hangs at interpreter exit if a session is left open.
"""

from __future__ import annotations

import argparse
import json
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

from planner.errors import BadInput

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)


@dataclass(frozen=True)
class ZenohSettings:
    """Where a session listens and connects. Empty ``listen`` and ``connect`` with no config
    file mean the embedded default."""

    config_file: Path | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: str | None = None

    def to_config(self):
        """A ``zenoh.Config`` for these settings."""
        import zenoh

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
        return out


def peer_settings(listen: Sequence[str] = (), connect: Sequence[str] = ()) -> ZenohSettings:
    """Peer settings with explicit endpoints (tests use random loopback ports)."""
    return ZenohSettings(listen=tuple(listen), connect=tuple(connect))


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """The shared Zenoh flags of every runtime command."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--config", type=Path, default=None, help="Zenoh JSON5 configuration file")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/192.0.2.1:7447")
    g.add_argument("--mode", choices=("peer", "client", "router"), default=None)


def settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    if args.config is not None and not Path(args.config).is_file():
        raise BadInput(f"--config: file not found: {args.config}")
    return ZenohSettings(
        config_file=args.config,
        listen=tuple(args.listen),
        connect=tuple(args.connect),
        mode=args.mode,
    )


def session_config_from_args(args: argparse.Namespace):
    """A ``zenoh.Config`` from the shared flags."""
    return settings_from_args(args).to_config()


@contextmanager
def open_session(config) -> Iterator["zenoh.Session"]:  # noqa: F821
    """Open a session from a ``zenoh.Config`` or ``ZenohSettings``; closed on exit."""
    import zenoh

    if isinstance(config, ZenohSettings):
        config = config.to_config()
    try:
        session = zenoh.open(config)
    except Exception as exc:
        raise BadInput(f"zenoh: cannot open session: {exc}") from None
    with session:
        yield session
