"""A visit's live state moved where it happens, and its stream's joints kept for later (#17).

Live (visits.LIVE): "connected" while the patient's device is connected to this server,
"recording" while a live take of it is being kept (live.py) or one of its uploads is
arriving (the relay's chunks, or tus's pieces in the upload store's folder of the upload).
This server writes the live state of the visits whose patient it holds as a lease, renewed
every RENEW_S while it lasts and ended when the patient leaves: a server that crashed lets
its leases lapse within LEASE_S, and every server behind the same database reads the same
state (visits.shown_state). Each change the clinician would see is audited.

The stream: a patient's hello says which joints its pose frames move. Kept with the visit,
a room reopened after a restart serves it (Room.restore_stream), so the doctor's page binds
the stored recording's hand to it before the patient is back.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from datetime import timedelta
from typing import Any

import sqlalchemy as sa

from vrmi.clinic import schema, visits
from vrmi.clinic.keeper import device_actor
from vrmi.streaming import wire
from vrmi.streaming.errors import WireError
from vrmi.streaming.log import event
from vrmi.streaming.rooms import Room

LEASE_S = 30.0  # a live state no server renews lapses after this
RENEW_S = 10.0  # how often the server holding the patient renews it
TICK_S = 1.0  # how often the live states are looked at (in memory; written on change)
UPLOAD_IDLE_S = 15.0  # a tus upload with no piece kept for this long is not arriving
FRAMES_IDLE_S = 3.0  # a live take with no frame for this long is not being recorded


class VisitPresence:
    """A streaming.observer.RoomObserver of every room (on_open: `opened`), and the task that
    writes the live states (`start`, `stop`). recorder: the server's live.LiveRecorder."""

    def __init__(self, clinic, registry, recorder) -> None:
        self.clinic, self.registry, self.recorder = clinic, registry, recorder
        self._held: dict[str, tuple[str, float]] = {}  # visit -> (live written, monotonic then)
        self._streams: dict[str, dict[str, Any]] = {}  # room -> the stream the visit holds
        self._unsaved: dict[str, dict[str, Any]] = {}  # room -> a newer stream to keep
        self._frames: dict[str, tuple[int, float]] = {}  # room -> (take's frames, when they grew)
        self._wake = asyncio.Event()
        self._task: asyncio.Task | None = None

    # --- the rooms ----------------------------------------------------------------------

    def opened(self, room: Room) -> None:
        """A room opened here: heard from now on, and given the stream its visit keeps."""
        room.observers.append(self)
        with self.clinic.db.session() as s:
            stream = s.scalar(sa.select(schema.Visit.stream).where(schema.Visit.id == room.id))
        if stream is not None:
            room.restore_stream(stream)
            self._streams[room.id] = stream

    def pose(self, room_id: str, frame: bytes) -> None:
        pass  # a take's frames are the recorder's; it says when one is under way

    def state(self, room_id: str, message: bytes) -> None:
        try:
            stream = wire.decode_control(message).get("stream")
        except WireError:
            return
        if isinstance(stream, dict) and stream != self._streams.get(room_id):
            self._unsaved[room_id] = self._streams[room_id] = stream
        self._wake.set()  # the patient came or went: said now, not at the next tick

    def notice(self, room_id: str, message: bytes, in_state: bool) -> None:
        pass  # a closed visit's live state is ended by visits.close_visit

    # --- the task -----------------------------------------------------------------------

    async def start(self) -> None:
        self._task = asyncio.create_task(self._loop())

    async def stop(self) -> None:
        """After the relay's stop: no patient is connected here any more."""
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        await asyncio.to_thread(self._write, {vid: None for vid in self._held}, dict(self._unsaved))

    async def _loop(self) -> None:
        while True:
            try:
                await self.tick()
            except Exception as e:  # the database away a while: the next tick tries again
                event("presence_failed", logging.WARNING, error=type(e).__name__)
            try:
                await asyncio.wait_for(self._wake.wait(), TICK_S)
            except TimeoutError:
                pass
            self._wake.clear()

    async def tick(self) -> None:
        """Write what changed since the last tick, and renew the leases falling due."""
        wanted = self._in_rooms()
        for visit_id in await asyncio.to_thread(self._uploads_arriving):
            wanted[visit_id] = "recording"
        now = time.monotonic()
        changes: dict[str, str | None] = {
            vid: live for vid, live in wanted.items()
            if vid not in self._held or self._held[vid][0] != live or now - self._held[vid][1] >= RENEW_S}
        changes.update({vid: None for vid in self._held if vid not in wanted})
        streams, self._unsaved = self._unsaved, {}
        if changes or streams:
            await asyncio.to_thread(self._write, changes, streams)
        for vid, live in changes.items():
            if live is None:
                self._held.pop(vid, None)
            else:
                self._held[vid] = (live, now)

    def _in_rooms(self) -> dict[str, str]:
        """The live state of each room whose patient is connected here: recording while its
        take got frames in the last FRAMES_IDLE_S or a blob of it is arriving."""
        wanted, now = {}, time.monotonic()
        for room in list(self.registry.rooms.values()):
            take = self.recorder.takes.get(room.id)
            frames = take.frames if take is not None else 0
            if frames != self._frames.get(room.id, (0, 0.0))[0]:
                self._frames[room.id] = (frames, now)
            if room.patient is None:
                self._frames.pop(room.id, None)
                continue
            streaming = frames > 0 and now - self._frames[room.id][1] < FRAMES_IDLE_S
            wanted[room.id] = "recording" if streaming or room.receiving else "connected"
        return wanted

    def _uploads_arriving(self) -> set[str]:
        """The visits with a tus upload whose last piece was kept less than UPLOAD_IDLE_S ago
        (the upload store keeps an upload's pieces in its own folder, root/UPLOAD_ID/)."""
        with self.clinic.db.session() as s:
            rows = s.execute(sa.select(schema.Upload.id, schema.Upload.visit_id).where(
                schema.Upload.sha256.is_(None), schema.Upload.kind != "live")).all()
        since, arriving = time.time() - UPLOAD_IDLE_S, set()
        for upload_id, visit_id in rows:
            try:
                if os.stat(self.clinic.uploads.root / upload_id).st_mtime >= since:
                    arriving.add(visit_id)
            except OSError:
                pass  # nothing kept of it yet
        return arriving

    def _write(self, changes: dict[str, str | None], streams: dict[str, dict[str, Any]]) -> None:
        until = schema.utcnow() + timedelta(seconds=LEASE_S)
        with self.clinic.db.session() as s:
            for visit_id, live in changes.items():
                v = s.get(schema.Visit, visit_id)
                if v is not None and v.state != "closed":
                    visits.set_live(s, v, live, until, actor=device_actor(s, visit_id))
            for visit_id, stream in streams.items():
                s.execute(sa.update(schema.Visit).where(schema.Visit.id == visit_id)
                          .values(stream=stream))
