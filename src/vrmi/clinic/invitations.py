"""A visit's invitation, bound to the one device that redeems it, and that device's credential.

An invitation is a 256-bit secret (the link) and a short code (ABCD-EFGH); only their SHA-256
hashes are stored. Redeeming either spends both and gives the device a credential of its own
(256-bit, stored hashed). A second device that tries the spent invitation is refused
(InvitationUsed, 409) and the visit gets a notice, so whoever intercepts a link cannot take
the patient's place unseen. Re-issuing revokes the visit's earlier invitations; the device
they bound keeps its credential until `revoke_device`.

Refusals carry their audit event: run these in `access.session(db)`, which keeps the event
although the transaction rolls back.
"""

from __future__ import annotations

import hashlib
import re
import secrets
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import sqlalchemy as sa
from sqlalchemy.orm import Session

from vrmi.clinic import audit
from vrmi.clinic.access import Refusal, changed
from vrmi.clinic.schema import AuditEvent, Device, Grant, Invitation, Visit, utcnow
from vrmi.streaming.registry import CODE_ALPHABET

MAX_INVITATION_TTL_S = 30 * 86400
DEVICE_TTL_S = 30 * 86400
USED = "this invitation was already used on another device; ask your clinic for a new link"
# What the clinician is told about, from the visit's audit events.
NOTICES = {
    "invitation_reused": "a second device tried this visit's invitation after it was used; "
                         "if it was not the patient, revoke the device or re-issue",
    "device_refused": "a revoked or expired device tried to reach this visit",
}
_CODE = re.compile(f"[{CODE_ALPHABET}]{{8}}")


class InvitationError(Refusal):
    """A redemption refused: status 401 (unknown, expired), 403 (revoked), 409 (used)."""


class InvitationUsed(InvitationError):
    """The invitation was already redeemed by another device."""


class DeviceRefused(Refusal):
    """A device credential that opens nothing: 401 (unknown, expired) or 403 (revoked)."""


@dataclass(frozen=True)
class Notice:
    seq: int  # the audit event's
    at: datetime
    action: str
    address: str | None
    message: str


def _digest(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def _utc(at: datetime) -> datetime:
    # SQLite hands times back without their zone; they were stored as UTC.
    return at.replace(tzinfo=UTC) if at.tzinfo is None else at


def _code_key(text: str) -> str | None:
    """A short code as typed (any case, dashes, spaces) -> its canonical 8 letters, or None."""
    raw = re.sub(r"[\s-]", "", text).upper()
    return raw if _CODE.fullmatch(raw) else None


def issue_invitation(s: Session, visit: Visit, ttl_s: float, *, actor: str,
                     address: str | None = None) -> tuple[str, str]:
    """A new invitation for the visit, valid ttl_s seconds; the visit's earlier ones are
    revoked. -> (secret for the link, short code "ABCD-EFGH"): shown once, kept hashed."""
    if visit.state == "closed":
        raise Refusal(f"visit {visit.id} is closed: it takes no invitation", 409)
    if not 0 < ttl_s <= MAX_INVITATION_TTL_S:
        raise Refusal(f"invitation lifetime {ttl_s} s: more than 0, at most "
                      f"{MAX_INVITATION_TTL_S} s (30 days)", 400)
    now = utcnow()
    replaced = changed(s, sa.update(Invitation).where(
        Invitation.visit_id == visit.id, Invitation.revoked_at.is_(None),
        Invitation.redeemed_at.is_(None)).values(revoked_at=now))
    secret = secrets.token_urlsafe(32)
    while True:  # ~39-bit codes: over a clinic's years two may meet; never reuse one
        raw = "".join(secrets.choice(CODE_ALPHABET) for _ in range(8))
        if s.scalar(sa.select(Invitation.id).where(Invitation.code_hash == _digest(raw))) is None:
            break
    inv = Invitation(visit_id=visit.id, token_hash=_digest(secret), code_hash=_digest(raw),
                     expires_at=now + timedelta(seconds=ttl_s))
    s.add(inv)
    s.flush()
    audit.record(s, actor, "issue_invitation", patient_id=visit.patient_id, visit_id=visit.id,
                 address=address, detail={"invitation": inv.id, "ttl_s": ttl_s, "revoked": replaced})
    return secret, f"{raw[:4]}-{raw[4:]}"


def _find(s: Session, secret_or_code: str) -> Invitation | None:
    if not isinstance(secret_or_code, str) or not 0 < len(secret_or_code) <= 256:
        return None
    code = _code_key(secret_or_code)
    column = Invitation.code_hash if code else Invitation.token_hash
    return s.scalars(sa.select(Invitation).where(
        column == _digest(code or secret_or_code.strip()))).first()


def _refuse(cls: type[InvitationError], message: str, status: int, inv: Invitation, visit: Visit,
            action: str, outcome: str, address: str | None) -> InvitationError:
    return cls(message, status, event=dict(
        actor="anonymous", action=action, outcome=outcome, patient_id=visit.patient_id,
        visit_id=visit.id, address=address, detail={"invitation": inv.id, "device": inv.device_id}))


def redeem(s: Session, secret_or_code: str, address: str | None, *,
           device_ttl_s: float = DEVICE_TTL_S) -> tuple[str, Visit]:
    """Bind the invitation (its link's secret, or its short code) to this device, once.
    -> (the device's credential, shown once, kept hashed; the visit)."""
    inv = _find(s, secret_or_code)
    if inv is None:
        raise InvitationError("no such invitation: check the link or the code", 401, event=dict(
            actor="anonymous", action="redeem_invitation", outcome="unknown", address=address))
    visit = s.get_one(Visit, inv.visit_id)
    now = utcnow()
    if inv.redeemed_at is not None:
        raise _refuse(InvitationUsed, USED, 409, inv, visit, "invitation_reused", "refused", address)
    if inv.revoked_at is not None:
        raise _refuse(InvitationError, "this invitation was replaced or withdrawn; ask your "
                      "clinic for a new link", 403, inv, visit, "redeem_invitation", "revoked", address)
    if _utc(inv.expires_at) <= now:
        raise _refuse(InvitationError, "this invitation has expired; ask your clinic for a new "
                      "link", 401, inv, visit, "redeem_invitation", "expired", address)
    # Claimed in one statement, so of two devices racing only one gets it.
    claimed = changed(s, sa.update(Invitation).where(
        Invitation.id == inv.id, Invitation.redeemed_at.is_(None), Invitation.revoked_at.is_(None))
        .values(redeemed_at=now))
    if claimed != 1:
        raise _refuse(InvitationUsed, USED, 409, inv, visit, "invitation_reused", "refused", address)
    credential = secrets.token_urlsafe(32)
    device = Device(visit_id=visit.id, credential_hash=_digest(credential),
                    expires_at=now + timedelta(seconds=device_ttl_s))
    s.add(device)
    s.flush()
    inv.device_id = device.id
    audit.record(s, f"device:{device.id}", "redeem_invitation", patient_id=visit.patient_id,
                 visit_id=visit.id, address=address, detail={"invitation": inv.id})
    return credential, visit


def device_for(s: Session, credential: str, address: str | None = None) -> Device:
    """The device a credential names, while it is unexpired and unrevoked."""
    device = s.scalars(sa.select(Device).where(Device.credential_hash == _digest(credential))).first() \
        if isinstance(credential, str) and 0 < len(credential) <= 256 else None
    if device is None:
        raise DeviceRefused("no such device credential", 401)
    if device.revoked_at is not None or _utc(device.expires_at) <= utcnow():
        revoked = device.revoked_at is not None
        patient_id = s.scalar(sa.select(Visit.patient_id).where(Visit.id == device.visit_id))
        raise DeviceRefused("this device's access was withdrawn; ask your clinic for a new link"
                            if revoked else "this device's access has expired; ask your clinic "
                            "for a new link", 403 if revoked else 401, event=dict(
                                actor=f"device:{device.id}", action="device_refused",
                                outcome="revoked" if revoked else "expired", patient_id=patient_id,
                                visit_id=device.visit_id, address=address))
    return device


def devices(s: Session, visit: Visit) -> list[Device]:
    """The devices that redeemed the visit's invitations, revoked ones too, oldest first."""
    return list(s.scalars(sa.select(Device).where(Device.visit_id == visit.id)
                          .order_by(Device.created_at, Device.id)))


def revoke_device(s: Session, visit: Visit, device_id: int, *, actor: str,
                  address: str | None = None) -> None:
    """Withdraw a device of the visit: its credential and its relay grants stop working."""
    device = s.get(Device, device_id)
    if device is None or device.visit_id != visit.id:
        raise Refusal(f"device {device_id}: no such device in visit {visit.id}", 404)
    if device.revoked_at is None:
        device.revoked_at = utcnow()
    s.execute(sa.update(Grant).where(Grant.device_id == device.id).values(revoked=True))
    audit.record(s, actor, "revoke_device", patient_id=visit.patient_id, visit_id=visit.id,
                 address=address, detail={"device": device.id})


def notices(s: Session, visit_id: str) -> list[Notice]:
    """What the visit's clinician should be told (a spent invitation tried again, a revoked
    device back), oldest first. The caller checks the clinician may see the visit."""
    events = s.scalars(sa.select(AuditEvent).where(
        AuditEvent.visit_id == visit_id, AuditEvent.action.in_(NOTICES)).order_by(AuditEvent.seq))
    return [Notice(e.seq, _utc(e.at), e.action, e.address, NOTICES[e.action]) for e in events]
