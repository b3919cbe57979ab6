"""vrmi overlay: the fitted hand drawn over the input, as a video and a contact sheet."""

from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser("overlay", help="draw the fitted hand over the input frames",
                       description="Write an overlay video and/or a PNG contact sheet of the "
                                   "fitted model drawn over the frames it was fitted to.")
    p.add_argument("session")
    p.add_argument("--input", required=True, help="the video or images the session was made from")
    p.add_argument("--video", help="overlay video to write (.mp4)")
    p.add_argument("--sheet", help="contact sheet to write (.png)")
    p.add_argument("--mano", help="the MANO model the session was made with, if not Anny")


def run(args) -> int:
    from vrmi.pipeline.session_files import write_overlay

    write_overlay(args.session, args.input, args.video, args.sheet, args.mano)
    print("overlay written: " + ", ".join(x for x in (args.video, args.sheet) if x))
    return 0
