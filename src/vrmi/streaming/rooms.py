"""Inspection rooms: who may enter (tokens), and what a room holds and relays.

Transport-free: the WebSocket and QUIC handlers in server.py and quic_relay.py
feed raw messages in and send out what comes back, so both legs share one
set of rules. Where the grants are kept (grants.py) and where a room's blobs are
kept besides memory (a `BlobKeeper`) are the clinic's server's to choose.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections import Counter
from typing import Any, Protocol

from vrmi.streaming import wire
from vrmi.streaming.blobs import Blob, BlobKeeper, BlobMemory, Partial
from vrmi.streaming.errors import BlobRefused, WireError
from vrmi.streaming.landmarks import LandmarkFitter, decode_landmarks
from vrmi.streaming.limits import (
    MAX_FPS,
    MAX_JOINTS,
    MAX_NAME,
    MAX_POSE_JOINTS,
    MAX_STREAM_JSON,
)
from vrmi.streaming.log import event
from vrmi.streaming.observer import RoomObserver
from vrmi.streaming.outbox import Viewer

PATIENT, DOCTOR = "patient", "doctor"
STREAM_FIELDS = ("hand_model", "side", "joint_names", "moving", "fps")


def now_us() -> int:
    """The server's clock, which every capture timestamp is expressed in."""
    return time.time_ns() // 1000


class Connection(Protocol):
    """An open patient or doctor connection, as the relay ends it: a WebSocket, or QUIC's."""

    async def close(self, *, code: int = ..., message: bytes = ...) -> object: ...


class Room:
    """The latest stream header, pose and blobs of one patient, and its doctors."""

    def __init__(self, room_id: str, memory: BlobMemory | None = None,
                 keeper: BlobKeeper | None = None) -> None:
        self.id = room_id
        self.memory = memory or BlobMemory()
        self.keeper = keeper
        self.closed = False  # drop_blobs() ran: late messages must not hold memory again
        # A connected patient pings every 2 s: uploads go idle only once it has gone.
        self._patient_heard = time.monotonic()
        self.created = time.time()
        self.stream: dict[str, Any] | None = None
        self.latest_pose: bytes | None = None
        self.blobs: dict[str, Blob] = {}
        self._partial: dict[tuple[str, bytes], Partial] = {}
        self.viewers: set[Viewer] = set()
        self.patient: Connection | None = None  # the live patient connection, one at a time
        # Every open connection (patient and doctors) -> (its token, its scope), so that
        # closing the room, or a token's revocation or expiry, can end it.
        self.connections: dict[Connection, tuple[str | None, str]] = {}
        self.stats: Counter = Counter()
        self._last_seq: int | None = None
        # Who else hears the room (observer.py): other server instances, the live recorder.
        self.observers: list[RoomObserver] = []
        self.fitter: LandmarkFitter | None = None  # the server fits landmarks (landmarks.py)
        self.remote_state_message: bytes | None = None  # the state another instance relays

    # --- doctors -----------------------------------------------------------------------

    def join(self) -> Viewer:
        """A new doctor: gets the room's state and latest pose at once."""
        v = Viewer()
        self.viewers.add(v)
        v.push_state(self.shown_state())
        if self.latest_pose is not None:
            v.push_pose(self.latest_pose)
        return v

    def leave(self, v: Viewer) -> None:
        self.viewers.discard(v)
        self.stats["poses_replaced"] += v.replaced

    def state_message(self) -> bytes:
        return wire.encode_control({
            "kind": "state",
            "patient": "live" if self.patient is not None else
                       ("offline" if self.stream is not None else "waiting"),
            "stream": self.stream,
            "blobs": {k: {"sha256": b.digest, "size": len(b.data)} for k, b in self.blobs.items()},
        })

    def shown_state(self) -> bytes:
        """This room's own state while the patient is connected here, else another instance's."""
        if self.patient is None and self.remote_state_message is not None:
            return self.remote_state_message
        return self.state_message()

    def broadcast(self, message: bytes, in_state: bool = False) -> None:
        for o in self.observers:
            o.notice(self.id, message, in_state)
        self.remote_notice(message, in_state)

    def broadcast_state(self) -> None:
        for o in self.observers:
            o.state(self.id, self.state_message())
        self.remote_state(self.remote_state_message)  # the state the doctors here see, again

    def remote_pose(self, frame: bytes) -> None:
        """remote_*: from another instance (observer.py) to the doctors here, never back out;
        while the patient is connected here, its own poses and state win."""
        if self.patient is None:
            self._send_pose(frame)

    def remote_state(self, message: bytes | None) -> None:
        """message: the state another instance tells; None: none tells one any more."""
        self.remote_state_message = message
        shown = self.shown_state()
        for v in self.viewers:
            v.push_state(shown)

    def remote_notice(self, message: bytes, in_state: bool = False) -> None:
        for v in self.viewers:
            v.push_control(message, in_state)

    def on_doctor_message(self, data: bytes) -> list[bytes]:
        """A doctor may only ping (for clock sync); anything else is counted and ignored."""
        try:
            if wire.message_type(data) == wire.CONTROL:
                msg = wire.decode_control(data)
                if msg["kind"] == "ping":
                    return [pong(msg)]
            raise WireError("doctor: only pings are accepted")
        except WireError as e:
            self.reject(e)
            return []

    # --- the patient ---------------------------------------------------------------------

    def attach_patient(self, conn: Connection) -> Connection | None:
        """conn becomes the room's publisher; returns the one it replaces, if any."""
        old, self.patient = self.patient, conn
        self._last_seq = None  # a new connection may restart its sequence numbers
        self.broadcast_state()
        return old

    def detach_patient(self, conn: Connection) -> None:
        if self.patient is conn:
            self.patient = None
            self.broadcast_state()

    @property
    def receiving(self) -> bool:
        """Whether the connected patient is sending a blob (an upload under way)."""
        return self.patient is not None and bool(self._partial)

    def reject(self, error: Exception) -> None:
        # "pose frame: truncated ..." -> counted under "pose frame"
        self.stats["rejected"] += 1
        self.stats["rejected:" + str(error).split(":")[0]] += 1

    def on_patient_message(self, data: bytes) -> list[bytes]:
        """One message from the publisher -> the replies to send it. Never raises on bad input."""
        if self.closed:  # while its connections are being ended
            return []
        self._patient_heard = time.monotonic()
        try:
            kind = wire.message_type(data)
            if kind == wire.POSE:
                self._pose(data)
                return []
            if kind == wire.CHUNK:
                return self._chunk(data)
            if kind == wire.LANDMARKS:
                self._landmarks(data)
                return []
            return self._control(wire.decode_control(data))
        except WireError as e:
            self.reject(e)
            return []

    def _landmarks(self, data: bytes) -> None:
        m = decode_landmarks(data)
        if self.fitter is None:
            raise WireError("landmarks: this relay does not fit poses; send pose frames")
        self.stats["landmarks_in"] += 1
        self.fitter.landmarks(self.id, m)

    # --- what the server makes of the patient's landmarks (landmarks.LandmarkFitter) -------

    def server_hello(self, stream: dict[str, Any]) -> None:
        self._control({"kind": "hello", "stream": stream})

    def server_pose(self, frame: bytes) -> None:
        try:
            self._pose(frame)
        except WireError as e:
            self.reject(e)

    def server_blob(self, name: str, data: bytes) -> None:
        """A blob the server made (the fitted hand's model): kept and told as an upload is."""
        digest = hashlib.sha256(data).digest()
        if not self.memory.reserve(len(data)):
            self.reject(WireError(f"server blob: no memory for the {name}"))
            return
        part = self._partial[(name, digest)] = Partial(len(data), 1)
        part.chunks[0] = data
        self._complete(name, digest, part)

    def restore_stream(self, stream: object) -> None:
        """The stream a patient's hello set before this room was last closed (a restart): the
        doctors bind the stored recording's hand to its joints before the patient is back. A
        hello from the patient replaces it; a stored one that fails the hello's checks is dropped."""
        if self.stream is None:
            try:
                self.stream = _check_stream(stream)
            except WireError as e:
                self.reject(e)

    def _pose(self, data: bytes) -> None:
        pose = wire.decode_pose(data)
        if self.stream is None:
            raise WireError("pose frame: before the stream's hello")
        for hand in (pose, pose.second):  # the second hand shares the first's skeleton
            if hand is not None and hand.tracked and len(hand.quats) != len(self.stream["moving"]):
                raise WireError(f"pose frame: {len(hand.quats)} joints, the stream sends "
                                f"{len(self.stream['moving'])}")
        # Datagrams may arrive out of order: an older frame than the newest is stale.
        if self._last_seq is not None and (self._last_seq - pose.seq) % 2**32 < 2**31:
            self.stats["poses_stale"] += 1
            return
        self._last_seq = pose.seq
        self.stats["poses_in"] += 1
        self._send_pose(frame := bytes(data))
        for o in self.observers:
            o.pose(self.id, frame)

    def _send_pose(self, frame: bytes) -> None:
        self.latest_pose = frame
        for v in self.viewers:
            v.push_pose(frame)

    def _chunk(self, data: bytes) -> list[bytes]:
        c = wire.decode_chunk(data)  # a chunk that fails its hash is discarded here
        part = self._partial.get((c.blob, c.digest))
        if part is None:
            raise WireError(f"chunk: {c.blob} was not offered")
        if part.size != c.size:
            raise WireError(f"chunk: size {c.size} differs from the offer's {part.size}")
        if c.index not in part.chunks and self.keeper is not None:
            self.keeper.chunk(self.id, c.blob, c.digest.hex(), c.index, c.data)
        part.chunks[c.index] = c.data
        if part.missing():
            return []
        return self._complete(c.blob, c.digest, part)

    def _complete(self, name: str, digest: bytes, part: Partial) -> list[bytes]:
        """Every chunk is in: check the whole, have it kept, and tell the patient."""
        del self._partial[(name, digest)]
        whole = b"".join(part.chunks[i] for i in range(part.count))
        if hashlib.sha256(whole).digest() != digest:
            # Discarded, and asked for again: every chunk, into a fresh partial.
            self.reject(WireError(f"chunk: {name} does not match its SHA-256 when whole"))
            fresh = self._partial[(name, digest)] = Partial(part.size, part.count)
            return [wire.encode_control({"kind": "need", "blob": name, "sha256": digest.hex(),
                                         "missing": fresh.missing()})]
        if self.keeper is not None:
            try:  # acknowledged only once it is kept: a full disk refuses it, loses nothing
                self.keeper.stored(self.id, name, digest.hex(), whole)
            except BlobRefused as e:
                self.memory.release(part.size)
                self.stats["blobs_refused"] += 1
                return [wire.encode_control({"kind": "refused", "blob": name,
                                             "sha256": digest.hex(), "reason": str(e)})]
        self._hold(name, digest.hex(), whole)
        self.stats[f"blobs_stored:{name}"] += 1
        return [wire.encode_control({"kind": "stored", "blob": name, "sha256": digest.hex()})]

    def _hold(self, name: str, digest: str, data: bytes) -> None:
        """A whole, kept blob (its bytes reserved) in place of the last, told to the doctors."""
        old = self.blobs.get(name)
        self.blobs[name] = Blob(digest, data)
        if old is not None:
            self.memory.release(len(old.data))
        self.broadcast(wire.encode_control({"kind": "blob", "blob": name, "sha256": digest,
                                            "size": len(data)}), in_state=True)

    def adopt(self, blobs: dict[str, bytes], stream: object) -> None:
        """Blobs the server keeps already (a clinic job's result), held and told as a stored
        upload is, not kept again. stream: the joints they are bound with, taken unless a
        patient is connected (its hello's joints win)."""
        if self.patient is None:
            try:
                self.stream = _check_stream(stream)
            except WireError as e:
                self.reject(e)
                return
        for name, data in blobs.items():
            if self.memory.reserve(len(data)):
                self._hold(name, hashlib.sha256(data).hexdigest(), data)
            else:
                self.reject(WireError(f"job result: no memory for the {name}"))
        self.broadcast_state()

    def _control(self, msg: dict[str, Any]) -> list[bytes]:
        kind = msg["kind"]
        if kind == "ping":  # the patient's pong says how many doctors watch here
            return [pong(msg, viewers=len(self.viewers))]
        if kind == "hello":
            self.stream = _check_stream(msg.get("stream"))
            self._last_seq = None
            self.broadcast_state()
            return []
        if kind == "offer":
            return self._offer(msg)
        raise WireError(f"control: unknown kind {kind!r}")

    def _offer(self, msg: dict[str, Any]) -> list[bytes]:
        """A blob the patient would send: reply with the chunks still needed (resume)."""
        name, size, digest_hex = msg.get("blob"), msg.get("size"), msg.get("sha256")
        if name not in wire.BLOB_KINDS or not isinstance(size, int) or not 0 <= size <= wire.MAX_BLOB:
            raise WireError("control: offer needs a known blob and a size within limits")
        if not isinstance(digest_hex, str):
            digest_hex = ""
        try:
            digest = bytes.fromhex(digest_hex)
        except ValueError:
            digest = b""
        if len(digest) != 32:
            raise WireError("control: offer needs a hex SHA-256")
        have = self.blobs.get(name)
        key = (name, digest)
        # One pending version per blob: offering another (the stored one too) drops the older.
        for k in [k for k in self._partial if k[0] == name and k != key]:
            self.memory.release(self._partial.pop(k).size)
        if have is not None and have.digest == digest_hex:
            missing: list[int] = []
        else:
            if key not in self._partial:
                if not self.memory.reserve(size):
                    return [self._refuse(name, digest_hex, size)]
                part = self._partial[key] = Partial(size, wire.chunk_count(size))
                if self.keeper is not None:  # what arrived before a restart
                    kept = self.keeper.resume(self.id, name, digest_hex, size)
                    part.chunks.update((i, d) for i, d in kept.items() if 0 <= i < part.count)
                    if not part.missing():
                        return self._complete(name, digest, part)
            missing = self._partial[key].missing()
        return [wire.encode_control({"kind": "need", "blob": name, "sha256": digest_hex,
                                     "missing": missing})]

    def _refuse(self, name: str, digest_hex: str, size: int) -> bytes:
        """The answer to an offer the relay's memory cannot hold. The patient learns why, not
        how much the relay holds (that would tell of other rooms); the operator's log says."""
        self.stats["blobs_refused"] += 1
        event("blob_refused", logging.WARNING, room=self.id, blob=name, bytes=size,
              used=self.memory.used, limit=self.memory.limit)
        if size > self.memory.limit:
            reason = f"larger than this relay takes for uploads ({self.memory.limit / 2**20:g} MiB)"
        else:
            reason = "the relay's memory for uploads is full; try again later"
        return wire.encode_control({"kind": "refused", "blob": name, "sha256": digest_hex,
                                    "reason": reason})

    def drop_idle_partials(self, idle_s: float) -> None:
        """Give back the memory of the blobs still arriving when the patient has sent nothing
        for idle_s: it has gone and not come back to resume them (each waits its turn behind
        the others while it is there)."""
        if time.monotonic() - self._patient_heard > idle_s:
            for k in list(self._partial):
                self.memory.release(self._partial.pop(k).size)

    def drop_blobs(self) -> None:
        """Forget every blob, stored or arriving, and give their memory back (the room closes);
        messages from here on are ignored."""
        self.closed = True
        self.memory.release(sum(len(b.data) for b in self.blobs.values())
                            + sum(p.size for p in self._partial.values()))
        self.blobs.clear()
        self._partial.clear()


def pong(ping: dict[str, Any], **more: Any) -> bytes:
    t = ping.get("t")
    return wire.encode_control({"kind": "pong", "t": t if isinstance(t, (int, float)) else None,
                                "server_us": now_us(), **more})


def _is_name(value: object) -> bool:
    return isinstance(value, str) and 0 < len(value) <= MAX_NAME


def _check_stream(stream: object) -> dict[str, Any]:
    """The hello's stream, checked whole: every state message carries it, so one that could
    not fit a control message would keep every doctor out of the room."""
    if not isinstance(stream, dict) or any(k not in stream for k in STREAM_FIELDS):
        raise WireError(f"control: hello needs a stream with {', '.join(STREAM_FIELDS)}")
    names, moving, fps = stream["joint_names"], stream["moving"], stream["fps"]
    if not isinstance(names, list) or not 0 < len(names) <= MAX_JOINTS or not all(map(_is_name, names)):
        raise WireError(f"control: hello's joint_names are not 1 to {MAX_JOINTS} names of 1 to "
                        f"{MAX_NAME} characters")
    # type() is int: a JSON true is not a joint index.
    if (not isinstance(moving, list) or len(moving) > MAX_POSE_JOINTS
            or not all(type(j) is int and 0 <= j < len(names) for j in moving)
            or len(set(moving)) != len(moving)):
        raise WireError("control: hello's moving are not distinct indices into joint_names")
    if type(fps) not in (int, float) or not 0 < fps <= MAX_FPS:
        raise WireError(f"control: hello's fps is not a number in (0, {MAX_FPS:g}]")
    if not _is_name(stream["hand_model"]):
        raise WireError(f"control: hello's hand_model is not a name of 1 to {MAX_NAME} characters")
    if stream["side"] not in ("right", "left"):
        raise WireError("control: hello's side is not right or left")
    checked = {k: stream[k] for k in STREAM_FIELDS}
    # Escaped non-ASCII names can still pass the limit the counts above set.
    if len(json.dumps(checked, separators=(",", ":"))) > MAX_STREAM_JSON:
        raise WireError(f"control: hello's stream is over {MAX_STREAM_JSON} bytes")
    return checked
