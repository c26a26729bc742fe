#!/usr/bin/env python3
"""Make the files of the secure Zenoh configuration (docs/runtime.md, "Secure configuration").

    python scripts/make_test_certs.py OUT_DIR [--hosts localhost,127.0.0.1] [--days 30]
                                              [--cells 4] [--ros2-namespace 'robot{cell}']

writes into OUT_DIR (any folder, relative or absolute; created, mode 0700), with the Python
``cryptography`` library (no openssl):

- ``ca.pem``/``ca.key``: a test certificate authority (EC P-256);
- ``router.pem``/``router.key``: the router's certificate, subjectAltName = every ``--hosts``
  entry (DNS names and IP addresses), serverAuth;
- ``dask.pem``/``dask.key``: the certificate of a Dask cluster's scheduler, workers and batch
  clients (``atugv plan/verify --scheduler tls://…``, docs/verification.md), subjectAltName =
  every ``--hosts`` entry, serverAuth and clientAuth;
- ``<identity>.pem``/``<identity>.key`` per identity (planner, streamer, gateway, sim, monitor,
  and agentN and robotN for each powered cell N = 1..``--cells``): a client certificate whose
  common name is the identity (the router's access control binds subjects to it), clientAuth;
- ``credentials.txt``: the router's user/password dictionary, ``identity:password`` per line,
  random passwords (``secrets.token_urlsafe``);
- ``router.json5`` and ``client_<identity>.json5``: configs/zenoh/secure_router.json5 and
  secure_client.json5 with the absolute OUT_DIR, the identity, its password and the access
  rules (runtime/access_control.py, ROS 2 keys of every agent included) filled in.

Private keys and passwords are secrets: those files and the configs are mode 0600, written
atomically, never quoted in a comment; nothing here is committed (configs/zenoh/certs/ is
git-ignored). Test certificates only: a deployment should use its own CA and keep the CA key
offline. Exit 0, or 2 on bad arguments (one line naming the flag).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import re
import secrets
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
TEMPLATES = ROOT / "configs" / "zenoh"
if str(ROOT) not in sys.path:  # run from a checkout: the access rules come from the runtime package
    sys.path.insert(0, str(ROOT))


def _write_secret(path: Path, data: bytes, mode: int = 0o600) -> None:
    """Write ``data`` atomically with permissions ``mode`` (``planner.atomic``)."""
    from planner.atomic import write_bytes_atomic

    write_bytes_atomic(path, data, mode)


def _san(hosts: list[str]) -> list[Any]:
    from cryptography import x509

    out: list[Any] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


class _Authority:
    """The test CA: its key and certificate, and the certificates it signs."""

    def __init__(self, days: int) -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        self.days = days
        self.key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "atugv test CA")])
        now = dt.datetime.now(dt.timezone.utc)
        ski = x509.SubjectKeyIdentifier.from_public_key(self.key.public_key())
        self.cert = (
            x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(self.key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(ski, critical=False)
            .sign(self.key, hashes.SHA256())
        )

    def issue(self, cn: str, san: list[Any], server: bool, client: bool | None = None) -> tuple[bytes, bytes]:
        """(certificate PEM, PKCS#8 key PEM) for ``cn``: serverAuth, clientAuth (the default
        for a non-server), or both (a Dask node listens and connects)."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        key = ec.generate_private_key(ec.SECP256R1())
        now = dt.datetime.now(dt.timezone.utc)
        client = not server if client is None else client
        usage = [u for u, on in ((ExtendedKeyUsageOID.SERVER_AUTH, server), (ExtendedKeyUsageOID.CLIENT_AUTH, client)) if on]
        cert = (
            x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
            .issuer_name(self.cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=self.days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=True, key_cert_sign=False, crl_sign=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
            .add_extension(x509.SubjectAlternativeName(san), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), critical=False)
            .sign(self.key, hashes.SHA256())
        )
        return cert.public_bytes(serialization.Encoding.PEM), _key_pem(key)


def _key_pem(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def fill(template: Path, values: dict[str, str]) -> str:
    """``template`` with ``@KEY@`` replaced by ``values[KEY]`` outside comments. A placeholder
    in a comment, or one left unfilled, is an error (a secret must never land in a comment)."""
    out = []
    for n, line in enumerate(template.read_text(encoding="utf-8").splitlines(), 1):
        code, sep, comment = line.partition("//")
        if "@" in comment and any(f"@{k}@" in comment for k in values):
            raise SystemExit(f"make_test_certs: {template.name}:{n}: a placeholder in a comment: {line.strip()}")
        for key, value in values.items():
            code = code.replace(f"@{key}@", value)
        if re.search(r"@[A-Z_]+@", code):  # (values may hold '@': rmw_zenoh's @ros2_lv/** in the ACL)
            raise SystemExit(f"make_test_certs: {template.name}:{n}: unfilled placeholder: {code.strip()}")
        out.append(code + sep + comment)
    return "\n".join(out) + "\n"


def make(out: Path, hosts: list[str], cells: list[int], days: int, namespace_format: str = "robot{cell}") -> dict[str, str]:
    """Write every file into ``out``; returns identity -> password (router included)."""
    from runtime.access_control import access_control, identities

    acl = access_control(cells, namespace_format)  # checks --cells and --ros2-namespace before writing anything
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    ca = _Authority(days)
    from cryptography.hazmat.primitives import serialization

    _write_secret(out / "ca.key", _key_pem(ca.key))
    _write_secret(out / "ca.pem", ca.cert.public_bytes(serialization.Encoding.PEM), 0o644)
    cert, key = ca.issue("router", _san(hosts), server=True)
    _write_secret(out / "router.key", key)
    _write_secret(out / "router.pem", cert, 0o644)
    cert, key = ca.issue("dask", _san(hosts), server=True, client=True)  # scheduler, workers and clients of a batch
    _write_secret(out / "dask.key", key)
    _write_secret(out / "dask.pem", cert, 0o644)
    idents = identities(cells)
    for ident in idents:
        from cryptography import x509

        cert, key = ca.issue(ident, [x509.DNSName(ident)], server=False)
        _write_secret(out / f"{ident}.key", key)
        _write_secret(out / f"{ident}.pem", cert, 0o644)
    passwords = {name: secrets.token_urlsafe(18) for name in ("router", *idents)}
    _write_secret(out / "credentials.txt", "".join(f"{n}:{p}\n" for n, p in passwords.items() if n != "router").encode())
    certs = str(out.resolve())
    router = fill(TEMPLATES / "secure_router.json5",
                  {"CERTS": certs, "PASSWORD": passwords["router"], "ACCESS_CONTROL": json.dumps(acl, indent=2).replace("\n", "\n  ")})
    _write_secret(out / "router.json5", router.encode())
    for ident in idents:
        text = fill(TEMPLATES / "secure_client.json5", {"CERTS": certs, "IDENTITY": ident, "PASSWORD": passwords[ident]})
        _write_secret(out / f"client_{ident}.json5", text.encode())
    return passwords


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("out", type=Path, metavar="OUT_DIR", help="output folder (relative or absolute; created)")
    p.add_argument("--hosts", default="localhost,127.0.0.1", help="router names/addresses, comma separated (default %(default)s)")
    p.add_argument("--cells", default="4", metavar="N|IDS",
                   help="powered cells: N for 1..N, or their ids comma separated (default %(default)s)")
    p.add_argument("--ros2-namespace", default="robot{cell}", metavar="FORMAT",
                   help="ROS 2 namespace of powered cell {cell}, for its agent's rules (default %(default)s)")
    p.add_argument("--days", type=int, default=30, help="validity of the certificates in days (default %(default)s)")
    args = p.parse_args(argv)
    try:
        text = args.cells.strip()
        cells = list(range(1, int(text) + 1)) if "," not in text else [int(c) for c in text.split(",") if c.strip()]
    except ValueError:
        print(f"make_test_certs: --cells: expected N or comma-separated cell ids, got {args.cells!r}", file=sys.stderr)
        return 2
    hosts = [h for h in args.hosts.split(",") if h]
    if not hosts or args.days < 1:
        print("make_test_certs: --hosts must name at least one host and --days be >= 1", file=sys.stderr)
        return 2
    if args.out.exists() and not args.out.is_dir():
        print(f"make_test_certs: OUT_DIR {args.out}: exists and is not a folder", file=sys.stderr)
        return 2
    try:
        import cryptography  # noqa: F401
    except ModuleNotFoundError:
        print("make_test_certs: needs the Python package 'cryptography' (pip install cryptography)", file=sys.stderr)
        return 2
    from planner.errors import BadInput

    try:
        passwords = make(args.out, hosts, cells, args.days, args.ros2_namespace)
    except BadInput as exc:
        print(f"make_test_certs: {exc}", file=sys.stderr)
        return 2
    print(f"make_test_certs: wrote CA, router and {len(passwords) - 1} client certificates (cells {cells}), credentials "
          f"and configs into {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
