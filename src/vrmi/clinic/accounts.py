"""Clinicians' accounts: passwords (argon2id), the optional TOTP factor, web sessions.

Plain functions over the caller's SQLAlchemy session; the API's routes and `vrmi clinician`
sit on top. A refused sign-in looks the same whatever the cause (no such account, a wrong
password, a disabled account, a wrong or replayed one-time code): one answer, and the same
argon2 work, so neither the answer nor its timing tells an account exists. Failures are
throttled per account and per address before any password is checked. Only hashes of the
session secrets are stored; the TOTP secret is sealed.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import math
import re
import secrets
import statistics
import time
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import TYPE_CHECKING, Any

import pyotp
import sqlalchemy as sa
from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy.orm import Session

from vrmi.clinic import audit
from vrmi.clinic.schema import ROLES, Clinician, SignInFailure, WebSession, utcnow
from vrmi.clinic.vault import Sealer
from vrmi.errors import VrmiError

if TYPE_CHECKING:
    from vrmi.clinic.database import Database

MIN_PASSWORD = 12
MAX_PASSWORD = 1024
TOTP_CONTEXT = "clinicians.totp"
TOTP_ISSUER = "vrmi"
SIGNIN_REFUSED = "wrong username or password, or wrong one-time code"
SESSION_ENDED = "not signed in, or signed out after being idle: sign in again"
TOUCH_S = 5.0  # last_seen_at is written at most this often (a fraction of idle_s when shorter)

# The session cookie's name (its attributes: api.ClinicianApi.signin). No max_age: a
# browser-session cookie; the idle time is enforced here, on the server.
COOKIE_NAME = "vrmi_session"

_USERNAME = re.compile(r"[a-z0-9][a-z0-9._@+-]{0,63}")
# argon2-cffi's defaults: argon2id, t=3, m=64 MiB, p=4. A hash made with other parameters
# is replaced at the next right sign-in.
_hasher = PasswordHasher()
# What an unknown username's password is checked against: the same work as a real account.
_DUMMY_HASH = _hasher.hash(secrets.token_urlsafe(16))


class AccountError(VrmiError):
    """status: the HTTP answer it means (400 bad input, 404 no such account, 409 taken)."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


class SignInError(AccountError):
    """401 refused, or 429 throttled (retry_after_s: when to try again)."""

    def __init__(self, message: str, status: int = 401, retry_after_s: int | None = None) -> None:
        super().__init__(message, status)
        self.retry_after_s = retry_after_s


class SessionExpired(AccountError):
    """401: no such session, signed out, idle too long, or its clinician disabled."""

    def __init__(self) -> None:
        super().__init__(SESSION_ENDED, 401)


@dataclass(frozen=True)
class Throttle:
    """Failed sign-ins allowed within window_s, per username typed and per client address."""

    per_account: int = 5
    per_address: int = 20
    window_s: float = 15 * 60.0


THROTTLE = Throttle()


def _aware(at: datetime) -> datetime:
    # SQLite hands times back without their zone; they were stored as UTC.
    return at.replace(tzinfo=UTC) if at.tzinfo is None else at


def _normal(username: str) -> str:
    return username.strip().lower()


def _actor(c: Clinician | None) -> str:
    return f"clinician:{c.id}" if c is not None else "anonymous"


def check_username(username: str) -> str:
    """The username as stored (lower case), or AccountError saying what is wrong with it."""
    name = _normal(username)
    if not _USERNAME.fullmatch(name):
        raise AccountError(f"username {username!r}: use 1 to 64 letters, digits and . _ @ + -, "
                           "starting with a letter or digit")
    return name


def check_password(password: str, username: str) -> None:
    """The minimum policy: long enough, not absurdly long, not the username in disguise."""
    if len(password) < MIN_PASSWORD:
        raise AccountError(f"the password is too short: use at least {MIN_PASSWORD} characters "
                           "(a few unrelated words make a good one)")
    if len(password) > MAX_PASSWORD:
        raise AccountError(f"the password is too long: at most {MAX_PASSWORD} characters")
    if _normal(username) in password.lower():
        raise AccountError("the password must not contain the username")


def _find(s: Session, username: str) -> Clinician:
    c = s.scalar(sa.select(Clinician).where(Clinician.username == _normal(username)))
    if c is None:
        raise AccountError(f"no clinician {username!r}", 404)
    return c


def add_clinician(s: Session, username: str, display_name: str, password: str,
                  role: str = "clinician", actor: str = "system") -> Clinician:
    """A new account. actor: who adds it, as audit.record names actors."""
    name = check_username(username)
    display_name = display_name.strip()
    if not 1 <= len(display_name) <= 128:
        raise AccountError("the display name must have 1 to 128 characters")
    if role not in ROLES:
        raise AccountError(f"role {role!r}: one of {', '.join(ROLES)}")
    check_password(password, name)
    if s.scalar(sa.select(Clinician.id).where(Clinician.username == name)) is not None:
        raise AccountError(f"username {name!r} is taken", 409)
    c = Clinician(username=name, display_name=display_name, role=role,
                  password_hash=_hasher.hash(password))
    s.add(c)
    s.flush()
    audit.record(s, actor, "clinician_add", detail={"clinician": c.id, "role": role})
    return c


def list_clinicians(s: Session) -> list[Clinician]:
    return list(s.scalars(sa.select(Clinician).order_by(Clinician.username)))


def summary(c: Clinician) -> dict[str, Any]:
    """What may be shown of an account (never its hashes or sealed secret)."""
    return {"id": c.id, "username": c.username, "display_name": c.display_name, "role": c.role,
            "disabled": c.disabled, "totp": c.totp_sealed is not None,
            "created_at": _aware(c.created_at).isoformat(timespec="seconds")}


def disable(s: Session, username: str, actor: str) -> Clinician:
    """The account can no longer sign in, and its open sessions end now."""
    c = _find(s, username)
    c.disabled = True
    end_sessions(s, c.id)
    audit.record(s, actor, "clinician_disable", detail={"clinician": c.id})
    return c


def enable(s: Session, username: str, actor: str) -> Clinician:
    c = _find(s, username)
    c.disabled = False
    audit.record(s, actor, "clinician_enable", detail={"clinician": c.id})
    return c


def reset_password(s: Session, username: str, new_password: str, actor: str) -> Clinician:
    """A new password; the account's sessions end and its failed sign-ins are forgotten."""
    c = _find(s, username)
    check_password(new_password, c.username)
    c.password_hash = _hasher.hash(new_password)
    c.password_changed_at = utcnow()
    end_sessions(s, c.id)
    s.execute(sa.delete(SignInFailure).where(SignInFailure.username == _account_key(c.username)))
    audit.record(s, actor, "password_reset", detail={"clinician": c.id})
    return c


def enrol_totp(s: Session, username: str, sealer: Sealer, actor: str = "system") -> str:
    """A new TOTP secret for the account (replacing any earlier one) -> its otpauth:// URI,
    to show once as a QR code or text: only the sealed secret is kept."""
    c = _find(s, username)
    secret = pyotp.random_base32()
    c.totp_sealed = sealer.seal(secret.encode(), TOTP_CONTEXT)
    c.totp_last_step = None
    audit.record(s, actor, "totp_enrol", detail={"clinician": c.id})
    return pyotp.TOTP(secret).provisioning_uri(name=c.username, issuer_name=TOTP_ISSUER)


def disable_totp(s: Session, username: str, actor: str = "system") -> Clinician:
    c = _find(s, username)
    c.totp_sealed = None
    c.totp_last_step = None
    audit.record(s, actor, "totp_disable", detail={"clinician": c.id})
    return c


def _account_key(username: str) -> str:
    # What the throttle counts a username typed by: a hash, so a password typed into the
    # username field is not kept in the clear (and the rows go after the throttle's window).
    return hashlib.sha256(b"vrmi signin\0" + _normal(username).encode()).hexdigest()


def _verify(password_hash: str, password: str) -> bool:
    try:
        return _hasher.verify(password_hash, password)
    except (VerificationError, InvalidHashError):
        return False


def _use_totp(s: Session, c: Clinician, code: str | None, sealer: Sealer) -> bool:
    """The code of the current 30 s step or its neighbours (clock drift), used once: the
    step is claimed by a conditional update, so two requests cannot both spend it."""
    assert c.totp_sealed is not None
    code = (code or "").replace(" ", "")
    totp = pyotp.TOTP(sealer.open(c.totp_sealed, TOTP_CONTEXT).decode())
    now = totp.timecode(datetime.now(UTC))
    step = next((st for st in (now - 1, now, now + 1)
                 if hmac.compare_digest(totp.generate_otp(st).encode(), code.encode())), None)
    if step is None:
        return False
    claimed = s.execute(sa.update(Clinician).where(
        Clinician.id == c.id,
        sa.or_(Clinician.totp_last_step.is_(None), Clinician.totp_last_step < step))
        .values(totp_last_step=step).execution_options(synchronize_session=False))
    if claimed.rowcount != 1:  # type: ignore[attr-defined]
        return False
    c.totp_last_step = step
    return True


def _refusal(s: Session, c: Clinician | None, password: str, code: str | None,
             sealer: Sealer) -> str | None:
    """Why these credentials do not sign in (for the audit trail only), or None. The
    password is checked in every case, against a dummy hash when there is no account."""
    if c is None:
        _verify(_DUMMY_HASH, password)
        return "unknown account"
    if not _verify(c.password_hash, password):
        return "password"
    if c.disabled:
        return "disabled"
    if c.totp_sealed is not None and not _use_totp(s, c, code, sealer):
        return "one-time code"
    if _hasher.check_needs_rehash(c.password_hash):
        c.password_hash = _hasher.hash(password)
    return None


def _throttled(s: Session, key: str, address: str, t: Throttle) -> tuple[str, float] | None:
    """(which limit, seconds until it lifts) when the account or the address has had its
    failures within the window."""
    now = utcnow()
    since = now - timedelta(seconds=t.window_s)
    for which, column, value, limit in (("account", SignInFailure.username, key, t.per_account),
                                        ("address", SignInFailure.address, address, t.per_address)):
        times = s.scalars(sa.select(SignInFailure.at).where(column == value, SignInFailure.at > since)
                          .order_by(SignInFailure.at.desc()).limit(limit)).all()
        if len(times) >= limit:
            # Once the limit-th newest failure leaves the window, one more attempt is allowed.
            return which, (_aware(times[-1]) + timedelta(seconds=t.window_s) - now).total_seconds()
    return None


def _refuse(s: Session, c: Clinician | None, address: str, outcome: str, detail: dict[str, Any],
            error: SignInError) -> SignInError:
    """Record the refusal and commit it: the caller's block rolls back when the error rises,
    and the failure must still count (and be audited)."""
    audit.record(s, _actor(c), "signin", outcome=outcome, address=address, detail=detail)
    s.commit()
    return error


def sign_in(s: Session, username: str, password: str, totp_code: str | None, address: str,
            sealer: Sealer, throttle: Throttle = THROTTLE) -> tuple[str, Clinician]:
    """-> (the session secret for the cookie, the clinician). address: the client's, as the
    API believes it. Raises SignInError: 429 when throttled, else 401, the same for every
    cause. A refusal commits the session (its record must outlive the caller's rollback).
    argon2 takes tens of milliseconds of CPU: call it off the event loop."""
    address = address[:64]
    key = _account_key(username)
    name = _normal(username)
    c = (s.scalar(sa.select(Clinician).where(Clinician.username == name))
         if _USERNAME.fullmatch(name) else None)
    limited = _throttled(s, key, address, throttle)
    if limited is not None:
        which, wait_s = limited
        minutes = max(1, math.ceil(wait_s / 60))
        raise _refuse(s, c, address, "throttled", {"limit": which},
                      SignInError(f"too many attempts; wait {minutes} minute{'s' * (minutes > 1)}",
                                  429, retry_after_s=max(1, math.ceil(wait_s))))
    reason = _refusal(s, c, password, totp_code, sealer)
    if reason is not None:
        s.add(SignInFailure(username=key, address=address))
        s.execute(sa.delete(SignInFailure).where(
            SignInFailure.at < utcnow() - timedelta(seconds=throttle.window_s)))
        raise _refuse(s, c, address, "failed", {"reason": reason}, SignInError(SIGNIN_REFUSED))
    assert c is not None
    secret = secrets.token_urlsafe(32)
    s.add(WebSession(id_hash=session_hash(secret), clinician_id=c.id, address=address))
    s.execute(sa.delete(SignInFailure).where(SignInFailure.username == key))
    audit.record(s, _actor(c), "signin", address=address)
    return secret, c


def session_hash(secret: str) -> str:
    """What the database keeps of a session secret (WebSession.id_hash, Grant.session_hash)."""
    return hashlib.sha256(secret.encode()).hexdigest()


def check_session(s: Session, secret: str | None, idle_s: float) -> Clinician:
    """The signed-in clinician, or SessionExpired. Each use slides the idle time on."""
    row = s.get(WebSession, session_hash(secret)) if secret else None
    if row is None or row.ended_at is not None:
        raise SessionExpired()
    now = utcnow()
    idle = (now - _aware(row.last_seen_at)).total_seconds()
    if idle > idle_s:
        raise SessionExpired()
    c = s.get(Clinician, row.clinician_id)
    if c is None or c.disabled:
        raise SessionExpired()
    if idle >= min(TOUCH_S, idle_s / 10):
        row.last_seen_at = now
    return c


def sign_out(s: Session, secret: str | None) -> None:
    """End the session (nothing happens for one unknown or already ended)."""
    row = s.get(WebSession, session_hash(secret)) if secret else None
    if row is None or row.ended_at is not None:
        return
    row.ended_at = utcnow()
    audit.record(s, f"clinician:{row.clinician_id}", "signout", address=row.address)


def end_sessions(s: Session, clinician_id: int) -> int:
    """End every open session of the clinician -> how many."""
    ended = s.execute(sa.update(WebSession).where(WebSession.clinician_id == clinician_id,
                                                  WebSession.ended_at.is_(None))
                      .values(ended_at=utcnow()).execution_options(synchronize_session="fetch"))
    return int(ended.rowcount)  # type: ignore[attr-defined]


def csrf_token(secret: str) -> str:
    """The value a session's state-changing requests carry in X-Vrmi-CSRF: derived from the
    secret (HMAC), so nothing more is stored and it tells nothing of the secret."""
    mac = hmac.new(secret.encode(), b"vrmi csrf", hashlib.sha256).digest()
    return base64.urlsafe_b64encode(mac).rstrip(b"=").decode()


def check_csrf(secret: str, token: str | None) -> bool:
    return bool(token) and hmac.compare_digest(csrf_token(secret).encode(), (token or "").encode())


def median_sign_in_ms(db: Database, sealer: Sealer, rounds: int = 15) -> float:
    """The median time of a right sign-in, argon2 at the library's defaults (the bench's
    signin_ms_median). It adds an account: run it on a scratch database."""
    name, password = f"bench-{secrets.token_hex(4)}", secrets.token_urlsafe(16)
    with db.session() as s:
        add_clinician(s, name, "Sign-in bench", password)
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        with db.session() as s:
            sign_in(s, name, password, None, "127.0.0.1", sealer)
        times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times)
