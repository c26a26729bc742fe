"""Which Dask schedulers a batch may use: loopback, TLS, or beyond loopback only when told.

The same rule as the Zenoh commands (``runtime.zenoh_bridge.check_exposure``): plans and
requests are not sent in the clear across a network unless ``--insecure`` says so (a warning on
stderr then). TLS uses Dask's ``tls://`` with a CA, a certificate and its key
(``scripts/make_test_certs.py`` makes test ones).
"""

from __future__ import annotations

import ipaddress
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from planner.errors import BadInput, one_line


@dataclass(frozen=True)
class TlsFiles:
    """PEM files: the CA that signed the scheduler's and workers' certificates, this client's
    certificate and its private key."""

    ca: Path
    cert: Path
    key: Path

    def security(self) -> Any:
        from distributed.security import Security

        for name, path in (("--tls-ca", self.ca), ("--tls-cert", self.cert), ("--tls-key", self.key)):
            if not Path(path).is_file():
                raise BadInput(f"{name}: '{path}' is not a file")
        return Security(tls_ca_file=str(self.ca), tls_client_cert=str(self.cert), tls_client_key=str(self.key),
                        require_encryption=True)


def tls_from_args(ca: Any, cert: Any, key: Any) -> TlsFiles | None:
    given = [x is not None for x in (ca, cert, key)]
    if not any(given):
        return None
    if not all(given):
        raise BadInput("--tls-ca, --tls-cert, --tls-key: give all three or none")
    return TlsFiles(Path(ca), Path(cert), Path(key))


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_scheduler_address(address: str, tls: TlsFiles | None, insecure: bool) -> Any:
    """The ``distributed.security.Security`` for ``address``, or ``BadInput`` naming why not:
    ``tcp://`` on loopback, ``tls://`` (anywhere) with the TLS files, ``tcp://`` beyond
    loopback only with ``insecure`` (warned)."""
    from distributed.comm import get_address_host

    scheme, sep, _ = address.partition("://")
    if sep and scheme not in ("tcp", "tls"):
        raise BadInput(f"--scheduler: scheme '{one_line(scheme)}://' is not one of: tcp://, tls://")
    try:
        if not sep:
            raise ValueError("no scheme")
        host = get_address_host(address)
    except (ValueError, TypeError) as exc:
        raise BadInput(f"--scheduler: '{one_line(address)}' is not a scheduler address (tcp://HOST:8786 or tls://HOST:8786): "
                       f"{one_line(str(exc))}") from None
    if scheme == "tls":
        if tls is None:
            raise BadInput(f"--scheduler: {address} is TLS: give --tls-ca, --tls-cert and --tls-key")
        return tls.security()
    if tls is not None:
        raise BadInput(f"--scheduler: {address} is tcp://, but TLS files were given: use tls://{address.split('://', 1)[1]}")
    if not is_loopback(host):
        if not insecure:
            raise BadInput(f"--scheduler: {address} is beyond loopback without TLS: plans and requests would cross the network "
                           "in the clear; use tls:// with --tls-ca/--tls-cert/--tls-key, a scheduler on 127.0.0.1, or --insecure")
        print(f"atugv: warning: --insecure: sending plans and requests to {address} without TLS", file=sys.stderr, flush=True)
    return None


__all__ = ["TlsFiles", "check_scheduler_address", "is_loopback", "tls_from_args"]
