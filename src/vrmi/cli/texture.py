"""vrmi texture: the complete skin texture from a photo of the palm and one of the back."""

from __future__ import annotations

import time
from pathlib import Path

from vrmi.errors import VrmiError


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


def _header(result):
    from vrmi.records import SessionHeader

    m = result.model
    return SessionHeader(hand_model=m.name, side=m.side, betas=result.shape.betas,
                         scale=result.shape.scale, scale_source="model-average",
                         joint_names=m.joint_names, parents=m.parents,
                         intrinsics=result.intrinsics[0], source_fps=0.0)


def _check_model(path: Path, session_model: str, model: str) -> None:
    """A texture is in its hand model's UV layout: refuse to add it to another model's session."""
    if session_model != model:
        hint = " (give its --mano pkl)" if session_model == "mano" else \
            " (leave out --mano)" if session_model == "anny" else ""
        raise VrmiError(f"{path}: session made with the {session_model} hand model, the texture "
                        f"would be in {model}'s UV layout{hint}")


def _write_session(path: Path, result, meta: dict) -> None:
    """A new session holding the two photos' poses and the texture channels, or an existing
    session rewritten with them added (SessionWriter renames into place: never half-done)."""
    from vrmi.hand.articulation import build_articulation
    from vrmi.recording import PoseFrame, SessionWriter, open_session
    from vrmi.texture import formats

    keys = [(float(i), img, {"index": i, "source": name})
            for i, (img, name) in enumerate(zip(result.keyframes, meta["photos"]))]
    if path.exists():
        s = open_session(path)
        _check_model(path, s.header.hand_model, result.model.name)
        if s.header.side != result.model.side:
            raise VrmiError(f"{path}: holds a {s.header.side} hand, the photos a "
                            f"{result.model.side} one")
        channels = [c for c in s.blob_channels if c not in
                    (formats.TEXTURE, formats.CONFIDENCE, formats.KEYFRAME)]
        blobs = {c: s.blobs(c) for c in channels}
        t_end = float(s.times[-1]) if len(s) else 0.0
        with SessionWriter(path, s.header) as w:
            for f in s.frames:
                w.write_pose(f)
            for c in channels:
                for t, m, data in blobs[c]:
                    w.write_blob(c, t, data, m)
            # Photos are not frames of this recording: their partials sit at its end.
            formats.write_session_blobs(w, result.texture, result.confidence, meta,
                                        [(t_end, img, m) for _, img, m in keys], t_end)
            if s.summary is not None:
                w.write_summary({**s.summary, "texture": meta})
        return
    art = build_articulation(result.model)
    with SessionWriter(path, _header(result)) as w:
        for i, p in enumerate(result.params):
            w.write_pose(PoseFrame(i, float(i), True, 1.0, art.quats(p), p[3:6].copy()))
        formats.write_session_blobs(w, result.texture, result.confidence, meta, keys, 1.0)
        w.write_summary({"texture": meta, "created_unix": time.time()})


def run(args) -> int:
    from vrmi.capture import load_intrinsics
    from vrmi.hand import check_hand_length_mm
    from vrmi.texture.formats import compact_jpeg, write_folder
    from vrmi.texture.photos import load_photo, texture_from_photos

    if not 64 <= args.size <= 8192:
        raise VrmiError(f"--size {args.size}: must be 64 to 8192 texels")
    check_hand_length_mm(args.hand_length_mm)
    out = Path(args.output)
    session = out.suffix.lower() == ".mcap"
    if session:
        from vrmi.recording import check_writable

        check_writable(out)
        if out.exists():  # refuse before the fit, not after it (checked again when writing)
            from vrmi.recording import open_session

            _check_model(out, open_session(out).hand_header().hand_model,
                         "mano" if args.mano else "anny")
    palm, back = load_photo(args.palm), load_photo(args.back)
    intr = None
    if args.intrinsics:
        intr = tuple(load_intrinsics(args.intrinsics, i.shape[1], i.shape[0]) for i in (palm, back))
    result = texture_from_photos(palm, back, (args.palm, args.back), intr, args.hand_length_mm,
                                 args.size, args.mano, refine=not args.no_refine)
    jpeg, jpeg_quality = compact_jpeg(result.texture)
    meta = {"method": "two-photos", "photos": [args.palm, args.back],
            "coverage": result.coverage, "seconds": result.seconds, "side": result.model.side,
            "hand_length_mm": 1000 * result.model.hand_length(result.shape),
            "jpeg_bytes": len(jpeg)}
    if session:
        _write_session(out, result, meta)
    else:
        write_folder(out, result.texture, result.confidence, meta, (jpeg, jpeg_quality))
    c = result.coverage
    print(f"{out}: {result.model.side} hand texture {args.size}x{args.size}, seen palm "
          f"{100 * c['palm']:.0f} %, back {100 * c['back']:.0f} %, {result.seconds:.2f} s, "
          f"JPEG {len(jpeg) // 1000} KB")
    return 0
