"""A room's blobs kept in its visit: chunks encrypted on disk as they arrive (an upload
resumes after a restart), each whole blob an encrypted object and a recording of the visit
before the patient is told it is stored. Every blob is kept; none replaces another.
"""

from __future__ import annotations

import hashlib
import logging

import sqlalchemy as sa

from vrmi.clinic import schema, visits
from vrmi.clinic.access import Refusal
from vrmi.clinic.objects import new_key
from vrmi.errors import VrmiError
from vrmi.streaming import wire
from vrmi.streaming.errors import BlobRefused
from vrmi.streaming.log import event


def upload_id(room_id: str, name: str, digest: str) -> str:
    """The upload store's id (its folder's name) of a room's blob still arriving."""
    return hashlib.sha256(f"{room_id}/{name}/{digest}".encode()).hexdigest()


def device_actor(s, visit_id: str) -> str:
    """The visit's bound device, as an audit actor (one device per visit at a time)."""
    device = s.scalar(sa.select(schema.Device.id).where(schema.Device.visit_id == visit_id,
                                                        schema.Device.revoked_at.is_(None))
                      .order_by(schema.Device.id.desc()).limit(1))
    return f"device:{device}" if device is not None else "device:unknown"


class VisitKeeper:
    """streaming.blobs.BlobKeeper over a Clinic (its database, objects and partial uploads)."""

    def __init__(self, clinic) -> None:
        self.clinic = clinic

    def chunk(self, room_id: str, name: str, digest: str, index: int, data: bytes) -> None:
        # Best effort: a chunk not kept is asked for again after a restart.
        try:
            self.clinic.uploads.put_chunk(upload_id(room_id, name, digest), index, data)
        except (OSError, VrmiError) as e:
            event("chunk_not_kept", logging.WARNING, room=room_id, blob=name, error=str(e))

    def resume(self, room_id: str, name: str, digest: str, size: int) -> dict[int, bytes]:
        kept = self.clinic.uploads.kept(upload_id(room_id, name, digest))
        if kept:
            event("upload_resumed", room=room_id, blob=name, chunks_kept=len(kept))
        return kept

    def stored(self, room_id: str, name: str, digest: str, data: bytes) -> None:
        key = new_key()
        try:
            info = self.clinic.objects.put(key, data)
            with self.clinic.db.session() as s:
                visit = s.get(schema.Visit, room_id)
                if visit is None:
                    raise Refusal("this visit no longer exists", 404)
                actor = device_actor(s, room_id)
                visits.add_recording(s, visit, name, "upload", key, info.sha256, info.size,
                                     actor=actor)
                if name == "recording":
                    visits.session_stored(s, visit, actor=actor)
        except Refusal as e:  # the visit was closed meanwhile: the patient is told why
            self._forget(key)
            raise BlobRefused(str(e)) from None
        except (OSError, VrmiError, sa.exc.SQLAlchemyError) as e:
            self._forget(key)
            event("blob_not_kept", logging.ERROR, room=room_id, blob=name, error=type(e).__name__)
            raise BlobRefused("the clinic could not keep it just now (its storage failed); "
                              "it will be sent again") from None
        self.clinic.uploads.discard(upload_id(room_id, name, digest))

    def _forget(self, key: str) -> None:
        try:
            self.clinic.objects.delete(key)
        except (OSError, VrmiError):
            pass

    def restore(self, room_id: str) -> dict[str, bytes]:
        """The newest of each blob kind the visit holds, sent or made by a job: only what the
        page loads (not the videos, photos and session files, which can be large)."""
        with self.clinic.db.session() as s:
            newest: dict[str, str] = {}
            for kind, key in s.execute(sa.select(schema.Recording.kind, schema.Recording.object_key)
                                       .where(schema.Recording.visit_id == room_id,
                                              schema.Recording.source.in_(("upload", "job")),
                                              schema.Recording.kind.in_(tuple(wire.BLOB_KINDS)))
                                       .order_by(schema.Recording.created_at)):
                newest[kind] = key
        return {kind: self.clinic.objects.read(key) for kind, key in newest.items()}
