"""vrmi patient: run the pose pipeline live and publish it to an inspection room."""

from __future__ import annotations

import asyncio
import os
import sys
import threading
import time

INVITATION_ENV = "VRMI_INVITATION"
FINISH_S = 10.0  # at the end, for the last texture update to be built and stored
JOIN_HELP = ("the invitation link (https://HOST:PORT/join#token=...), or its short code; "
             f"'-' reads it from stdin. Default: ${INVITATION_ENV}. Prefer either of those: "
             "other local users can read a command line (ps)")


def add_parser(sub) -> None:
    p = sub.add_parser("patient", help="publish a live hand stream to a doctor's room",
                       description="Track the hand from a webcam or a video (played in real time) "
                                   "and stream its pose, model and texture to a room.")
    p.add_argument("--source", required=True, help="webcam index (0) or a video file")
    p.add_argument("--join", help=JOIN_HELP)
    add_connection_args(p)
    p.add_argument("--hand-length-mm", type=float, help="wrist-to-middle-fingertip length")
    p.add_argument("--side", choices=("right", "left"), help="default: from the first detections")
    p.add_argument("--intrinsics", help="camera intrinsics JSON; default: 60 degree field of view")
    p.add_argument("--mano", help="your own MANO_RIGHT.pkl / MANO_LEFT.pkl instead of Anny")
    p.add_argument("--mirrored", action="store_true", help="the input is selfie-mirrored")
    texture = p.add_mutually_exclusive_group()
    texture.add_argument("--texture", help="a skin texture PNG (on the model's UVs; alpha = "
                                           "confidence) to send, as compact WebP, instead of "
                                           "the one fused live from the video")
    texture.add_argument("--no-texture", action="store_true",
                         help="send no texture: no live fusion (it uses a CPU core)")
    p.add_argument("--loop", action="store_true", help="play a video file over and over")
    p.add_argument("--duration", type=float,
                   help="stop after this many seconds (and a last texture update)")


def add_connection_args(p) -> None:
    p.add_argument("--server", help="https://HOST:PORT[#fp=SHA256], with a short code")
    p.add_argument("--cafile", help="CA bundle to trust when the link pins no fingerprint")
    p.add_argument("--transport", choices=("wss", "quic"), default="wss",
                   help="wss: WebSocket over TLS; quic: QUIC datagrams (UDP) for poses")


def invitation(args, stdin=None, environ=None) -> str:
    """The invitation: --join, or stdin for --join -, or $VRMI_INVITATION (kept off the
    command line, where other local users could read the token)."""
    from vrmi.errors import VrmiError

    environ = os.environ if environ is None else environ
    if args.join == "-":
        text = (stdin or sys.stdin).readline().strip()
        if not text:
            raise VrmiError("--join -: no invitation on stdin")
        return text
    if args.join:
        return args.join
    text = environ.get(INVITATION_ENV, "").strip()
    if not text:
        raise VrmiError(f"no invitation: pass --join - (stdin), set ${INVITATION_ENV}, or --join LINK")
    return text


async def connect(args):
    """-> a Publisher for the invitation (a short code is redeemed first)."""
    from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
    from vrmi.streaming.publisher import Publisher, print_event

    inv = parse_invitation(invitation(args), args.server)
    tls = tls_for(inv, args.cafile)
    inv = await redeem(inv, tls)
    return Publisher(inv, tls, args.transport, on_event=print_event(args.command))


def run(args) -> int:
    from vrmi.hand import check_hand_length_mm

    check_hand_length_mm(args.hand_length_mm)
    return asyncio.run(_main(args))


def _open(args):
    """The source and its intrinsics, opened before connecting so bad input fails fast."""
    from vrmi.capture import default_intrinsics, load_intrinsics, open_source

    source = open_source(args.source)
    intr = (load_intrinsics(args.intrinsics, source.width, source.height)
            if args.intrinsics else default_intrinsics(source.width, source.height))
    return source, intr


def _frames(args, source=None):
    """(image, capture wall time) in real time; a video is paced to its frame rate and
    frames that are late are skipped, as a camera would drop them."""
    from vrmi.capture import open_source

    while True:
        source = source if source is not None else open_source(args.source)
        live = str(args.source).isdigit()
        start = time.monotonic()
        for frame in source:
            if not live:
                due = start + frame.time_s
                if source.fps and time.monotonic() > due + 1 / source.fps:
                    continue
                time.sleep(max(0.0, due - time.monotonic()))
            yield source, frame
        if live or not args.loop:
            return
        source = None


def _sender(loop, publisher, name: str, runner: asyncio.Task):
    """send(data) for another thread: publishes the blob on the loop; -> a
    concurrent.futures.Future, done once the server has stored it (failed with BlobRefused
    when it refused it) or the publisher's runner has ended (so nothing waits on a delivery
    that cannot come)."""
    async def publish(data: bytes) -> None:
        stored = publisher.publish_blob(name, data)
        await asyncio.wait({stored, runner}, return_when=asyncio.FIRST_COMPLETED)
        if stored.done() and not stored.cancelled():
            stored.result()  # BlobRefused: the caller's future fails with it

    return lambda data: asyncio.run_coroutine_threadsafe(publish(data), loop)


def _track(args, loop, publisher, stop: threading.Event, opened=None,
           errors: list | None = None, send_texture=None) -> None:
    """The frame loop, on its own thread: MediaPipe and the fit block. Unless a texture
    file is given (or --no-texture), the texture is fused from the tracked frames once
    the shape is fitted and sent with send_texture (_sender) as it improves, a last
    time at the end (LiveTexture); a failed fusion stops the updates and is said on stderr,
    the poses go on. An exception is kept in errors (for _main to raise after join) and
    stops the publisher."""
    import numpy as np

    from vrmi.streaming import wire
    from vrmi.streaming.live import LiveTracker, model_glb, stream_info
    from vrmi.streaming.texture import FusionFailed, LiveTexture

    source, intr = opened if opened is not None else _open(args)
    fuse = send_texture is not None and not (args.texture or args.no_texture)
    tracker = texture = None
    seq = 0
    try:
        for source, frame in _frames(args, source):
            captured = publisher.clock_us()
            if tracker is None:
                tracker = LiveTracker(intr, args.hand_length_mm, args.side, args.mano, args.mirrored)
            pose, new_shape = tracker.step(frame.image, time.monotonic())
            if new_shape:
                loop.call_soon_threadsafe(publisher.set_stream,
                                          stream_info(tracker.model, tracker.art, source.fps))
                glb = model_glb(tracker.model, tracker.shape)
                loop.call_soon_threadsafe(publisher.publish_blob, "model", glb)
                if fuse and tracker.shape_fitted and texture is None:
                    # On the fitted shape only: the mean shape's mesh would take the skin
                    # from the wrong pixels.
                    texture = LiveTexture(tracker.model, tracker.shape, intr.K, intr.width,
                                          intr.height, send_texture)
            if tracker.model is not None:
                # A lost hand is sent too (no rotations), so the doctor sees it is lost.
                loop.call_soon_threadsafe(publisher.publish_pose, wire.WirePose(
                    seq, captured, pose.tracked, pose.confidence,
                    pose.translation if pose.tracked else np.zeros(3),
                    pose.quats if pose.tracked else np.zeros((0, 4))))
                seq += 1
            if texture is not None and pose.tracked:  # after the pose: a key frame is posed here
                try:
                    texture.add(frame.image, pose.joint_quats, pose.translation, time.monotonic())
                except FusionFailed as e:
                    texture = _texture_stopped(texture, e)
            if stop.is_set():
                break
        if texture is not None:
            try:
                texture.finish(FINISH_S)
            except FusionFailed as e:
                texture = _texture_stopped(texture, e)
    except BaseException as e:
        if errors is None:
            raise
        errors.append(e)
    finally:
        try:
            if texture is not None:
                texture.close()  # never raises
            if tracker is not None:
                tracker.close()
        finally:
            loop.call_soon_threadsafe(publisher.stop)


def _texture_stopped(texture, e: BaseException) -> None:
    """A failed texture fusion ends the texture updates, not the stream: said once, on stderr."""
    import sys

    texture.close()
    print(f"patient: {_tracking_error(e)}; the poses go on without texture updates",
          file=sys.stderr, flush=True)


def _tracking_error(e: BaseException):
    """A VrmiError with a one-line message, for an exception of the tracking thread."""
    from vrmi.errors import VrmiError
    from vrmi.streaming.texture import FusionFailed

    what = "tracking"
    if isinstance(e, FusionFailed) and e.__cause__ is not None:
        what, e = "texture fusion", e.__cause__
    if isinstance(e, VrmiError):
        return e
    first = (str(e).strip().splitlines() or [""])[0]
    return VrmiError(f"{what} failed: {type(e).__name__}" + (f": {first}" if first else ""))


async def _main(args) -> int:
    from pathlib import Path

    from vrmi.errors import VrmiError
    from vrmi.streaming.texture import texture_from_file, transmission_texture

    texture = None
    if args.texture:
        if not Path(args.texture).is_file():
            raise VrmiError(f"--texture {args.texture}: no such file")
        try:
            texture, _ = transmission_texture(*texture_from_file(Path(args.texture).read_bytes()))
        except VrmiError as e:
            raise VrmiError(f"--texture {args.texture}: {e}") from None
    opened = _open(args)  # a source or intrinsics that cannot be read fails before connecting
    publisher = await connect(args)
    if texture is not None:
        publisher.publish_blob("texture", texture)
    stop = threading.Event()
    loop = asyncio.get_running_loop()
    errors: list[BaseException] = []
    runner = asyncio.create_task(publisher.run())
    worker = threading.Thread(target=_track, daemon=True, args=(
        args, loop, publisher, stop, opened, errors, _sender(loop, publisher, "texture", runner)))
    worker.start()
    try:
        # Until --duration, or the frame loop stops the publisher (the video ended, or
        # tracking failed), or the server refuses us.
        await asyncio.wait({runner}, timeout=args.duration or None)
        if runner.done():
            runner.result()
        # The frame loop ends, sends its last texture update and then stops the publisher.
        stop.set()
        await asyncio.wait({runner}, timeout=FINISH_S + 2)
    finally:
        stop.set()
        publisher.stop()
        await asyncio.gather(runner, return_exceptions=True)
        await asyncio.to_thread(worker.join, 5)
    if errors:
        raise _tracking_error(errors[0]) from errors[0]
    print(f"patient: {publisher.stats['poses_sent']} poses sent, "
          f"{publisher.stats['poses_replaced']} superseded before sending, "
          f"{publisher.stats['connections']} connection(s)", flush=True)
    return 0
