"""One `vrmi serve`: the clinic's records, its encrypted objects, the relay, the API.

Opening order matters for "nothing lost": the master key is checked against the data before
anything is written, the schema is migrated before the first request, and the relay starts
last, so no request meets a half-open clinic.
"""

from __future__ import annotations

import asyncio
import logging
import os
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import sqlalchemy as sa
from aiohttp import web

from vrmi.clinic import audit, schema
from vrmi.clinic.broker import NatsBroker
from vrmi.clinic.database import Database, default_url, safe_url
from vrmi.clinic.fanout import Fanout
from vrmi.clinic.grants import DbGrants
from vrmi.clinic.jobs import JobRunner
from vrmi.clinic.keeper import VisitKeeper
from vrmi.clinic.live import LiveRecorder
from vrmi.clinic.live_fit import LiveFits
from vrmi.clinic.objects import ObjectStore, UploadStore
from vrmi.clinic.pools import DaskTls, make_pool
from vrmi.clinic.presence import VisitPresence
from vrmi.clinic.retention import SWEEP_S, expire
from vrmi.clinic.vault import Sealer, check_master_key, load_master_key
from vrmi.streaming.limits import Limits
from vrmi.streaming.log import event
from vrmi.streaming.quic_relay import QuicRelay
from vrmi.streaming.registry import Registry
from vrmi.streaming.rooms import Room
from vrmi.streaming.server import RelayServer
from vrmi.streaming.tls import ensure_self_signed


@dataclass(frozen=True)
class ClinicConfig:
    data: Path
    database: str | None = None  # a URL; None: SQLite in data
    master_key_file: Path | None = None  # None: $VRMI_MASTER_KEY, else data/master.key
    host: str = "127.0.0.1"
    port: int = 8443
    public_host: str | None = None
    cert: Path | None = None  # None: a self-signed one, made on first start
    key: Path | None = None
    quic: bool = True
    idle_s: float = 15 * 60  # automatic logoff
    invite_ttl_s: float = 7 * 24 * 3600  # a visit's invitation, unless the visit says otherwise
    device_ttl_s: float = 30 * 24 * 3600  # a redeemed device's credential and room tokens
    broker: str | None = None  # nats://HOST:PORT; None: one instance, nothing crosses
    retention_days: float | None = None  # recordings older are deleted; None keeps them
    upload_memory: int = 2048 << 20
    limits: Limits = field(default_factory=Limits)
    trusted_proxies: tuple[str, ...] = ()
    job_workers: int = 1  # processes running uploaded videos' jobs (without a scheduler)
    scheduler: str | None = None  # tls://HOST:PORT of a Dask scheduler: the jobs run there
    scheduler_tls: DaskTls | None = None


class Clinic:
    """The open records: database, sealed fields, objects, the relay's grants."""

    def __init__(self, config: ClinicConfig) -> None:
        self.config = config
        data = config.data
        data.mkdir(parents=True, exist_ok=True, mode=0o700)
        os.chmod(data, 0o700)
        key = load_master_key(config.master_key_file, data)
        check_master_key(data, key)
        self.db = Database(config.database or default_url(data))
        self.db.migrate()
        self.sealer = Sealer(key)
        self.objects = ObjectStore(data / "objects", key)
        self.objects.sweep()  # what a writer killed mid-object left
        self.uploads = UploadStore(data / "uploads", self.objects)
        self.grants = DbGrants(self.db, config.idle_s)
        event("clinic_opened", database=safe_url(self.db.url).split("?")[0].split("/")[0])

    def visit_open(self, visit_id: str) -> bool:
        """Whether a grant's room may be reopened: its visit exists and is not closed."""
        with self.db.session() as s:
            state = s.scalar(sa.select(schema.Visit.state).where(schema.Visit.id == visit_id))
        return state is not None and state != "closed"

    def close(self) -> None:
        self.db.dispose()


class ClinicServer:
    def __init__(self, config: ClinicConfig) -> None:
        from vrmi.clinic.annotations import AnnotationApi
        from vrmi.clinic.api import ClinicianApi
        from vrmi.clinic.device_api import DeviceApi
        from vrmi.clinic.tus import TusApi

        self.config = config
        self.clinic = Clinic(config)
        hosts = tuple(h for h in (config.host, config.public_host) if h and h not in ("0.0.0.0", "::"))
        cert, key = ((config.cert, config.key) if config.cert and config.key
                     else ensure_self_signed(config.data / "tls", hosts=hosts))
        self.tus = TusApi(self)  # the page's resumable uploads (#15)
        self.keeper = VisitKeeper(self.clinic)
        self.registry = Registry(config.device_ttl_s, blob_memory=config.upload_memory,
                                 grants=self.clinic.grants, keeper=self.keeper,
                                 may_reopen=self.clinic.visit_open, on_open=self._opened)
        self.relay = RelayServer(cert, key, config.host, config.port, self.registry,
                                 public_host=config.public_host, limits=config.limits,
                                 trusted_proxies=config.trusted_proxies, room_api=False,
                                 routes=ClinicianApi(self).routes() + DeviceApi(self).routes()
                                 + self.tus.routes() + AnnotationApi(self).routes())
        self.quic: QuicRelay | None = None
        self.fanout: Fanout | None = None  # with a broker: rooms shared by the instances
        self._loading: set[asyncio.Task[None]] = set()  # blobs of jobs ended elsewhere
        self.recorder = LiveRecorder(self.clinic)
        self.presence = VisitPresence(self.clinic, self.registry, self.recorder)
        self.fits = LiveFits(self.registry, recorder=self.recorder)  # the browser's landmarks, fitted here
        self._sweeper: asyncio.Task | None = None
        self.jobs = JobRunner(self.clinic, partial(make_pool, config.scheduler,
                                                   config.scheduler_tls, config.job_workers),
                              on_result=self._job_result)

    def _job_result(self, visit_id: str, blobs: dict[str, bytes], stream: object) -> None:
        """A job's page blobs to its visit's room, if open here (else they are restored when it
        opens): a doctor watching sees the processed recording without reloading."""
        room = self.registry.rooms.get(visit_id)
        if room is not None:
            room.adopt(blobs, stream)
        if self.fanout is not None:  # a doctor watching through another instance sees it too
            self.fanout.job_done(visit_id)

    def _job_elsewhere(self, room: Room) -> None:
        """Another instance's job of this room's visit ended: its blobs, from the records."""
        async def load() -> None:
            try:
                blobs, stream = await asyncio.to_thread(self._job_blobs, room.id)
            except Exception as e:  # the room keeps what it has; reopened, it restores them
                event("job_blobs_not_loaded", logging.WARNING, room=room.id, error=type(e).__name__)
                return
            if not room.closed:
                room.adopt(blobs, stream)
        task = asyncio.get_running_loop().create_task(load())
        self._loading.add(task)
        task.add_done_callback(self._loading.discard)

    def _job_blobs(self, visit_id: str) -> tuple[dict[str, bytes], object]:
        with self.clinic.db.session() as s:
            stream = s.scalar(sa.select(schema.Visit.stream).where(schema.Visit.id == visit_id))
        return self.keeper.restore(visit_id), stream

    def _opened(self, room: Room) -> None:
        room.observers.append(self.recorder)
        self.presence.opened(room)
        room.fitter = self.fits
        if self.fanout is not None:
            self.fanout.open(room)

    async def start(self) -> int:
        if self.config.broker:
            self.fanout = Fanout(await NatsBroker.connect(self.config.broker))
            self.fanout.on_job = self._job_elsewhere
            await self.fanout.start()
        self.recorder.recover()  # takes a crash cut, kept before anything new comes in
        await self.jobs.start()
        port = await self.relay.start()
        await self.presence.start()
        if self.config.retention_days is not None:
            self._sweeper = asyncio.create_task(self._retention(self.config.retention_days))
        if self.config.quic:
            self.quic = QuicRelay(self.relay)
            await self.quic.start()
        with self.clinic.db.session() as s:
            audit.record(s, "system", "server_started", detail={"port": port})
        return port

    async def _retention(self, days: float) -> None:
        while True:
            try:
                n = await asyncio.to_thread(expire, self.clinic.db, self.clinic.objects, days)
                if n:
                    event("retention_deleted", recordings=n, days=days)
            except Exception as e:  # a failed sweep must not end the loop; the next one retries
                event("retention_failed", logging.ERROR, error=type(e).__name__)
            await asyncio.sleep(SWEEP_S)

    async def stop(self) -> None:
        if self._sweeper is not None:
            self._sweeper.cancel()
        if self.quic:
            self.quic.stop()
        await self.relay.stop()
        self.recorder.finish_all()
        await self.presence.stop()
        self.fits.close()
        if self.fanout is not None:
            await self.fanout.stop()
            await self.fanout.broker.close()
        await self.jobs.stop()
        # A job's blobs still loading from the records read the database: it closes after them.
        await asyncio.gather(*self._loading, return_exceptions=True)
        self.clinic.close()

    async def video_uploaded(self, recording_id: str, options: dict | None = None, *,
                             actor: str = "system") -> dict:
        """An uploaded video (a recording of kind "video") is whole: its processing job,
        queued (jobs.enqueue; options: jobwork.JobOptions as a dict) -> the job as JSON."""
        from vrmi.clinic import access, jobs

        def work() -> dict:
            with access.session(self.clinic.db) as s:
                return jobs.job_json(jobs.enqueue(s, recording_id, options, actor=actor))

        job = await asyncio.to_thread(work)
        self.jobs.wake()
        return job

    async def read_object(self, key: str) -> bytes:
        """A stored object, opened; one that fails its authentication tag is never served."""
        from vrmi.clinic.vault import TamperedError

        try:
            return await asyncio.to_thread(self.clinic.objects.read, key)
        except TamperedError as e:
            raise await self.object_tampered(key) from e

    async def object_tampered(self, key: str) -> web.HTTPException:
        """An object failed its authentication tag: logged, audited -> the answer to give."""
        from vrmi.clinic.http import fail

        event("object_tampered", logging.ERROR, object=key)

        def work() -> None:
            with self.clinic.db.session() as s:
                audit.record(s, "system", "object_tampered", outcome="failed", detail={"object": key})

        await asyncio.to_thread(work)
        return fail(500, "this recording is damaged in storage and cannot be shown; "
                         "the clinic's administrator has been told")

    async def end_room(self, visit_id: str, reason: bytes) -> None:
        """End a visit's live room: its grants revoked, its connections closed."""
        room = self.registry.rooms.get(visit_id)
        self.clinic.grants.revoke(visit_id, "patient")
        self.clinic.grants.revoke(visit_id, "doctor")
        if room is not None:
            self.registry.close_room(room)
            await self.relay.end_connections(room, reason)

    @property
    def base_url(self) -> str:
        return self.relay.base_url

    def invite_link(self, secret: str) -> str:
        return f"{self.relay.base_url}/join#invite={secret}&fp={self.relay.fingerprint}"
