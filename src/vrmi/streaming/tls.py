"""TLS for every path: a self-signed certificate for local use, or the deployment's own.

The certificate's SHA-256 fingerprint travels in invitation links, so a
patient's client can pin a self-signed server without a certificate authority.
"""

from __future__ import annotations

import datetime
import hashlib
import ipaddress
import os
import socket
import ssl
from pathlib import Path

from vrmi.errors import VrmiError


def config_dir() -> Path:
    """$VRMI_CONFIG_DIR, else the platform's user config folder."""
    import platformdirs

    return Path(os.environ.get("VRMI_CONFIG_DIR") or platformdirs.user_config_dir("vrmi"))


def ensure_self_signed(folder: Path | None = None, hosts: tuple[str, ...] = ()) -> tuple[Path, Path]:
    """(cert, key) paths under folder (default config_dir()/tls), made on first use, and made
    anew when the one kept there is a CA certificate (older vrmi made those) or does not name
    every one of hosts."""
    folder = folder or config_dir() / "tls"
    cert, key = folder / "cert.pem", folder / "key.pem"
    if cert.exists() and key.exists() and _fits(cert, hosts):
        return cert, key
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    private = ec.generate_private_key(ec.SECP256R1())
    names = {"localhost", socket.gethostname(), *hosts}
    alt: list[x509.GeneralName] = []
    for n in sorted(names):
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            alt.append(x509.DNSName(n))
    alt += [x509.IPAddress(ipaddress.ip_address(a)) for a in ("127.0.0.1", "::1") if a not in names]
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "vrmi local server")])
    now = datetime.datetime.now(datetime.UTC)
    certificate = (
        x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
        .public_key(private.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=825))
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        # A server's certificate, not an authority: trusting it (by pin or as a CA file)
        # lets it vouch for this server and for no other certificate.
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=True,
                                     content_commitment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=False, crl_sign=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(private, hashes.SHA256())
    )
    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    # Key first, owner-only, written whole before the cert marks the pair complete.
    fd = os.open(key.with_suffix(".tmp"), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                      serialization.NoEncryption()))
    key.with_suffix(".tmp").replace(key)
    cert.with_suffix(".tmp").write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
    cert.with_suffix(".tmp").replace(cert)
    return cert, key


def _fits(cert: Path, hosts: tuple[str, ...]) -> bool:
    from cryptography import x509

    try:
        parsed = x509.load_pem_x509_certificate(cert.read_bytes())
        is_ca = parsed.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        alt = parsed.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except (ValueError, x509.ExtensionNotFound):
        return False
    named = {str(n) for n in alt.get_values_for_type(x509.IPAddress)}
    named |= set(alt.get_values_for_type(x509.DNSName))
    return not is_ca and all(_canonical(h) in named for h in hosts)


def _canonical(host: str) -> str:
    try:
        return str(ipaddress.ip_address(host))
    except ValueError:
        return host


def fingerprint(cert_path: Path) -> str:
    """SHA-256 of the certificate's DER, hex."""
    try:
        der = ssl.PEM_cert_to_DER_cert(Path(cert_path).read_text())
    except (OSError, ValueError) as e:
        raise VrmiError(f"{cert_path}: not a PEM certificate ({e})") from e
    return hashlib.sha256(der).hexdigest()


def server_context(cert: Path, key: Path) -> ssl.SSLContext:
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(str(cert), str(key))
    except (OSError, ssl.SSLError) as e:
        raise VrmiError(f"{cert} / {key}: cannot load the certificate and key ({e})") from e
    return ctx
