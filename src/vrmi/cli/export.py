"""vrmi export: a session as an animated glTF hand, or as per-frame keypoints."""

from __future__ import annotations

import numpy as np


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="write a session as GLB (animated hand) or JSON keypoints",
                       description="glb: the skinned, textured hand with its skeleton and the "
                                   "whole recording as animation. json: per frame, the fitted "
                                   "21 keypoints in camera space (m) and in the image (px). "
                                   "meshes: per-frame RGB-D reconstructions as PLY or GLB.")
    p.add_argument("session")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--format", choices=["glb", "json", "meshes"], default="glb")
    p.add_argument("--mano", help="the MANO model the session was made with, if not Anny")


def run(args) -> int:
    from vrmi.export import write_frames_json, write_glb
    from vrmi.hand import HandShape, load_hand_model
    from vrmi.recording import open_session

    if args.format == "meshes":
        from vrmi.reconstruct import export_meshes

        export_meshes(args.session, args.output)
        print(f"meshes written to {args.output}")
        return 0
    s = open_session(args.session)
    h = s.hand_header()
    model = load_hand_model(h.side, args.mano)
    shape = HandShape(h.betas, h.scale)
    ok = s.tracked
    if args.format == "json":
        write_frames_json(args.output, model, shape, h.intrinsics, s.times, ok, s.quats,
                          s.translations)
    else:
        if not ok.any():
            from vrmi.errors import VrmiError

            raise VrmiError(f"{args.session}: no tracked frame to animate")
        textures = s.blobs("/vrmi/texture")
        write_glb(args.output, model, shape, s.times[ok], s.quats[ok], s.translations[ok],
                  texture_png=textures[-1][2] if textures else None)
    print(f"{args.output}: {int(np.sum(ok))} tracked frames of {len(s)}")
    return 0
