#!/usr/bin/env python3
"""Throwaway TLS material for the secure Zenoh configs (``configs/zenoh/secure/``).

Writes, into DIR (default ``certs``)::

    ca.pem                      the test CA (self-signed, 1 day)
    controller.pem / .key       CN "spray-hil-controller", SAN IP 127.0.0.1 + DNS localhost
    telemetry.pem / .key        CN "spray-hil-telemetry" (a telemetry viewer)
    stranger.pem / .key         CN "spray-hil-stranger", signed by the CA but in no ACL role
    rogue-ca.pem, rogue.pem/.key  CN "spray-hil-telemetry" signed by ANOTHER CA (must be refused)

FOR TESTS AND LOOPBACK TRIALS ONLY: the keys are unencrypted and short-lived.
A robot gets certificates from its fleet's CA. Needs the ``cryptography``
package (``pip install cryptography``; it is in the project's test extras).

Usage: ``python tools/make_test_certs.py [DIR] [--days N]``
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import sys
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CONTROLLER_CN = "spray-hil-controller"
TELEMETRY_CN = "spray-hil-telemetry"
STRANGER_CN = "spray-hil-stranger"


@dataclass(frozen=True)
class Issued:
    cert: x509.Certificate
    key: ec.EllipticCurvePrivateKey


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "spray-hil test"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def make_ca(cn: str, days: int) -> Issued:
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return Issued(cert, key)


def issue(ca: Issued, cn: str, days: int) -> Issued:
    """A leaf usable as TLS server and client (a Zenoh peer may listen and connect)."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    san = x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                       x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca.cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(san, critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()),
                           critical=False)
            .sign(ca.key, hashes.SHA256()))
    return Issued(cert, key)


def _write(directory: Path, stem: str, item: Issued, with_key: bool = True) -> None:
    (directory / f"{stem}.pem").write_bytes(item.cert.public_bytes(serialization.Encoding.PEM))
    if with_key:
        key = directory / f"{stem}.key"
        key.write_bytes(item.key.private_bytes(serialization.Encoding.PEM,
                                               serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
        key.chmod(0o600)


def make_test_certs(directory: Path, days: int = 1) -> dict[str, Path]:
    """Write the set described in the module docstring; returns name -> path."""
    directory.mkdir(parents=True, exist_ok=True)
    ca = make_ca("spray-hil test CA", days)
    rogue_ca = make_ca("spray-hil rogue CA", days)
    _write(directory, "ca", ca, with_key=False)
    _write(directory, "rogue-ca", rogue_ca, with_key=False)
    for stem, issuer, cn in (("controller", ca, CONTROLLER_CN), ("telemetry", ca, TELEMETRY_CN),
                             ("stranger", ca, STRANGER_CN), ("rogue", rogue_ca, TELEMETRY_CN)):
        _write(directory, stem, issue(issuer, cn, days))
    return {p.name: p for p in sorted(directory.iterdir())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dir", nargs="?", default="certs", type=Path)
    p.add_argument("--days", type=int, default=1, help="validity (default 1 day)")
    args = p.parse_args(argv)
    if not 1 <= args.days <= 365:
        print(f"make_test_certs: --days must be 1..365, got {args.days}", file=sys.stderr)
        return 2
    for name in make_test_certs(args.dir, args.days):
        print(args.dir / name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
