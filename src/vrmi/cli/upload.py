"""vrmi upload: send a finished session to a room (store-and-forward), resumable."""

from __future__ import annotations

import asyncio

from vrmi.cli.patient import JOIN_HELP, add_connection_args, connect


def add_parser(sub) -> None:
    p = sub.add_parser("upload", help="send a recorded session to a doctor's room",
                       description="Send a session's hand model, texture (with the skin as each key "
                                   "frame saw it) and poses (or, from "
                                   "vrmi reconstruct, its per-frame meshes) to a room. "
                                   "A broken connection is resumed where it stopped.")
    p.add_argument("session", help="session file (.mcap) from vrmi process")
    p.add_argument("--join", help=JOIN_HELP)
    add_connection_args(p)
    p.add_argument("--mano", help="the MANO pkl the session was made with (hand_model mano)")
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")


def recording_blob(session, moving) -> bytes:
    """A session's frames as concatenated pose frames, times from its start (protocol.md)."""
    import numpy as np

    from vrmi.streaming.wire import WirePose, encode_pose

    out = bytearray()
    for k, f in enumerate(session.frames):
        out += encode_pose(WirePose(k, int(round(f.time_s * 1e6)), f.tracked, f.confidence,
                                    f.translation if f.tracked else np.zeros(3),
                                    f.quats[moving] if f.tracked else np.zeros((0, 4))))
    return bytes(out)


def keyframes_blob(keyframes: list[tuple[float, dict, bytes]], recording: bytes) -> tuple[bytes, int]:
    """The texture's key-frame partials (session blobs: time s, meta, WebP) of the recording
    blob recording as a "keyframes" blob, and the step it takes them at: every one, or every
    step-th where all of them would pass a blob's limit (a long recording keeps its poses and
    texture and a thinner skin history rather than none)."""
    from vrmi.errors import VrmiError
    from vrmi.streaming.errors import WireError
    from vrmi.streaming.wire import MAX_BLOB, pack_keyframes

    step = max(1, -(-sum(12 + len(data) for _, _, data in keyframes) // MAX_BLOB))
    while step <= max(len(keyframes), 1):
        try:
            return pack_keyframes(recording, [(round(t * 1e6), data)
                                              for t, _, data in keyframes[::step]]), step
        except WireError:
            step += 1
    raise VrmiError(f"a texture key frame of {len(keyframes[0][2])} bytes: a blob holds at most "
                    f"{MAX_BLOB} (a smaller --texture-size)")


def run(args) -> int:
    return asyncio.run(_main(args))


async def _main(args) -> int:
    from vrmi.errors import VrmiError
    from vrmi.hand import HandShape, load_hand_model
    from vrmi.hand.articulation import build_articulation
    from vrmi.reconstruct.storage import MESH_CHANNEL
    from vrmi.recording import open_session
    from vrmi.streaming.errors import BlobRefused, WireError
    from vrmi.streaming.live import model_glb, stream_info
    from vrmi.streaming.texture import session_texture
    from vrmi.streaming.wire import MAX_BLOB, pack_timed
    from vrmi.texture.formats import KEYFRAME

    s = open_session(args.session)
    blobs = {}
    if len(s):  # a pose session: the hand model and its poses
        h = s.hand_header()
        if h.hand_model == "mano" and not args.mano:
            raise VrmiError(f"{args.session}: made with MANO; pass --mano with the same pkl")
        model = load_hand_model(h.side, args.mano if h.hand_model == "mano" else None)
        art = build_articulation(model)
        blobs = {"model": model_glb(model, HandShape(h.betas, h.scale)),
                 "recording": recording_blob(s, art.moving_joints)}
    meshes = s.blobs(MESH_CHANNEL)
    if meshes:  # a reconstruction session (vrmi reconstruct): its per-frame Draco meshes
        try:
            blobs["meshes"] = pack_timed("meshes", [(round(t * 1e6), data) for t, _, data in meshes])
        except WireError as e:
            raise VrmiError(f"{args.session}: {e}; reconstruct fewer frames") from None
    texture = session_texture(s)
    if texture is not None:
        blobs["texture"] = texture[0]
    # The skin as each key frame of the video saw it, for the page's "skin at this moment"
    # (docs/texture.md); photos' partials are no moments of the recording. Sent with every
    # recording, with no partials if need be, so the room's key frames are this recording's.
    keyframes = []
    if "recording" in blobs:
        keyframes = [k for k in s.blobs(KEYFRAME) if k[1].get("source") == "video"]
        try:
            blobs["keyframes"], step = keyframes_blob(keyframes, blobs["recording"])
        except VrmiError as e:
            raise VrmiError(f"{args.session}: {e}") from None
        if step > 1:
            print(f"upload: {args.session}: one in {step} of its {len(keyframes)} texture key "
                  f"frames is sent (a blob holds at most {MAX_BLOB >> 20} MiB)", flush=True)
        keyframes = keyframes[::step]
    if not blobs:
        raise VrmiError(f"{args.session}: no poses, meshes or texture to send")
    publisher = await connect(args)
    if "model" in blobs:
        publisher.set_stream(stream_info(model, art, h.source_fps))
    done = [publisher.publish_blob(name, data) for name, data in blobs.items()]
    runner = asyncio.create_task(publisher.run())
    waiting = asyncio.gather(*done)
    try:
        await asyncio.wait({runner, waiting}, timeout=args.timeout, return_when=asyncio.FIRST_COMPLETED)
        if runner.done():
            runner.result()
        if not waiting.done():
            raise VrmiError(f"{args.session}: not delivered within {args.timeout:g} s")
        try:
            waiting.result()
        except BlobRefused as e:
            raise VrmiError(f"{args.session}: not delivered: {e}") from None
    finally:
        waiting.cancel()
        publisher.stop()
        await asyncio.gather(runner, return_exceptions=True)
    sizes = ", ".join(f"{k} {len(v)} B" for k, v in blobs.items())
    print(f"upload: {args.session} delivered ({sizes}; {len(s)} pose frames, {len(meshes)} meshes, "
          f"{len(keyframes)} texture key frames, "
          f"{publisher.stats['connections']} connection(s))", flush=True)
    return 0
