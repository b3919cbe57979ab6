"""vrmi audit: check the clinic's audit trail, or export what it holds about one patient."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def add_parser(sub) -> None:
    from vrmi.clinic.config import DATA_ENV

    p = sub.add_parser("audit", help="check the clinic's audit trail, or export a patient's",
                       description="Check that no event of the clinic's audit trail was changed, "
                                   "removed or inserted afterwards, or write what a disclosure "
                                   "request needs about one patient.")
    verbs = p.add_subparsers(dest="verb", required=True, metavar="VERB")
    verify = verbs.add_parser("verify", help="check the whole hash chain (exit 1 when broken)")
    export = verbs.add_parser("export", help="a patient's audit events, visits and recordings, JSON")
    export.add_argument("--patient", required=True, metavar="ID", help="the patient's id (P-...)")
    export.add_argument("--out", metavar="FILE", help="write it there (0600), not to stdout")
    export.add_argument("--master-key-file", metavar="FILE",
                        help="the server's master key, to include the patient's name and birth "
                             "date; default $VRMI_MASTER_KEY, else DATA/master.key")
    for q in (verify, export):
        q.add_argument("--data", metavar="DIR", help="the server's data folder (default "
                                                     f"${DATA_ENV}, else the user's data folder)")
        q.add_argument("--database", metavar="URL",
                       help="sqlite:///PATH or postgresql://...; default DATA/clinic.db")


def run(args) -> int:
    from vrmi.clinic import audit
    from vrmi.clinic.config import data_dir_default
    from vrmi.clinic.database import Database, default_url

    data = Path(args.data) if args.data else data_dir_default()
    if args.database is None and not (data / "clinic.db").is_file():
        from vrmi.errors import VrmiError

        raise VrmiError(f"--data {data}: no clinic database there (clinic.db)")
    db = Database(args.database or default_url(data))
    try:
        db.migrate()
        with db.session() as s:
            if args.verb == "verify":
                return _report(audit.verify(s))
            found = audit.export_patient(s, args.patient, _sealer(args, data))
            audit.record(s, "system", "export_patient", patient_id=args.patient,
                         detail={"via": "vrmi audit export"})
    finally:
        db.dispose()
    _write(json.dumps(found, indent=2, ensure_ascii=False) + "\n", args.out)
    return 0


def _report(verdict) -> int:
    if verdict.broken_at is None:
        print(f"{verdict.events} events checked: the chain holds")
        return 0
    print(f"audit chain broken at event {verdict.broken_at}: {verdict.reason} "
          f"({verdict.events} events before it hold)", file=sys.stderr)
    return 1


def _sealer(args, data: Path):
    """The server's field sealer, or None where no master key was ever made (the export
    then leaves the name out, rather than make a key that opens nothing)."""
    from vrmi.clinic.vault import KEY_ENV, Sealer, load_master_key

    if args.master_key_file is None and KEY_ENV not in os.environ and not (data / "master.key").exists():
        return None
    return Sealer(load_master_key(args.master_key_file, data))


def _write(text: str, out: str | None) -> None:
    if out is None:
        sys.stdout.write(text)
        return
    from vrmi.files import write_atomic

    # write_atomic creates with 0666 less the umask: a mask of 077 leaves it 0600.
    mask = os.umask(0o077)
    try:
        write_atomic(out, text.encode())
    finally:
        os.umask(mask)
    print(f"wrote {out}", file=sys.stderr)
