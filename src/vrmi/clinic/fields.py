"""The sealed fields' contexts (`vault.Sealer`): each binds a sealed value to its column, so a
value copied into another column does not open there."""

from __future__ import annotations

PATIENT_NAME = "patients.name"
PATIENT_BIRTH_DATE = "patients.birth_date"
NOTE_BODY = "notes.body"
