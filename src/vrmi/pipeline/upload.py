"""An upload: a finished session as the blobs a room takes (store-and-forward), and their
delivery to a sink."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vrmi.errors import VrmiError
from vrmi.hand import HandShape, load_hand_model
from vrmi.hand.articulation import build_articulation
from vrmi.pipeline.handmodel import model_glb, stream_info
from vrmi.pipeline.sink import PoseSink
from vrmi.pipeline.transmission import session_texture
from vrmi.reconstruct.storage import MESH_CHANNEL
from vrmi.recording import Session, open_session
from vrmi.records import PoseFrame
from vrmi.streaming import wire
from vrmi.texture.formats import KEYFRAME


@dataclass(frozen=True)
class Upload:
    """What a session sends: blobs by name (model, recording, keyframes, meshes, texture),
    the pose stream's hello when it has poses, and what they hold."""

    session: Path
    blobs: dict[str, bytes]
    stream: dict | None
    pose_frames: int
    meshes: int
    keyframes: int  # texture key frames sent
    keyframe_step: int  # every keyframe_step-th of the session's key frames is sent
    keyframes_in_session: int
    second_hand: str | None = None  # the side of a second hand sent (second_model, second_recording)


def recording_blob(frames: Sequence[PoseFrame], moving: np.ndarray) -> bytes:
    """A session's frames as concatenated pose frames, times from its start (protocol.md)."""
    out = bytearray()
    for k, f in enumerate(frames):
        out += wire.encode_pose(wire.wire_pose(f, moving, k, int(round(f.time_s * 1e6))))
    return bytes(out)


def keyframes_blob(keyframes: list[tuple[float, dict, bytes]], recording: bytes) -> tuple[bytes, int]:
    """The texture's key-frame partials (session blobs: time s, meta, WebP) of the recording
    blob recording as a "keyframes" blob, and the step it takes them at: every one, or every
    step-th where all of them would pass a blob's limit (a long recording keeps its poses and
    texture and a thinner skin history rather than none)."""
    step = max(1, -(-sum(12 + len(data) for _, _, data in keyframes) // wire.MAX_BLOB))
    while step <= max(len(keyframes), 1):
        try:
            return wire.pack_keyframes(recording, [(round(t * 1e6), data)
                                                   for t, _, data in keyframes[::step]]), step
        except wire.WireError:
            step += 1
    raise VrmiError(f"a texture key frame of {len(keyframes[0][2])} bytes: a blob holds at most "
                    f"{wire.MAX_BLOB} (a smaller --texture-size)")


def second_hand_blobs(second: Session, recording: bytes, moving: np.ndarray) -> dict[str, bytes]:
    """A session's second hand (Session.second, an Anny hand) as its "second_model" and
    "second_recording" blobs, bound to the first hand's stream (moving: its moving joints,
    the same skeleton) and to its recording blob recording."""
    h = second.hand_header()
    model = load_hand_model(h.side)
    frames = recording_blob(second.frames, moving)
    try:
        return {"second_model": model_glb(model, HandShape(h.betas, h.scale)),
                "second_recording": wire.pack_second_recording(recording, frames)}
    except wire.WireError as e:
        raise VrmiError(f"{second.path}: the second hand: {e}") from None


def prepare_upload(path: str | Path, mano_path: str | None = None) -> Upload:
    """A session file's upload: its hand model (mano_path: the MANO pkl a MANO session was
    made with) and poses, its second hand's (an Anny session's), a reconstruction's
    per-frame meshes, its texture, and its video key frames' partials. Raises VrmiError when
    it holds nothing to send."""
    s = open_session(path)
    blobs, stream = {}, None
    if len(s):  # a pose session: the hand model and its poses
        h = s.hand_header()
        if h.hand_model == "mano" and not mano_path:
            raise VrmiError(f"{path}: made with MANO; pass --mano with the same pkl")
        model = load_hand_model(h.side, mano_path if h.hand_model == "mano" else None)
        art = build_articulation(model)
        stream = stream_info(model, art, h.source_fps)
        blobs = {"model": model_glb(model, HandShape(h.betas, h.scale)),
                 "recording": recording_blob(s.frames, art.moving_joints)}
        if s.second is not None and h.hand_model == "anny":  # a MANO pkl is of one side
            blobs.update(second_hand_blobs(s.second, blobs["recording"], art.moving_joints))
    meshes = s.blobs(MESH_CHANNEL)
    if meshes:  # a reconstruction session (vrmi reconstruct): its per-frame Draco meshes
        try:
            blobs["meshes"] = wire.pack_timed("meshes", [(round(t * 1e6), data) for t, _, data in meshes])
        except wire.WireError as e:
            raise VrmiError(f"{path}: {e}; reconstruct fewer frames") from None
    texture = session_texture(s)
    if texture is not None:
        blobs["texture"] = texture[0]
    # The skin as each key frame of the video saw it, for the page's "skin at this moment"
    # (docs/texture.md); photos' partials are no moments of the recording. Sent with every
    # recording, with no partials if need be, so the room's key frames are this recording's.
    keyframes, step = [], 1
    if "recording" in blobs:
        keyframes = [k for k in s.blobs(KEYFRAME) if k[1].get("source") == "video"]
        try:
            blobs["keyframes"], step = keyframes_blob(keyframes, blobs["recording"])
        except VrmiError as e:
            raise VrmiError(f"{path}: {e}") from None
    if not blobs:
        raise VrmiError(f"{path}: no poses, meshes or texture to send")
    second = s.second.hand_header().side if s.second is not None and "second_model" in blobs else None
    return Upload(Path(path), blobs, stream, len(s), len(meshes), len(keyframes[::step]), step,
                  len(keyframes), second)


async def deliver(upload: Upload, sink: PoseSink, link: asyncio.Future, timeout: float) -> None:
    """Publish the upload's hello and blobs and wait until the sink has stored them all.
    link: the sink's connection, whose error ends the wait. Raises VrmiError when a blob
    was refused or not all were stored within timeout s."""
    if upload.stream is not None:
        sink.set_stream(upload.stream)
    waiting = asyncio.gather(*(sink.publish_blob(name, data) for name, data in upload.blobs.items()))
    try:
        await asyncio.wait({link, waiting}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
        if link.done():
            link.result()
        if not waiting.done():
            raise VrmiError(f"{upload.session}: not delivered within {timeout:g} s")
        try:
            waiting.result()
        except VrmiError as e:
            raise VrmiError(f"{upload.session}: not delivered: {e}") from None
    finally:
        waiting.cancel()
        # Retrieved, so that blobs failed by a lost link are not logged as never retrieved.
        waiting.add_done_callback(lambda f: f.cancelled() or f.exception())
