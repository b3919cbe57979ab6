"""The clinic's records: every table, as SQLAlchemy 2 declarative classes.

One schema for SQLite (the embedded default) and PostgreSQL (a clinic's server); Alembic's
migrations under `migrations/` create it. Ids that leave the server (patients, visits,
recordings) are random strings, never counters, so one id tells nothing of the others.
Secrets (session ids, invitation tokens, device credentials, codes) are kept only as
SHA-256 hashes; personal fields (a patient's name and birth date, notes) are sealed with the
server's data key (`vault.Sealer`) before they are stored. Times are UTC, timezone-aware.

Everything a visit collects (recordings, measurements, annotations, notes) hangs off the
visit, and where it is about a moment, off a recording and a time in it (`t_us`, the
recording's own capture clock, microseconds).
"""

from __future__ import annotations

import secrets
from datetime import UTC, datetime

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

# Named constraints: Alembic can then alter or drop them on both backends.
NAMING = {"ix": "ix_%(column_0_label)s", "uq": "uq_%(table_name)s_%(column_0_name)s",
          "ck": "ck_%(table_name)s_%(constraint_name)s",
          "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
          "pk": "pk_%(table_name)s"}

ROLES = ("clinician", "admin")
# As the clinician sees them: stored (visits.TRANSITIONS) or live (visits.LIVE).
VISIT_STATES = ("waiting", "connected", "recording", "processing", "ready", "closed")
# What a visit's recordings hold: the relay's blob kinds, a live stream recorded as it came,
# a video and the two photos (palm, back) the patient's page uploaded (#15), and the session
# file a job made of the video (beside the blobs made of it for the doctor's page).
RECORDING_KINDS = ("recording", "model", "texture", "keyframes", "meshes", "live", "video",
                   "palm_photo", "back_photo", "session", "second_model", "second_recording")
JOB_STATES = ("queued", "processing", "ready", "failed")


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_id(prefix: str) -> str:
    """A random id with a readable prefix (P- patient, V- visit, R- recording, ...)."""
    return f"{prefix}-{secrets.token_hex(8)}"


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


def _now_column() -> Mapped[datetime]:
    return mapped_column(DateTime(timezone=True), default=utcnow, nullable=False)


class Clinician(Base):
    """A unique account: one person, one login (HIPAA's unique user identification)."""

    __tablename__ = "clinicians"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    username: Mapped[str] = mapped_column(String(64), unique=True, nullable=False)
    display_name: Mapped[str] = mapped_column(String(128), nullable=False)
    role: Mapped[str] = mapped_column(String(16), nullable=False, default="clinician")
    password_hash: Mapped[str] = mapped_column(String(256), nullable=False)  # argon2id
    totp_sealed: Mapped[bytes | None] = mapped_column(LargeBinary)  # the TOTP secret, sealed
    totp_last_step: Mapped[int | None] = mapped_column(BigInteger)  # a code is used once
    disabled: Mapped[bool] = mapped_column(Boolean, nullable=False, default=False)
    created_at: Mapped[datetime] = _now_column()
    password_changed_at: Mapped[datetime] = _now_column()


class WebSession(Base):
    """A signed-in browser: the cookie holds the secret, this row its hash."""

    __tablename__ = "web_sessions"
    id_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    clinician_id: Mapped[int] = mapped_column(ForeignKey("clinicians.id", ondelete="CASCADE"),
                                              nullable=False, index=True)
    created_at: Mapped[datetime] = _now_column()
    last_seen_at: Mapped[datetime] = _now_column()
    ended_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    address: Mapped[str | None] = mapped_column(String(64))


class SignInFailure(Base):
    """Wrong passwords, per account and per address: the throttle reads the last minutes."""

    __tablename__ = "signin_failures"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    username: Mapped[str] = mapped_column(String(64), nullable=False, index=True)
    address: Mapped[str] = mapped_column(String(64), nullable=False, index=True)
    at: Mapped[datetime] = _now_column()


class Patient(Base):
    """A pseudonymous record: the id is what the clinic's staff and the logs use."""

    __tablename__ = "patients"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("P"))
    owner_id: Mapped[int] = mapped_column(ForeignKey("clinicians.id"), nullable=False, index=True)
    reference: Mapped[str | None] = mapped_column(String(64))  # the clinic's own record number
    name_sealed: Mapped[bytes | None] = mapped_column(LargeBinary)
    birth_date_sealed: Mapped[bytes | None] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = _now_column()


class PatientShare(Base):
    """A patient another clinician may also see (least access: nobody else, admins apart)."""

    __tablename__ = "patient_shares"
    patient_id: Mapped[str] = mapped_column(ForeignKey("patients.id", ondelete="CASCADE"),
                                            primary_key=True)
    clinician_id: Mapped[int] = mapped_column(ForeignKey("clinicians.id", ondelete="CASCADE"),
                                              primary_key=True)
    created_at: Mapped[datetime] = _now_column()


class Visit(Base):
    """One remote inspection: its patient, its clinician, its invitation, its state."""

    __tablename__ = "visits"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("V"))
    patient_id: Mapped[str] = mapped_column(ForeignKey("patients.id", ondelete="CASCADE"),
                                            nullable=False, index=True)
    clinician_id: Mapped[int] = mapped_column(ForeignKey("clinicians.id"), nullable=False)
    state: Mapped[str] = mapped_column(String(16), nullable=False, default="waiting")
    protocol: Mapped[str] = mapped_column(String(64), nullable=False, default="standard")
    created_at: Mapped[datetime] = _now_column()
    closed_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    # What the patient is doing now (visits.LIVE) while a server's lease on it holds (#17).
    live: Mapped[str | None] = mapped_column(String(16))
    live_until: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    # The joints of the patient's last stream (its hello): a reopened room serves it, so the
    # doctor's page binds a stored recording's hand before the patient is back.
    stream: Mapped[dict | None] = mapped_column(JSON)


class Invitation(Base):
    """A visit's link and short code: redeemed once, by one device. Re-issuing revokes the
    visit's earlier invitations; the device they bound keeps its credential unless revoked."""

    __tablename__ = "invitations"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    visit_id: Mapped[str] = mapped_column(ForeignKey("visits.id", ondelete="CASCADE"),
                                          nullable=False, index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True, nullable=False)
    code_hash: Mapped[str] = mapped_column(String(64), unique=True, nullable=False)
    created_at: Mapped[datetime] = _now_column()
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    redeemed_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    device_id: Mapped[int | None] = mapped_column(ForeignKey("devices.id"))


class Device(Base):
    """The patient's device that redeemed an invitation; its credential opens the visit."""

    __tablename__ = "devices"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    visit_id: Mapped[str] = mapped_column(ForeignKey("visits.id", ondelete="CASCADE"),
                                          nullable=False, index=True)
    credential_hash: Mapped[str] = mapped_column(String(64), unique=True, nullable=False)
    created_at: Mapped[datetime] = _now_column()
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))


class Grant(Base):
    """A relay token (the streaming layer's Registry grants, kept so they survive a restart):
    a room is a visit, scope patient or doctor. A doctor's grant ends with its web session."""

    __tablename__ = "grants"
    token_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    visit_id: Mapped[str] = mapped_column(ForeignKey("visits.id", ondelete="CASCADE"),
                                          nullable=False, index=True)
    scope: Mapped[str] = mapped_column(String(16), nullable=False)
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)
    revoked: Mapped[bool] = mapped_column(Boolean, nullable=False, default=False)
    device_id: Mapped[int | None] = mapped_column(ForeignKey("devices.id", ondelete="CASCADE"))
    session_hash: Mapped[str | None] = mapped_column(
        ForeignKey("web_sessions.id_hash", ondelete="CASCADE"))


class Recording(Base):
    """One stored object of a visit: every upload and live stream is kept, none replaced."""

    __tablename__ = "recordings"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("R"))
    visit_id: Mapped[str] = mapped_column(ForeignKey("visits.id", ondelete="CASCADE"),
                                          nullable=False, index=True)
    kind: Mapped[str] = mapped_column(String(16), nullable=False)
    source: Mapped[str] = mapped_column(String(16), nullable=False)  # upload | live | job
    object_key: Mapped[str] = mapped_column(String(128), unique=True, nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)
    size: Mapped[int] = mapped_column(BigInteger, nullable=False)
    duration_s: Mapped[float | None] = mapped_column(Float)
    # The recording this one was derived from (a texture from a recording's key frames, a
    # session from a job on a video).
    parent_id: Mapped[str | None] = mapped_column(ForeignKey("recordings.id", ondelete="CASCADE"))
    created_at: Mapped[datetime] = _now_column()


class Upload(Base):
    """An upload still arriving (relay chunks or tus): what survives a restart to resume."""

    __tablename__ = "uploads"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("U"))
    visit_id: Mapped[str] = mapped_column(ForeignKey("visits.id", ondelete="CASCADE"),
                                          nullable=False, index=True)
    kind: Mapped[str] = mapped_column(String(16), nullable=False)
    sha256: Mapped[str | None] = mapped_column(String(64))  # known up front for relay blobs
    size: Mapped[int] = mapped_column(BigInteger, nullable=False)
    # The processing job's options the page sent with a video (jobwork.JobOptions, checked).
    options: Mapped[dict] = mapped_column(JSON, nullable=False, default=dict)
    created_at: Mapped[datetime] = _now_column()
    __table_args__ = (UniqueConstraint("visit_id", "kind", "sha256"),)


class Job(Base):
    """Processing of an uploaded recording on the server (#15)."""

    __tablename__ = "jobs"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: new_id("J"))
    recording_id: Mapped[str] = mapped_column(ForeignKey("recordings.id", ondelete="CASCADE"),
                                              nullable=False, index=True)
    state: Mapped[str] = mapped_column(String(16), nullable=False, default="queued")
    progress: Mapped[float] = mapped_column(Float, nullable=False, default=0.0)
    error: Mapped[str | None] = mapped_column(Text)  # the reason in plain words, for both sides
    reason: Mapped[str | None] = mapped_column(String(32))  # its code (jobwork.REASONS)
    # What the run needs besides the video (the hand's length, the hand asked for): plain JSON.
    options: Mapped[dict] = mapped_column(JSON, nullable=False, default=dict)
    attempts: Mapped[int] = mapped_column(Integer, nullable=False, default=0)  # runs started
    worker: Mapped[str | None] = mapped_column(String(128))  # where it runs or ran
    result_id: Mapped[str | None] = mapped_column(ForeignKey("recordings.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = _now_column()
    updated_at: Mapped[datetime] = _now_column()


class _VisitRecord:
    """What a visit collects about a moment: a recording and a time in it, or the visit."""

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    visit_id: Mapped[str] = mapped_column(ForeignKey("visits.id", ondelete="CASCADE"),
                                          nullable=False, index=True)
    recording_id: Mapped[str | None] = mapped_column(ForeignKey("recordings.id", ondelete="CASCADE"))
    t_us: Mapped[int | None] = mapped_column(BigInteger)
    t_end_us: Mapped[int | None] = mapped_column(BigInteger)
    author_id: Mapped[int | None] = mapped_column(ForeignKey("clinicians.id"))
    created_at: Mapped[datetime] = _now_column()
    updated_at: Mapped[datetime] = _now_column()


class Measurement(_VisitRecord, Base):
    """A clinical measurement (#16): kind (e.g. rom:index.pip), value and its confidence."""

    __tablename__ = "measurements"
    kind: Mapped[str] = mapped_column(String(64), nullable=False)
    value: Mapped[dict] = mapped_column(JSON, nullable=False)


class Annotation(_VisitRecord, Base):
    """A marker on the hand (#17): anchored to a triangle and barycentrics, with a colour."""

    __tablename__ = "annotations"
    anchor: Mapped[dict] = mapped_column(JSON, nullable=False)
    colour: Mapped[str] = mapped_column(String(16), nullable=False)
    body_sealed: Mapped[bytes] = mapped_column(LargeBinary, nullable=False)
    deleted_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))


class Note(_VisitRecord, Base):
    """A clinician's free-text note on a visit, sealed."""

    __tablename__ = "notes"
    body_sealed: Mapped[bytes] = mapped_column(LargeBinary, nullable=False)


class AuditEvent(Base):
    """Append-only and hash-chained: each event's hash covers the previous one's."""

    __tablename__ = "audit_events"
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[datetime] = _now_column()
    actor: Mapped[str] = mapped_column(String(64), nullable=False)  # clinician:7, device:3, system
    action: Mapped[str] = mapped_column(String(48), nullable=False)
    outcome: Mapped[str] = mapped_column(String(16), nullable=False, default="ok")
    patient_id: Mapped[str | None] = mapped_column(String(32), index=True)
    visit_id: Mapped[str | None] = mapped_column(String(32))
    recording_id: Mapped[str | None] = mapped_column(String(32))
    address: Mapped[str | None] = mapped_column(String(64))
    detail: Mapped[dict] = mapped_column(JSON, nullable=False, default=dict)
    prev_hash: Mapped[str] = mapped_column(String(64), nullable=False)
    hash: Mapped[str] = mapped_column(String(64), unique=True, nullable=False)


class Setting(Base):
    """The clinic's settings (its name, retention) and the data key, wrapped."""

    __tablename__ = "settings"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[dict] = mapped_column(JSON, nullable=False)


Index("ix_recordings_visit_created", Recording.visit_id, Recording.created_at)
