"""vrmi texture: the complete skin texture from a photo of the palm and one of the back."""

from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser("texture", help="build the hand's skin texture from two photos",
                       description="Fit the hand model to a photo of the palm and one of the "
                                   "back, project both onto the UV map and fuse them. -o: a "
                                   "session (.mcap; an existing one gets the texture added) "
                                   "or a folder (texture.png, texture_confidence.png, "
                                   "texture.jpg, texture.json).")
    p.add_argument("palm", help="photo of the palm")
    p.add_argument("back", help="photo of the back of the same hand")
    p.add_argument("-o", "--output", required=True, help="session file (.mcap) or folder")
    p.add_argument("--size", type=int, default=1024, help="texture resolution (default 1024)")
    p.add_argument("--intrinsics", help="camera intrinsics JSON for both photos (fx, fy, cx, cy "
                                        "or K); default: a 60 degree horizontal field of view")
    p.add_argument("--hand-length-mm", type=float, help="wrist-to-middle-fingertip length")
    p.add_argument("--mano", help="your own MANO_RIGHT.pkl / MANO_LEFT.pkl instead of Anny")
    p.add_argument("--no-refine", action="store_true",
                   help="skip the silhouette refinement of the fit")


def run(args) -> int:
    from vrmi.pipeline.photos import PhotoOptions, texture_job

    done = texture_job(args.palm, args.back, PhotoOptions(
        args.output, args.size, args.intrinsics, args.hand_length_mm, args.mano,
        refine=not args.no_refine))
    c = done.texture.coverage
    print(f"{done.output}: {done.texture.model.side} hand texture {args.size}x{args.size}, seen "
          f"palm {100 * c['palm']:.0f} %, back {100 * c['back']:.0f} %, "
          f"{done.texture.seconds:.2f} s, JPEG {len(done.jpeg) // 1000} KB")
    return 0
