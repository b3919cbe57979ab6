"""vrmi export: a session as an animated glTF hand, or as per-frame keypoints."""

from __future__ import annotations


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
    from vrmi.pipeline.session_files import export_session

    tracked, frames = export_session(args.session, args.output, args.format, args.mano)
    if args.format == "meshes":
        print(f"meshes written to {args.output}")
    else:
        print(f"{args.output}: {tracked} tracked frames of {frames}")
    return 0
