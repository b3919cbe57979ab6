"""vrmi overlay: the fitted hand drawn over the input, as a video and a contact sheet."""

from __future__ import annotations

import numpy as np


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
    import cv2

    from vrmi.capture import open_source
    from vrmi.errors import VrmiError
    from vrmi.files import write_atomic
    from vrmi.hand import HandShape, load_hand_model
    from vrmi.recording import open_session
    from vrmi.render.overlay import contact_sheet, draw_hand, label, write_video

    if not (args.video or args.sheet):
        raise VrmiError("overlay: give --video and/or --sheet")
    s = open_session(args.session)
    h = s.hand_header()
    model = load_hand_model(h.side, args.mano)
    rest = model.rest(HandShape(h.betas, h.scale))
    source = open_source(args.input)
    picks = set(np.linspace(0, len(s) - 1, 8).astype(int).tolist())
    sheet = []

    def frames():
        for frame in source:
            if frame.index >= len(s):
                break
            f = s.frame(frame.index)
            img = (draw_hand(frame.image, model, rest, f.quats, f.translation, h.intrinsics.K)
                   if f.tracked else frame.image.copy())
            label(img, f"{f.time_s:5.2f} s  " + ("tracked" if f.tracked else "lost"))
            if frame.index in picks:
                sheet.append(img)
            yield img

    if args.video:
        write_video(args.video, frames(), source.fps or 10.0)
    else:
        for _ in frames():
            pass
    if args.sheet:
        write_atomic(args.sheet, cv2.imencode(".png", contact_sheet(sheet))[1].tobytes())
    print("overlay written: " + ", ".join(x for x in (args.video, args.sheet) if x))
    return 0
