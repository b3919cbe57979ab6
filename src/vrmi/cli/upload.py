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


def run(args) -> int:
    return asyncio.run(_main(args))


async def _main(args) -> int:
    from vrmi.pipeline.upload import deliver, prepare_upload
    from vrmi.streaming.wire import MAX_BLOB

    up = prepare_upload(args.session, args.mano)
    if up.keyframe_step > 1:
        print(f"upload: {args.session}: one in {up.keyframe_step} of its {up.keyframes_in_session} "
              f"texture key frames is sent (a blob holds at most {MAX_BLOB >> 20} MiB)", flush=True)
    publisher = await connect(args)
    runner = asyncio.create_task(publisher.run())
    try:
        await deliver(up, publisher, runner, args.timeout)
    finally:
        publisher.stop()
        await asyncio.gather(runner, return_exceptions=True)
    sizes = ", ".join(f"{k} {len(v)} B" for k, v in up.blobs.items())
    print(f"upload: {args.session} delivered ({sizes}; {up.pose_frames} pose frames, {up.meshes} "
          f"meshes, {up.keyframes} texture key frames, "
          f"{publisher.stats['connections']} connection(s))", flush=True)
    return 0
