"""vrmi audit verify and export, through the command's entry point, on both backends."""

from __future__ import annotations

import json
import os
import secrets
import stat
from datetime import date

import sqlalchemy as sa

from vrmi.cli import main
from vrmi.clinic import visits
from vrmi.clinic.schema import AuditEvent, Clinician
from vrmi.clinic.vault import Sealer


def _patient(database, key: bytes) -> str:
    with database.session() as s:
        doctor = Clinician(username="doctor", display_name="Dr Who", password_hash="-")
        s.add(doctor)
        s.flush()
        p = visits.create_patient(s, Sealer(key), doctor, name="Ada Lovelace",
                                  birth_date=date(1815, 12, 10))
        visits.create_visit(s, doctor, p.id, address="10.0.0.1")
    return p.id


def test_verify_counts_the_events_and_names_a_tampered_one(database, database_url, capsys, tmp_path):
    _patient(database, secrets.token_bytes(32))
    assert main(["audit", "verify", "--database", database_url, "--data", str(tmp_path)]) == 0
    assert capsys.readouterr().out.strip() == "2 events checked: the chain holds"
    with database.session() as s:
        s.execute(sa.update(AuditEvent).where(AuditEvent.seq == 2).values(address="10.6.6.6"))
    assert main(["audit", "verify", "--database", database_url]) == 1
    err = capsys.readouterr().err
    assert "broken at event 2: its fields were changed after it was recorded" in err
    assert "(1 events before it hold)" in err


def test_export_writes_the_patients_events_0600_and_opens_names_with_the_key(
        database, database_url, capsys, tmp_path):
    key = secrets.token_bytes(32)
    patient = _patient(database, key)
    key_file = tmp_path / "key"
    key_file.write_text(key.hex())
    out = tmp_path / "export.json"
    assert main(["audit", "export", "--patient", patient, "--out", str(out), "--database", database_url,
                 "--data", str(tmp_path), "--master-key-file", str(key_file)]) == 0
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o600
    found = json.loads(out.read_text())
    assert [e["action"] for e in found["events"]] == ["create_patient", "create_visit"]
    assert (found["patient"]["name"], found["patient"]["birth_date"]) == ("Ada Lovelace", "1815-12-10")
    assert found["people"]["clinician:1"]["display_name"] == "Dr Who"
    # Without a key nothing is opened, and none is made that would open nothing.
    assert main(["audit", "export", "--patient", patient, "--database", database_url,
                 "--data", str(tmp_path / "keyless")]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert "name" not in shown["patient"] and not (tmp_path / "keyless" / "master.key").exists()
    # The export itself is audited, and the chain still holds.
    assert [e["action"] for e in shown["events"]][-1] == "export_patient"
    assert main(["audit", "verify", "--database", database_url]) == 0


def test_bad_input_is_one_line(database_url, capsys, tmp_path):
    assert main(["audit", "verify", "--data", str(tmp_path / "none")]) == 2
    assert "no clinic database there" in capsys.readouterr().err
    assert main(["audit", "export", "--patient", "P-0000000000000000", "--database", database_url]) == 2
    assert "no such patient" in capsys.readouterr().err
