"""Transport (#14, item 7): the self-signed certificate for local use is a server's
certificate, not an authority's, and names the hosts; `vrmi serve` prints the fingerprint of
the certificate it serves, its own or the operator's; every HTTPS answer carries HSTS."""

from __future__ import annotations

import hashlib
import ipaddress
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID

import vrmi
from services import certificates, vrmi_serve
from vrmi.streaming.tls import ensure_self_signed, fingerprint

HSTS = "max-age=31536000"


def load(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_the_self_signed_certificate_is_a_servers_and_names_the_hosts(tmp_path):
    cert, _ = ensure_self_signed(tmp_path, hosts=("clinic.example", "192.0.2.7", "2001:db8::7"))
    ext = load(cert).extensions
    constraints = ext.get_extension_for_class(x509.BasicConstraints)
    assert constraints.critical and constraints.value.ca is False
    usage = ext.get_extension_for_class(x509.KeyUsage).value
    assert usage.digital_signature and usage.key_encipherment
    assert not usage.key_cert_sign and not usage.crl_sign
    assert list(ext.get_extension_for_class(x509.ExtendedKeyUsage).value) == [
        ExtendedKeyUsageOID.SERVER_AUTH]
    alt = ext.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"clinic.example", "localhost"} <= set(alt.get_values_for_type(x509.DNSName))
    assert {ipaddress.ip_address(a) for a in ("192.0.2.7", "2001:db8::7", "127.0.0.1", "::1")} <= set(
        alt.get_values_for_type(x509.IPAddress))


def test_a_kept_certificate_is_reused_while_it_fits_and_made_anew_when_not(tmp_path):
    cert, key = ensure_self_signed(tmp_path, hosts=("clinic.example",))
    first = fingerprint(cert)
    assert fingerprint(ensure_self_signed(tmp_path, hosts=("clinic.example",))[0]) == first
    assert fingerprint(ensure_self_signed(tmp_path)[0]) == first
    # A host it does not name: a new certificate that names it.
    cert, _ = ensure_self_signed(tmp_path, hosts=("other.example",))
    assert fingerprint(cert) != first
    alt = load(cert).extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "other.example" in alt.get_values_for_type(x509.DNSName)
    # A CA certificate that older vrmi made: replaced by a server's certificate.
    private = serialization.load_pem_private_key(key.read_bytes(), None)
    cert.write_bytes(certificates.certificate(private, private, "vrmi local server", ca=True,
                                              hosts=("other.example",)).public_bytes(serialization.Encoding.PEM))
    before = fingerprint(cert)
    cert, _ = ensure_self_signed(tmp_path, hosts=("other.example",))
    assert fingerprint(cert) != before
    assert load(cert).extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False


@pytest.mark.parametrize("own", [False, True], ids=["self-signed", "operator's certificate"])
def test_serve_prints_the_served_certificates_fingerprint_and_sends_hsts(tmp_path, own):
    args: list[str] = []
    if own:
        _, cert, key = certificates.issue(tmp_path, ("clinic.example",))
        args = ["--cert", str(cert), "--key", str(key)]
    # The vrmi this test imports, wherever the server's working folder is.
    source = {"PYTHONPATH": str(Path(vrmi.__file__).resolve().parents[1])}
    served = vrmi_serve.start(sys.executable, tmp_path, *args, env=source)
    try:
        for path in ("/api/health", "/"):
            status, headers, _, der = vrmi_serve.get(served.port, path)
            assert status == 200, path
            assert headers["Strict-Transport-Security"] == HSTS, path
            assert hashlib.sha256(der).hexdigest() == served.fingerprint, path
        if own:
            assert served.fingerprint == fingerprint(cert)
        # An error answer too: a browser must not learn plain HTTP from a 404.
        status, headers, _, _ = vrmi_serve.get(served.port, "/no/such/page")
        assert status == 404 and headers["Strict-Transport-Security"] == HSTS
    finally:
        served.stop()
