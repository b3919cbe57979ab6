"""Reading a session file: an MCAP container with a header, one pose per frame, blobs and
a summary.

The layout of every channel is in docs/session.md. Every message is JSON; the
reader streams the file record by record, so a file whose writer died part-way
still yields every chunk that reached the disk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from mcap.records import Channel, Message
from mcap.well_known import MessageEncoding

from vrmi import limits
from vrmi.recording import codec
from vrmi.recording.container import MCAP_MAGIC, Scan, messages
from vrmi.recording.errors import SessionError
from vrmi.records import AngleFrame, MeshSessionHeader, PoseFrame, SessionHeader

__all__ = ["AngleSeries", "Session", "SessionError", "open_session"]


def _not_session(path: Path, why: str) -> SessionError:
    return SessionError(f"{path}: not a vrmi session ({why})")


def _check_magic(path: Path) -> None:
    try:
        with open(path, "rb") as file:
            head = file.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise _not_session(path, "no such file") from None
    except IsADirectoryError:
        raise _not_session(path, "it is a directory") from None
    except OSError as exc:
        raise _not_session(path, exc.strerror or str(exc)) from exc
    if not head:
        raise _not_session(path, "the file is empty")
    if head != MCAP_MAGIC:
        raise _not_session(path, "truncated inside the MCAP magic" if MCAP_MAGIC.startswith(head)
                           else "not an MCAP file")


def _why(exc: Exception) -> str:
    return f"missing field {exc}" if isinstance(exc, KeyError) else f"{type(exc).__name__}: {exc}"


def _json(path: Path, channel: Channel, message: Message) -> dict:
    """The JSON object a message carries, within its channel's limits (vrmi.limits)."""
    if channel.message_encoding != MessageEncoding.JSON:
        raise SessionError(f"{path}: {channel.topic} has message encoding "
                           f"{channel.message_encoding[:32]!r}, expected json")
    try:
        value = limits.load_json(message.data, codec.max_message_bytes(channel.topic))
    except ValueError as exc:
        raise _damaged(path, channel, message, exc) from exc
    if not isinstance(value, dict):
        raise _damaged(path, channel, message, ValueError("not a JSON object"))
    return value


def _damaged(path: Path, channel: Channel, message: Message, exc: Exception) -> SessionError:
    return SessionError(f"{path}: damaged {channel.topic} message at "
                        f"{message.log_time / 1e9:.3f} s ({_why(exc)})")


@dataclass(frozen=True)
class AngleSeries:
    """A session's /vrmi/angles channel, frame by frame beside its poses (N frames, A angles)."""

    names: tuple[str, ...]  # (A,)
    degrees: np.ndarray  # (N, A) clinical degrees; NaN where lost or where no angles were stored
    confidence: np.ndarray  # (N, A) in [0, 1]; 0 there
    stored: np.ndarray  # (N,) bool: the frame has an angles message


def _angle_series(path: Path, frames: list[PoseFrame], angles: list[AngleFrame]) -> AngleSeries | None:
    """The angles aligned with the frames by index; SessionError for angles of no frame or of
    other names than the first's."""
    if not angles:
        return None
    names = angles[0].names
    at = {f.index: i for i, f in enumerate(frames)}
    degrees = np.full((len(frames), len(names)), np.nan)
    conf = np.zeros((len(frames), len(names)))
    stored = np.zeros(len(frames), dtype=bool)
    for a in angles:
        if a.names != names:
            raise SessionError(f"{path}: damaged session (the angles of frame {a.index} are not "
                               f"those of frame {angles[0].index})")
        i = at.get(a.index)
        if i is None:
            raise SessionError(f"{path}: damaged session (angles of frame {a.index}, which has no pose)")
        if a.degrees is not None:
            degrees[i] = a.degrees
        conf[i], stored[i] = a.confidence, True
    return AngleSeries(names, _frozen(degrees), _frozen(conf), _frozen(stored))


class Session:
    """A session read from disk: header, frames and summary in memory, blobs read on demand.

    N frames, J joints. Pose arrays are NaN where a frame has no value (untracked frames).
    A mesh-only session (header a MeshSessionHeader) has no frames.
    """

    def __init__(self, path: Path, header: SessionHeader | MeshSessionHeader, frames: list[PoseFrame],
                 summary: dict | None, blob_channels: tuple[str, ...], complete: bool,
                 angles: AngleSeries | None = None, second: Session | None = None) -> None:
        self.path = path
        # The second hand (since 1.3): a Session of its header, frames and angles, the file's
        # summary and blob channels; None when the recording shows one hand.
        self.second = second
        # The joint angles stored with the poses (since 1.2), or None: recompute them from the poses.
        self.angles = angles
        self.header = header
        self._frames = frames
        self.summary = summary
        self.blob_channels = blob_channels
        self.complete = complete

    def __len__(self) -> int:
        return len(self._frames)

    def hand_header(self) -> SessionHeader:
        """The header of a hand session; SessionError for a mesh-only one, which has no hand."""
        if isinstance(self.header, MeshSessionHeader):
            raise SessionError(f"{self.path}: a mesh-only session (from vrmi reconstruct): "
                               f"it holds meshes, no hand model or poses")
        return self.header

    def __repr__(self) -> str:
        state = "" if self.complete else ", incomplete"
        return f"Session({str(self.path)!r}, {len(self)} frames{state})"

    @property
    def frames(self) -> list[PoseFrame]:
        """All frames in file order (a new list each call)."""
        return list(self._frames)

    def frame(self, i: int) -> PoseFrame:
        """The i-th stored frame (a position, like a list index; not PoseFrame.index)."""
        return self._frames[i]

    def frame_at(self, time_s: float) -> PoseFrame:
        """The last frame whose time_s <= time_s; the first frame for earlier times."""
        if not self._frames:
            raise IndexError(f"{self.path}: the session has no frames")
        if not math.isfinite(time_s):
            raise ValueError(f"time_s must be finite, got {time_s}")
        i = int(np.searchsorted(self.times, time_s, side="right")) - 1
        return self._frames[max(i, 0)]

    @cached_property
    def times(self) -> np.ndarray:
        """(N,) capture times, seconds."""
        return _frozen(np.array([f.time_s for f in self._frames], dtype=np.float64))

    @cached_property
    def tracked(self) -> np.ndarray:
        """(N,) bool."""
        return _frozen(np.array([f.tracked for f in self._frames], dtype=bool))

    @cached_property
    def quats(self) -> np.ndarray:
        """(N, J, 4) local joint rotations (x, y, z, w)."""
        return _stack([f.quats for f in self._frames], (codec.n_joints(self.header), 4))

    @cached_property
    def translations(self) -> np.ndarray:
        """(N, 3) wrist positions, camera space, metres."""
        return _stack([f.translation for f in self._frames], (3,))

    @cached_property
    def keypoints2d(self) -> np.ndarray:
        """(N, 21, 2) detected keypoints, pixels."""
        return _stack([f.keypoints2d for f in self._frames], (codec.N_KEYPOINTS, 2))

    def blobs(self, channel: str) -> list[tuple[float, dict, bytes]]:
        """(time_s, meta, data) of every blob on channel, in file order; [] for an absent channel.

        Read from the file on each call, so large video channels stay out of memory until asked.
        """
        if channel in codec.RESERVED_TOPICS:
            raise SessionError(f"{self.path}: {channel} is not a blob channel")
        scan = Scan()
        blobs = []
        for ch, message in messages(self.path, scan):
            if ch.topic == channel:
                try:
                    blobs.append(codec.blob_from_json(_json(self.path, ch, message)))
                except (KeyError, TypeError, ValueError) as exc:
                    raise _damaged(self.path, ch, message, exc) from exc
        if self.complete and not scan.complete:
            raise SessionError(f"{self.path}: changed since it was opened ({scan.damage})")
        return blobs


def _frozen(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _stack(values: list[np.ndarray | None], shape: tuple[int, ...]) -> np.ndarray:
    """(N, *shape), NaN where values[i] is None; read-only because it is cached."""
    out = np.full((len(values), *shape), np.nan)
    for i, value in enumerate(values):
        if value is not None:
            out[i] = value
    return _frozen(out)


class _Hand:
    """One hand's header, frames and angles as open_session reads them."""

    def __init__(self, header: SessionHeader | MeshSessionHeader) -> None:
        self.header = header
        self.frames: list[PoseFrame] = []
        self.angles: list[AngleFrame] = []

    def take(self, path: Path, channel: Channel, message: Message, value: dict, pose: bool) -> None:
        """A pose (pose True) or angles message of this hand."""
        if not pose:
            self.angles.append(_angles(path, channel, message, value, len(self.angles)))
            return
        n_joints = codec.n_joints(self.header)
        if not n_joints:
            raise SessionError(f"{path}: damaged session (a {channel.topic} message in a "
                               f"mesh-only session)")
        if len(self.frames) == limits.MAX_FRAMES:
            raise SessionError(f"{path}: damaged session (more than {limits.MAX_FRAMES} frames)")
        try:
            self.frames.append(codec.frame_from_json(value, n_joints))
        except (KeyError, TypeError, ValueError) as exc:
            raise _damaged(path, channel, message, exc) from exc

    def session(self, path: Path, summary: dict | None, blob_channels: tuple[str, ...],
                complete: bool, second: Session | None = None) -> Session:
        angles = self.angles
        if not complete:  # the poses of the last angles may not have reached the disk
            known = {f.index for f in self.frames}
            angles = [a for a in angles if a.index in known]
        return Session(path, self.header, self.frames, summary, blob_channels, complete,
                       _angle_series(path, self.frames, angles), second)


def _second_header(path: Path, channel: Channel, message: Message, hands: list[_Hand]) -> _Hand:
    """The second hand, from its header message (since 1.3)."""
    if len(hands) > 1:
        raise SessionError(f"{path}: damaged session (a second {channel.topic} message)")
    if not codec.n_joints(hands[0].header):
        raise SessionError(f"{path}: damaged session (a second hand in a mesh-only session)")
    header = _read_header(path, channel, message)
    if not isinstance(header, SessionHeader):
        raise _damaged(path, channel, message, ValueError("the second hand's header is not a hand's"))
    return _Hand(header)


def open_session(path: str | Path, *, allow_incomplete: bool = False) -> Session:
    """Read a session file.

    A file whose writer did not finish (a .partial, or a cut-off copy) raises
    SessionError unless allow_incomplete, which returns the frames that reached the
    disk (Session.complete is then False).
    """
    path = Path(path)
    _check_magic(path)
    scan = Scan()
    hands: list[_Hand] = []  # the first hand's (or the meshes') header, then a second hand's
    summary: dict | None = None
    blob_channels: dict[str, None] = {}
    for channel, message in messages(path, scan):
        topic = channel.topic
        if not hands:
            if topic != codec.HEADER_TOPIC:
                raise _not_session(path, f"the first message is on {topic}, "
                                         f"not {codec.HEADER_TOPIC}")
            hands.append(_Hand(_read_header(path, channel, message)))
            continue
        if topic == codec.HEADER_TOPIC:
            raise SessionError(f"{path}: damaged session (a second {topic} message)")
        if topic not in codec.RESERVED_TOPICS:
            blob_channels[topic] = None
            continue
        if topic == codec.SECOND_HEADER_TOPIC:
            hands.append(_second_header(path, channel, message, hands))
            continue
        value = _json(path, channel, message)
        if topic == codec.SUMMARY_TOPIC:
            summary = value
            continue
        hand = int(topic in codec.HAND_TOPICS[1])
        if hand >= len(hands):
            raise SessionError(f"{path}: damaged session (a {topic} message before "
                               f"{codec.SECOND_HEADER_TOPIC})")
        hands[hand].take(path, channel, message, value, topic in (codec.POSE_TOPIC, codec.SECOND_POSE_TOPIC))
    if not hands:
        raise _not_session(path, f"no {codec.HEADER_TOPIC} message" if scan.damage is None
                           else f"cut off before the {codec.HEADER_TOPIC} message: {scan.damage}")
    if not scan.complete and not allow_incomplete:
        raise SessionError(f"{path}: incomplete session ({scan.damage}, as when the writer "
                           f"stopped before close(); {len(hands[0].frames)} frames are readable with "
                           f"open_session(path, allow_incomplete=True))")
    blobs = tuple(blob_channels)
    second = hands[1].session(path, summary, blobs, scan.complete) if len(hands) > 1 else None
    return hands[0].session(path, summary, blobs, scan.complete, second)


def _angles(path: Path, channel: Channel, message: Message, value: dict, count: int) -> AngleFrame:
    if count == limits.MAX_FRAMES:
        raise SessionError(f"{path}: damaged session (more than {limits.MAX_FRAMES} angle frames)")
    try:
        return codec.angles_from_json(value)
    except (KeyError, TypeError, ValueError) as exc:
        raise _damaged(path, channel, message, exc) from exc


def _read_header(path: Path, channel: Channel, message: Message) -> SessionHeader | MeshSessionHeader:
    value = _json(path, channel, message)
    try:
        codec.check_format(value)
    except ValueError as exc:
        raise _not_session(path, str(exc)) from exc
    try:
        return codec.header_from_json(value)
    except (KeyError, TypeError, ValueError) as exc:
        raise _damaged(path, channel, message, exc) from exc
