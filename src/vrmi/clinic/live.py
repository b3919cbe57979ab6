"""Live inspections recorded into their visit as they arrive, so they can be replayed later.

A take starts when a room's patient is live with a stream and ends when the patient goes
(or the room closes): its pose frames, each with the time the server took it in, are kept
encrypted on disk as they come (every FLUSH_S, as chunks of an upload), and at its end they
become one recording of the visit (kind "live"). A take cut by a crash is kept too: at the
next start, what reached the disk becomes its recording.

The format, `vrmi.live/1.2`: one JSON line {"format", "stream", "started_us"}, then per record
u32 length, u64 server time (microseconds), and either a pose frame as the patient sent it
(docs/protocol.md; with both hands in view it carries the second hand too) or, where the
server fitted the pose (live_fit.py), after it that pose's joint angles: a JSON object as a
session's /vrmi/angles message (docs/session.md), `index` the pose's sequence number, and
`"hand": 1` for the second hand's (a pose frame begins with the wire version byte 1, an
angles record with "{"). `vrmi.live/1.1` (one hand) and `vrmi.live/1` (no angles) read the same.
"""

from __future__ import annotations

import json
import logging
import struct
import time
from dataclasses import dataclass, field
from typing import Any

import sqlalchemy as sa

from vrmi.clinic import schema, visits
from vrmi.clinic.keeper import device_actor
from vrmi.clinic.objects import new_key
from vrmi.errors import VrmiError
from vrmi.recording import codec
from vrmi.records import AngleFrame
from vrmi.streaming import wire
from vrmi.streaming.errors import WireError
from vrmi.streaming.log import event

FORMAT = "vrmi.live/1.2"
_READS = (FORMAT, "vrmi.live/1.1", "vrmi.live/1")
FLUSH_S = 2.0  # at most this much of a take is lost to a crash
_RECORD = struct.Struct("<IQ")


@dataclass
class _Take:
    upload_id: str
    visit_id: str
    offset: int
    started: float = field(default_factory=time.monotonic)
    pending: bytearray = field(default_factory=bytearray)
    flushed: float = field(default_factory=time.monotonic)
    frames: int = 0


def encode_header(stream: dict[str, Any], started_us: int) -> bytes:
    return json.dumps({"format": FORMAT, "stream": stream, "started_us": started_us},
                      separators=(",", ":")).encode() + b"\n"


def _records(data: bytes) -> tuple[dict[str, Any], list[tuple[int, bytes]]]:
    end = data.find(b"\n")
    try:
        header = json.loads(data[:end])
    except ValueError:
        header = None
    if end < 0 or not isinstance(header, dict) or header.get("format") not in _READS:
        raise VrmiError(f"live recording: not {FORMAT}")
    records, at = [], end + 1
    while at + _RECORD.size <= len(data):
        size, t_us = _RECORD.unpack_from(data, at)
        at += _RECORD.size
        records.append((t_us, bytes(data[at:at + size])))
        at += size
    return header, records


def read_live(data: bytes) -> tuple[dict[str, Any], list[tuple[int, bytes]]]:
    """A live recording -> (its header, [(server time us, pose frame bytes)])."""
    header, records = _records(data)
    return header, [(t, r) for t, r in records if not r.startswith(b"{")]


def read_live_angles(data: bytes, hand: int = 0) -> list[tuple[int, AngleFrame]]:
    """A live recording's joint angles of hand (0 the first, 1 the second) -> [(server time
    us, the angles of the pose before)]."""
    try:
        records = [(t, json.loads(r)) for t, r in _records(data)[1] if r.startswith(b"{")]
        return [(t, codec.angles_from_json(r)) for t, r in records if r.get("hand", 0) == hand]
    except (AttributeError, KeyError, TypeError, ValueError) as e:
        raise VrmiError(f"live recording: damaged angles ({e})") from None


class LiveRecorder:
    """A streaming.observer.RoomObserver that records each room's takes into its visit."""

    def __init__(self, clinic) -> None:
        self.clinic = clinic
        self.takes: dict[str, _Take] = {}

    def pose(self, room_id: str, frame: bytes) -> None:
        if self._record(room_id, frame):
            self.takes[room_id].frames += 1

    def angles(self, room_id: str, angles: AngleFrame, hand: int = 0) -> None:
        """The joint angles of hand (0 the first, 1 the second) in the pose the server fitted
        and just sent (live_fit.py)."""
        record = codec.angles_to_json(angles)
        self._record(room_id, codec.dumps({**record, "hand": hand} if hand else record))

    def _record(self, room_id: str, record: bytes) -> bool:
        take = self.takes.get(room_id)
        if take is None:
            return False
        take.pending += _RECORD.pack(len(record), time.time_ns() // 1000) + record
        if time.monotonic() - take.flushed >= FLUSH_S:
            self._flush(take)
        return True

    def state(self, room_id: str, message: bytes) -> None:
        try:
            msg = wire.decode_control(message)
        except WireError:
            return
        live = msg.get("patient") == "live" and msg.get("stream") is not None
        take = self.takes.get(room_id)
        if take is not None and not live:
            self.finish(room_id)
        elif take is None and live:
            self._start(room_id, msg["stream"])

    def notice(self, room_id: str, message: bytes, in_state: bool) -> None:
        if room_id in self.takes and wire.decode_control(message).get("kind") == "closed":
            self.finish(room_id)

    def _start(self, room_id: str, stream: dict[str, Any]) -> None:
        try:
            with self.clinic.db.session() as s:
                up = schema.Upload(visit_id=room_id, kind="live", size=0)
                s.add(up)
                s.flush()
                upload_id = up.id
            header = encode_header(stream, time.time_ns() // 1000)
            offset = self.clinic.uploads.append(upload_id, 0, header)
        except (OSError, VrmiError, sa.exc.SQLAlchemyError) as e:
            event("live_not_recorded", logging.ERROR, room=room_id, error=type(e).__name__)
            return
        self.takes[room_id] = _Take(upload_id, room_id, offset)

    def _flush(self, take: _Take) -> None:
        if take.pending:
            try:
                take.offset = self.clinic.uploads.append(take.upload_id, take.offset, bytes(take.pending))
            except (OSError, VrmiError) as e:  # the take goes on in memory; the next flush retries
                event("live_flush_failed", logging.WARNING, room=take.visit_id, error=type(e).__name__)
                return
            take.pending.clear()
        take.flushed = time.monotonic()

    def finish(self, room_id: str) -> None:
        """End the room's take: what it holds becomes a recording of the visit."""
        take = self.takes.pop(room_id, None)
        if take is None:
            return
        if not take.frames:  # a patient that connected and left: nothing to replay
            self._discard(take.upload_id)
            return
        self._flush(take)
        self.keep(take.upload_id, take.visit_id, time.monotonic() - take.started)

    def _discard(self, upload_id: str) -> None:
        try:
            self.clinic.uploads.discard(upload_id)
            with self.clinic.db.session() as s:
                s.execute(sa.delete(schema.Upload).where(schema.Upload.id == upload_id))
        except (OSError, VrmiError, sa.exc.SQLAlchemyError) as e:
            event("live_not_discarded", logging.WARNING, error=type(e).__name__)

    def finish_all(self) -> None:
        for room_id in list(self.takes):
            self.finish(room_id)

    def keep(self, upload_id: str, visit_id: str, duration_s: float | None) -> None:
        key = new_key()
        try:
            info = self.clinic.uploads.assemble(upload_id, key)
            with self.clinic.db.session() as s:
                visit = s.get(schema.Visit, visit_id)
                s.execute(sa.delete(schema.Upload).where(schema.Upload.id == upload_id))
                if visit is not None:
                    visits.add_recording(s, visit, "live", "live", key, info.sha256, info.size,
                                         duration_s, actor=device_actor(s, visit_id))
        except (OSError, VrmiError, sa.exc.SQLAlchemyError) as e:
            event("live_not_kept", logging.ERROR, room=visit_id, error=type(e).__name__)

    def recover(self) -> int:
        """Takes a crash cut: each becomes its recording (duration unknown) -> how many."""
        with self.clinic.db.session() as s:
            left = s.execute(sa.select(schema.Upload.id, schema.Upload.visit_id)
                             .where(schema.Upload.kind == "live")).all()
        for upload_id, visit_id in left:
            self.keep(upload_id, visit_id, None)
        return len(left)
