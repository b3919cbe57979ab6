"""`vrmi clinician` end to end, through the real command, on both backends."""

from __future__ import annotations

import secrets
import subprocess
import sys

import pyotp
import pytest

from vrmi.clinic import accounts
from vrmi.clinic.database import Database
from vrmi.clinic.vault import Sealer

PASSWORD = "plum orchard lantern 42"


@pytest.fixture
def clinic(database_url, tmp_path):
    """The command's options for a fresh, unmigrated database, and its master key."""
    key = secrets.token_bytes(32)
    (tmp_path / "key").write_text(key.hex())
    options = ["--data", str(tmp_path / "data"), "--database", database_url,
               "--master-key-file", str(tmp_path / "key")]
    return options, Sealer(key), database_url


def vrmi(*args: str, stdin: str = "") -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vrmi.cli", "clinician", *args], input=stdin,
                          capture_output=True, text=True, timeout=120)


def test_add_list_totp_reset_and_disable(clinic):
    options, sealer, url = clinic
    r = vrmi("add", "ada", "--name", "Dr Ada Lovelace", "--admin", "--password-stdin", *options,
             stdin=PASSWORD + "\n")
    assert (r.returncode, r.stdout) == (0, "clinician ada added (id 1, admin)\n"), r.stderr
    r = vrmi("add", "ada", "--name", "Dr Ada", "--password-stdin", *options, stdin="tiny\n")
    assert r.returncode == 2 and r.stderr.startswith("vrmi clinician: error: the password is too short")
    r = vrmi("totp", "ada", *options)
    uri = r.stdout.splitlines()[0]
    assert r.returncode == 0 and uri.startswith("otpauth://totp/vrmi:ada?"), r.stderr
    r = vrmi("list", *options)
    head, row = r.stdout.splitlines()
    assert head.split() == ["username", "name", "role", "disabled", "totp", "created"]
    assert row.split()[:7] == ["ada", "Dr", "Ada", "Lovelace", "admin", "no", "on"]

    db = Database(url)  # what the command stored signs in: the TOTP secret sealed with --master-key-file
    try:
        with db.session() as s:
            secret, c = accounts.sign_in(s, "ada", PASSWORD, pyotp.parse_uri(uri).now(), "::1", sealer)
        r = vrmi("reset", "ada", "--password-stdin", *options, stdin="quiet harbour spindle 7\n")
        assert r.stdout == "password of ada reset; their sessions ended\n", r.stderr
        with db.session() as s, pytest.raises(accounts.SessionExpired):
            accounts.check_session(s, secret, 900)
        r = vrmi("disable", "ada", *options)
        assert r.stdout == "clinician ada disabled\n", r.stderr
        with db.session() as s:
            assert accounts.list_clinicians(s)[0].disabled
    finally:
        db.dispose()
    r = vrmi("disable", "nobody", *options)
    assert (r.returncode, r.stderr) == (2, "vrmi clinician: error: no clinician 'nobody'\n")
