"""Certificates for tests: a throwaway certificate authority and a server certificate it
issues, as an operator brings with --cert/--key (a clinic's CA, Let's Encrypt)."""

from __future__ import annotations

import datetime
import ipaddress
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID


def certificate(subject_key, issuer_key, name: str, ca: bool, hosts: tuple[str, ...] = (),
                issuer: str | None = None) -> x509.Certificate:
    """subject_key's certificate for name, signed by issuer_key (itself when issuer is None);
    hosts: its subjectAltName, IP addresses and DNS names alike."""
    now = datetime.datetime.now(datetime.UTC)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    signer = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, issuer)]) if issuer else subject
    builder = (x509.CertificateBuilder().subject_name(subject).issuer_name(signer)
               .public_key(subject_key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5))
               .not_valid_after(now + datetime.timedelta(days=30))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if hosts:
        builder = builder.add_extension(x509.SubjectAlternativeName([_general_name(h) for h in hosts]),
                                        critical=False)
    return builder.sign(issuer_key, hashes.SHA256())


def issue(folder: Path, hosts: tuple[str, ...]) -> tuple[Path, Path, Path]:
    """(the CA's certificate, a server certificate it issued for hosts, that one's key), PEM
    files in folder."""
    ca_key, server_key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca = certificate(ca_key, ca_key, "Clinic CA", ca=True)
    server = certificate(server_key, ca_key, hosts[0], ca=False, hosts=hosts, issuer="Clinic CA")
    paths = folder / "ca.pem", folder / "server.pem", folder / "server.key"
    paths[0].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths[1].write_bytes(server.public_bytes(serialization.Encoding.PEM))
    paths[2].write_bytes(server_key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
    return paths


def _general_name(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)
