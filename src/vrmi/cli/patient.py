"""vrmi patient: run the pose pipeline live and publish it to an inspection room."""

from __future__ import annotations

import asyncio
import os
import sys

INVITATION_ENV = "VRMI_INVITATION"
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
    return asyncio.run(_main(args))


def _options(args):
    from vrmi.pipeline.live import LiveOptions

    return LiveOptions(args.source, args.intrinsics, args.hand_length_mm, args.side, args.mano,
                       args.mirrored, texture_file=args.texture, fuse_texture=not args.no_texture,
                       loop=args.loop, duration_s=args.duration)


def _texture_stopped(error) -> None:
    print(f"patient: {error}; the poses go on without texture updates", file=sys.stderr, flush=True)


async def _main(args) -> int:
    from vrmi.pipeline.live import LiveJob

    job = LiveJob(_options(args), on_texture_stopped=_texture_stopped)  # bad input fails here
    publisher = await connect(args)
    runner = asyncio.create_task(publisher.run())
    try:
        await job.run(publisher, runner)
    finally:
        publisher.stop()
        await asyncio.gather(runner, return_exceptions=True)
    print(f"patient: {publisher.stats['poses_sent']} poses sent, "
          f"{publisher.stats['poses_replaced']} superseded before sending, "
          f"{publisher.stats['connections']} connection(s)", flush=True)
    return 0
