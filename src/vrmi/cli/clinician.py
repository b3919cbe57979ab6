"""vrmi clinician: the clinic's accounts, on the server's machine (add, list, disable, reset, TOTP)."""

from __future__ import annotations

import argparse
import sys

ACTIONS = ("add", "list", "disable", "enable", "reset", "totp")


def add_parser(sub) -> None:
    p = sub.add_parser("clinician", help="manage the clinic's clinician accounts",
                       description="Add, list, disable and reset clinicians' accounts, and set "
                                   "up their one-time codes (TOTP), in the clinic's database.")
    where = argparse.ArgumentParser(add_help=False)
    where.add_argument("--data", help="the server's data folder (default: the user's data folder)")
    where.add_argument("--database", help="postgresql://... (default: SQLite in --data)")
    where.add_argument("--master-key-file",
                       help="the master key (default: $VRMI_MASTER_KEY, else DATA/master.key)")
    password = argparse.ArgumentParser(add_help=False)
    password.add_argument("--password-stdin", action="store_true",
                          help="read the password from the first line of stdin (scripts)")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    add = actions.add_parser("add", parents=[where, password], help="add an account")
    add.add_argument("username")
    add.add_argument("--name", required=True, help='the name shown, e.g. "Dr Ada Lovelace"')
    add.add_argument("--admin", action="store_true", help="an admin: sees every patient")
    actions.add_parser("list", parents=[where], help="every account, one a line")
    for name, what in (("disable", "stop an account signing in (its sessions end)"),
                       ("enable", "let a disabled account sign in again")):
        actions.add_parser(name, parents=[where], help=what).add_argument("username")
    actions.add_parser("reset", parents=[where, password],
                       help="set a new password (the account's sessions end)").add_argument("username")
    totp = actions.add_parser("totp", parents=[where],
                              help="set up a one-time code app: prints its otpauth:// link once")
    totp.add_argument("username")
    totp.add_argument("--off", action="store_true", help="turn the one-time code off instead")


def read_password(from_stdin: bool) -> str:
    """From stdin's first line, or typed twice at the terminal (not echoed)."""
    from vrmi.errors import VrmiError

    if from_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
        if not password:
            raise VrmiError("--password-stdin: no password on stdin")
        return password
    import getpass

    password = getpass.getpass("Password: ")
    if getpass.getpass("Again: ") != password:
        raise VrmiError("the two passwords differ")
    return password


def _database(args):
    from pathlib import Path

    from vrmi.clinic.config import DEFAULT_DATA
    from vrmi.clinic.database import Database, default_url

    data = Path(args.data) if args.data else DEFAULT_DATA
    if not args.database:
        data.mkdir(mode=0o700, parents=True, exist_ok=True)
    db = Database(args.database or default_url(data))
    db.migrate()
    return db, data


def run(args) -> int:
    db, data = _database(args)
    try:
        with db.session() as s:
            print(_act(s, args, data))
    finally:
        db.dispose()
    return 0


def _act(s, args, data) -> str:
    from vrmi.clinic import accounts

    if args.action == "list":
        return _table([accounts.summary(c) for c in accounts.list_clinicians(s)])
    if args.action == "add":
        c = accounts.add_clinician(s, args.username, args.name, read_password(args.password_stdin),
                                   role="admin" if args.admin else "clinician")
        return f"clinician {c.username} added (id {c.id}, {c.role})"
    if args.action == "reset":
        c = accounts.reset_password(s, args.username, read_password(args.password_stdin), "system")
        return f"password of {c.username} reset; their sessions ended"
    if args.action in ("disable", "enable"):
        c = getattr(accounts, args.action)(s, args.username, "system")
        return f"clinician {c.username} {args.action}d"
    if args.off:
        c = accounts.disable_totp(s, args.username)
        return f"one-time codes off for {c.username}"
    from vrmi.clinic.vault import Sealer, load_master_key

    uri = accounts.enrol_totp(s, args.username, Sealer(load_master_key(args.master_key_file, data)))
    return (f"{uri}\nAdd this to the clinician's authenticator app (as text or a QR code) now: "
            "it is not shown again, and any earlier one stops working.")


def _table(rows: list[dict]) -> str:
    if not rows:
        return "no clinicians yet: vrmi clinician add USERNAME --name NAME --admin"
    head = ("username", "name", "role", "disabled", "totp", "created")
    cells = [(r["username"], r["display_name"], r["role"], "yes" if r["disabled"] else "no",
              "on" if r["totp"] else "off", r["created_at"]) for r in rows]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *cells)]
    return "\n".join("  ".join(str(x).ljust(w) for x, w in zip(line, widths)).rstrip()
                     for line in (head, *cells))
