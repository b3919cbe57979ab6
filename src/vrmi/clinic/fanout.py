"""The bridge between this instance's rooms and a Broker: one room, many server instances.

A room opened here (Fanout.open) is its observer (streaming.observer.RoomObserver) and
subscribes to its subjects. What crosses, by kind:

    pose              each accepted pose frame of the patient connected here, as it came
    state             this instance's own state message of the room: on every change, and
                      every heartbeat_s while the patient is connected here
    notice            another control message to the doctors (notice_in_state: one a later
                      state message tells too, a blob stored)
    sync              sent once a room is subscribed here: "tell me this room"; an instance
                      the patient has sent its hello to answers with its state and, as
                      `latest`, its latest pose
    latest            that answer's pose, taken only by a room that has none yet
    job               a job of the room's visit has stored its page's blobs (no payload: each
                      instance reads them from the clinic's records, Fanout.on_job)

What arrives goes to the doctors here through Room.remote_*, which never publish again. The
state a room shows from elsewhere: each instance's last one is kept; the newest with the
patient live wins, else the newest; an instance whose live patient is not heard of for
three heartbeats (it crashed, or it is cut off from the broker) is shown as offline. So a
doctor joining on an instance the patient is not on gets the stream header, live or
offline, and the latest pose at once when the room was open here, or as soon as the sync is
answered when it has just been opened. Every instance runs the same heartbeat_s.

A room's closing does not cross: each instance closes its own room when its grants say so
(grants kept in the database end everywhere at once), so one instance forgetting a room it
no longer serves cannot tell another's doctors that the room closed. The relay closes a room
before telling its doctors (`closed`): that notice ends the room's subscription here.

The relay's event loop never waits on the broker: what a room sends goes into a bounded
outbox (outbox messages; past that, dropped and counted) that one task publishes in order.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import Counter
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any

from vrmi.clinic.broker import Broker, Subscription
from vrmi.streaming import wire
from vrmi.streaming.errors import WireError
from vrmi.streaming.log import event
from vrmi.streaming.rooms import Room

HEARTBEAT_S = 5.0
SILENT_BEATS = 3  # a live patient's instance not heard of for this many beats: shown offline
OUTBOX = 1024  # messages waiting for the broker, all rooms together
NOTICES = {"notice": False, "notice_in_state": True}  # kind -> in_state


@dataclass
class _Heard:
    """The last state message one other instance published of a room."""

    message: bytes
    live: bool
    at: float  # time.monotonic()


def _offline(message: bytes) -> bytes:
    state = wire.decode_control(message)
    return wire.encode_control({**state, "patient": "offline"})


class Fanout:
    """broker: where the rooms' messages cross (broker.LocalBroker: nowhere); heartbeat_s:
    how often the state of a room whose patient is here is published again; outbox: how
    many messages may wait for the broker before the newest are dropped. on_job(room): a job
    of the room's visit ended on another instance (the clinic's server loads its blobs)."""

    def __init__(self, broker: Broker, heartbeat_s: float = HEARTBEAT_S,
                 outbox: int = OUTBOX) -> None:
        self.broker, self.heartbeat_s = broker, heartbeat_s
        self.on_job: Callable[[Room], None] = lambda room: None
        self.rooms: dict[str, Room] = {}
        self.stats: Counter[str] = Counter()  # in:KIND, out:KIND, dropped, failed, rejected
        self._subscriptions: dict[str, asyncio.Task[Subscription | None]] = {}
        self._heard: dict[str, dict[str, _Heard]] = {}  # room id -> instance id -> state
        self._out: asyncio.Queue[tuple[str, str, bytes]] = asyncio.Queue(outbox)
        self._tasks: set[asyncio.Task[Any]] = set()

    def _spawn(self, work: Coroutine[Any, Any, Any]) -> asyncio.Task[Any]:
        task = asyncio.get_running_loop().create_task(work)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def start(self) -> None:
        self._spawn(self._pump())
        self._spawn(self._heartbeat())

    async def stop(self) -> None:
        """Close every room's subscription and stop publishing (the broker stays open)."""
        await asyncio.gather(*(self.close(room) for room in list(self.rooms.values())))
        for task in list(self._tasks):
            task.cancel()

    # --- rooms -------------------------------------------------------------------------

    def open(self, room: Room) -> asyncio.Task[Subscription | None]:
        """Relay room across instances from now on -> a task done once its subjects are
        subscribed and the other instances asked for its state (await it or not)."""
        if room.id in self._subscriptions:
            return self._subscriptions[room.id]
        self.rooms[room.id] = room
        room.observers.append(self)
        task = self._subscriptions[room.id] = self._spawn(self._subscribe(room))
        return task

    async def _subscribe(self, room: Room) -> Subscription | None:
        try:
            subscription = await self.broker.subscribe(
                room.id, lambda kind, origin, payload: self._received(room, kind, origin, payload))
            await self.broker.publish(room.id, "sync", b"")
        except Exception as e:  # the broker is gone: the room still serves its own doctors
            event("broker_subscribe_failed", logging.WARNING, room=room.id, error=type(e).__name__)
            return None
        return subscription

    def close(self, room: Room) -> asyncio.Task[None]:
        """Stop relaying room -> a task done once its subscription has ended."""
        if self.rooms.get(room.id) is room:
            del self.rooms[room.id]
            room.observers.remove(self)
        self._heard.pop(room.id, None)
        return self._spawn(self._unsubscribe(self._subscriptions.pop(room.id, None)))

    async def _unsubscribe(self, subscribing: asyncio.Task[Subscription | None] | None) -> None:
        subscription = await subscribing if subscribing is not None else None
        if subscription is not None:
            try:
                await subscription.unsubscribe()
            except Exception as e:  # the broker is gone: so is the subscription
                event("broker_unsubscribe_failed", logging.WARNING, error=type(e).__name__)

    # --- out: the streaming.observer.RoomObserver of the rooms opened here -------------

    def pose(self, room_id: str, frame: bytes) -> None:
        self._send(room_id, "pose", frame)

    def state(self, room_id: str, message: bytes) -> None:
        self._send(room_id, "state", message)

    def notice(self, room_id: str, message: bytes, in_state: bool) -> None:
        room = self.rooms.get(room_id)
        if room is not None and room.closed:  # its `closed` does not cross (see above)
            self.close(room)
            return
        self._send(room_id, "notice_in_state" if in_state else "notice", message)

    def job_done(self, room_id: str) -> None:
        """A job of this visit stored its blobs here: the room's other instances load them."""
        self._send(room_id, "job", b"")

    def _send(self, room_id: str, kind: str, payload: bytes) -> None:
        try:
            self._out.put_nowait((room_id, kind, payload))
        except asyncio.QueueFull:
            self.stats["dropped"] += 1

    async def _pump(self) -> None:
        while True:
            room_id, kind, payload = await self._out.get()
            try:
                await self.broker.publish(room_id, kind, payload)
                self.stats[f"out:{kind}"] += 1
            except Exception as e:  # one failed publish must not end the others
                self.stats["failed"] += 1
                event("broker_publish_failed", logging.WARNING, room=room_id, error=type(e).__name__)

    async def _heartbeat(self) -> None:
        while True:
            await asyncio.sleep(self.heartbeat_s)
            self.beat()

    def beat(self) -> None:
        """Publish the state of each room whose patient is here again; show as offline the
        instances whose live patient has not been heard of for SILENT_BEATS beats."""
        now = time.monotonic()
        for room in list(self.rooms.values()):
            if room.patient is not None:
                self._send(room.id, "state", room.state_message())
            for heard in self._heard.get(room.id, {}).values():
                if heard.live and now - heard.at > SILENT_BEATS * self.heartbeat_s:
                    heard.live, heard.message = False, _offline(heard.message)
            self._show(room)

    # --- in: from the same room on the other instances ---------------------------------

    def _received(self, room: Room, kind: str, origin: str, payload: bytes) -> None:
        if self.rooms.get(room.id) is not room:  # closed here while this was on its way
            return
        try:
            if kind in ("pose", "latest"):
                if wire.message_type(payload) != wire.POSE:
                    raise WireError("broker: a pose that is not a pose frame")
                if kind == "pose" or room.latest_pose is None:
                    room.remote_pose(payload)
            elif kind == "state":
                self._heard_state(room, origin, payload)
            elif kind in NOTICES:
                wire.decode_control(payload)
                room.remote_notice(payload, NOTICES[kind])
            elif kind == "sync":
                self._answer(room)
            elif kind == "job":
                self.on_job(room)
            else:
                raise WireError("broker: unknown message kind")
            self.stats[f"in:{kind}"] += 1
        except WireError as e:  # from one of our own instances: a version apart, or a bug
            self.stats["rejected"] += 1
            event("broker_message_rejected", logging.WARNING, room=room.id,
                  error=str(e).split(":")[0])

    def _heard_state(self, room: Room, origin: str, message: bytes) -> None:
        state = wire.decode_control(message)
        if state["kind"] != "state":
            raise WireError("broker: a state that is not a state message")
        heard = _Heard(message, state.get("patient") == "live", time.monotonic())
        self._heard.setdefault(room.id, {})[origin] = heard
        self._show(room)

    def _show(self, room: Room) -> None:
        """The state the doctors here see from elsewhere: the newest live one, else the newest."""
        heard = list(self._heard.get(room.id, {}).values())
        newest = max([h for h in heard if h.live] or heard, key=lambda h: h.at, default=None)
        message = newest.message if newest is not None else None
        if message != room.remote_state_message:
            room.remote_state(message)

    def _answer(self, room: Room) -> None:
        """Another instance opened the room: what this one knows, if the patient was here."""
        if room.stream is None:
            return
        self._send(room.id, "state", room.state_message())
        if room.latest_pose is not None:
            self._send(room.id, "latest", room.latest_pose)
