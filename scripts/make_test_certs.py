#!/usr/bin/env python3
"""Make the files of the secure Zenoh configuration (docs/runtime.md, "Secure configuration").

    python scripts/make_test_certs.py OUT_DIR [--hosts localhost,127.0.0.1] [--days 30]
                                              [--identities planner,streamer,...]

writes into OUT_DIR (created, mode 0700):

- ``ca.pem``/``ca.key``: a test certificate authority (EC P-256, ``openssl``);
- ``router.pem``/``router.key``: the router's certificate, subjectAltName = every ``--hosts``
  entry (DNS names and IP addresses), serverAuth;
- ``<identity>.pem``/``<identity>.key`` per identity: a client certificate whose common name is
  the identity (the router's access control binds subjects to it), clientAuth;
- ``credentials.txt``: the router's user/password dictionary, ``identity:password`` per line,
  random passwords (``secrets.token_urlsafe``);
- ``router.json5`` and ``client_<identity>.json5``: configs/zenoh/secure_router.json5 and
  secure_client.json5 with ``@CERTS@`` (absolute OUT_DIR), ``@IDENTITY@`` and ``@PASSWORD@``
  filled in.

Private keys and passwords are secrets: files are mode 0600, nothing here is committed
(configs/zenoh/certs/ is git-ignored). Test certificates only: a deployment should use its own
CA and keep the CA key offline. Exit 0, or 2 on bad arguments / openssl missing.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEMPLATES = ROOT / "configs" / "zenoh"
IDENTITIES = ("planner", "streamer", "gateway", "sim", "monitor", "agent1", "agent2", "agent3", "agent4")
EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


def _openssl(*args: str, cwd: Path) -> None:
    proc = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"make_test_certs: openssl {args[0]} failed: {proc.stderr.strip()}")


def _san(hosts: list[str]) -> str:
    out = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            out.append(f"IP:{h}")
        except ValueError:
            out.append(f"DNS:{h}")
    return ",".join(out)


def _sign(out: Path, name: str, cn: str, ext: str, days: int) -> None:
    """``name``.key/.pem: a key and a certificate for ``cn`` signed by the CA in ``out``."""
    with tempfile.TemporaryDirectory(dir=out) as tmp:
        t = Path(tmp)
        (t / "ext.cnf").write_text(ext + "\n")
        _openssl("req", "-new", *EC, "-keyout", str(out / f"{name}.key"), "-out", str(t / "req.csr"),
                 "-subj", f"/CN={cn}", cwd=out)
        _openssl("x509", "-req", "-in", str(t / "req.csr"), "-CA", "ca.pem", "-CAkey", "ca.key",
                 "-set_serial", str(secrets.randbits(63)), "-days", str(days), "-extfile", str(t / "ext.cnf"),
                 "-out", str(out / f"{name}.pem"), cwd=out)
    os.chmod(out / f"{name}.key", 0o600)


def _fill(template: Path, dest: Path, values: dict[str, str]) -> None:
    text = template.read_text(encoding="utf-8")
    for key, value in values.items():
        text = text.replace(f"@{key}@", value)
    if "@" in "".join(line.split("//")[0] for line in text.splitlines() if "@" in line):
        unfilled = [line.strip() for line in text.splitlines() if "@" in line.split("//")[0]]
        raise SystemExit(f"make_test_certs: unfilled placeholder in {template.name}: {unfilled[0]}")
    tmp = dest.with_name(f".{dest.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.chmod(tmp, 0o600)
    os.replace(tmp, dest)


def make(out: Path, hosts: list[str], identities: list[str], days: int) -> dict[str, str]:
    """Write every file into ``out``; returns identity -> password (router included)."""
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    _openssl("req", "-x509", "-new", *EC, "-keyout", "ca.key", "-out", "ca.pem", "-days", str(days),
             "-subj", "/CN=atugv test CA", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=out)
    os.chmod(out / "ca.key", 0o600)
    _sign(out, "router", "router",
          f"basicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\nsubjectAltName={_san(hosts)}", days)
    for ident in identities:
        _sign(out, ident, ident, f"basicConstraints=CA:FALSE\nextendedKeyUsage=clientAuth\nsubjectAltName=DNS:{ident}", days)
    passwords = {name: secrets.token_urlsafe(18) for name in ("router", *identities)}
    cred = out / "credentials.txt"
    tmp = cred.with_name(".credentials.txt.tmp")
    tmp.write_text("".join(f"{n}:{p}\n" for n, p in passwords.items() if n != "router"), encoding="utf-8")
    os.chmod(tmp, 0o600)
    os.replace(tmp, cred)
    certs = str(out.resolve())
    _fill(TEMPLATES / "secure_router.json5", out / "router.json5", {"CERTS": certs, "PASSWORD": passwords["router"]})
    for ident in identities:
        _fill(TEMPLATES / "secure_client.json5", out / f"client_{ident}.json5",
              {"CERTS": certs, "IDENTITY": ident, "PASSWORD": passwords[ident]})
    return passwords


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, metavar="OUT_DIR")
    p.add_argument("--hosts", default="localhost,127.0.0.1", help="router names/addresses (comma separated)")
    p.add_argument("--identities", default=",".join(IDENTITIES), help="client identities (comma separated)")
    p.add_argument("--days", type=int, default=30, help="validity of the certificates (days)")
    args = p.parse_args(argv)
    if shutil.which("openssl") is None:
        print("make_test_certs: openssl not found on PATH", file=sys.stderr)
        return 2
    idents = [i for i in args.identities.split(",") if i]
    bad = [i for i in idents if not i.isidentifier() or i == "router"]
    if bad or not idents:
        print(f"make_test_certs: --identities: bad identity {bad[0] if bad else '(none)'!r}", file=sys.stderr)
        return 2
    hosts = [h for h in args.hosts.split(",") if h]
    if not hosts or args.days < 1:
        print("make_test_certs: --hosts must name at least one host and --days be >= 1", file=sys.stderr)
        return 2
    make(args.out, hosts, idents, args.days)
    print(f"make_test_certs: wrote CA, router and {len(idents)} client certificates, credentials and configs "
          f"into {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
