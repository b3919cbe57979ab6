"""vrmi process: a hand video in, a session of fitted poses out."""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np

from vrmi.cli.progress import Progress
from vrmi.errors import VrmiError


def add_parser(sub) -> None:
    p = sub.add_parser("process", help="fit the hand model to a video, images or a webcam",
                       description="Detect the hand in every frame, fit one shape and per-frame "
                                   "poses, and write a session file (MCAP).")
    p.add_argument("input", help="video file, image folder, single image, or webcam index")
    p.add_argument("-o", "--output", required=True, help="session file to write (.mcap)")
    p.add_argument("--intrinsics", help="camera intrinsics JSON (fx, fy, cx, cy or K); "
                                        "default: a 60 degree horizontal field of view")
    p.add_argument("--hand-length-mm", type=float,
                   help="the patient's wrist-to-middle-fingertip length; default: the model's "
                        "average adult hand")
    p.add_argument("--mano", help="your own MANO_RIGHT.pkl / MANO_LEFT.pkl instead of the Anny hand")
    p.add_argument("--mirrored", action="store_true", help="the input is selfie-mirrored")
    p.add_argument("--keep-video", action="store_true", help="store the frames (JPEG) in the session")
    p.add_argument("--no-smoothing", action="store_true", help="turn the One Euro filter off")
    p.add_argument("--min-cutoff", type=float, default=1.0, help="One Euro min cut-off, Hz")
    p.add_argument("--beta", type=float, default=0.5, help="One Euro speed coefficient")
    p.add_argument("--no-texture", action="store_true",
                   help="skip fusing the patient's skin texture from the video")
    p.add_argument("--texture-size", type=int, default=1024, help="texture resolution (square)")
    p.add_argument("--no-refine", action="store_true",
                   help="keep the fitted poses as they are: no refinement on the hand's "
                        "silhouette (key frames and every 6th frame, carried to the others) before the texture "
                        "is fused (faster, the skin less well registered; off with --no-texture)")
    p.add_argument("--report", help="write a JSON report of the run here")


def pose_bytes_per_frame(track) -> int:
    """Size of one encoded pose frame as the live stream sends it."""
    from vrmi.streaming.wire import WirePose, encode_pose

    moving = track.articulation.moving_joints
    frame = next(f for f in track.frames if f.tracked)
    return len(encode_pose(WirePose(frame.index, int(frame.time_s * 1e6), True, frame.confidence,
                                    frame.translation, frame.quats[moving])))


def refine_frames(track, spec: str, progress):
    """The track's poses refined on the hand's silhouette (the video re-read), how many
    frames were refined, and the texture's key frames ({frame index: relative sharpness},
    for fuse_texture); as they are, 0 and None for a live source that cannot be re-read.
    Besides every 6th frame, the key frames are refined: the skin is registered on those
    (measured on the sample: +0.6 dB of texture PSNR)."""
    from vrmi.capture import open_source
    from vrmi.pose.refine import refine_track
    from vrmi.texture import FusionOptions, KeyFrameChooser

    if str(spec).isdigit():
        return track.frames, 0, None
    images = (frame.image for frame in open_source(spec))
    intr = track.header.intrinsics
    rest = track.model.rest(track.shape)
    chooser = KeyFrameChooser(track.model, rest, intr.K, intr.width, intr.height, FusionOptions())
    try:
        frames, refined = refine_track(
            track.model, rest, intr.K, images, track.frames, track.articulation.moving_joints,
            progress=lambda done, total: progress("refine", done, total), also=chooser.pick)
        return frames, refined, chooser.chosen
    except VrmiError as e:
        raise VrmiError(f"{spec}: {e}") from None


def fuse_texture(track, spec: str, size: int, progress, keys: dict | None = None):
    """The skin texture fused over the tracked frames of a recording (re-read from
    its file: the pose pass keeps no decoded frames). Returns what the session's
    texture channels hold, or None for a live source that cannot be re-read.
    keys: the key frames chosen while refining (refine_frames), fused as they are;
    else the fuser chooses its own."""
    from vrmi.capture import open_source
    from vrmi.texture import FusionOptions, TextureFuser
    from vrmi.texture.formats import compact_jpeg

    if str(spec).isdigit():
        return None
    fuser = TextureFuser(track.model, track.model.rest(track.shape), track.header.intrinsics.K,
                         track.header.intrinsics.width, track.header.intrinsics.height,
                         options=FusionOptions(size=size))
    for frame, f in zip(open_source(spec), track.frames):
        if f.tracked and keys is None:
            fuser.add(frame.image, f.quats, f.translation, f.time_s)
        elif f.tracked and f.index in keys:
            fuser.add_key(frame.image, f.quats, f.translation, f.time_s, keys[f.index])
        progress("texture", frame.index + 1, len(track.frames))
    fuser.close()
    tex = fuser.texture()
    # One T x T partial at a time (4 MiB at 1024^2), made as the session is written.
    keys = ((k.time_s, k.image(fuser.atlas), {"index": i, "source": "video", "sharpness": k.sharpness})
            for i, k in enumerate(fuser.keyframes()))
    meta = {"method": "video", "coverage": fuser.coverage(), "jpeg_bytes": len(compact_jpeg(tex)[0])}
    return tex, fuser.confidence(), meta, keys


def run(args) -> int:
    from vrmi.capture import load_intrinsics, open_source
    from vrmi.hand import check_hand_length_mm
    from vrmi.pose import TrackOptions, track
    from vrmi.pose.smoothing import OneEuroSettings
    from vrmi.recording import SessionWriter, check_writable

    check_writable(args.output)
    if args.mano:
        from vrmi.hand.mano import load_mano

        # A bad model file should fail now, not after the whole video is tracked.
        load_mano(args.mano, "left" if "LEFT" in str(args.mano).upper() else "right")
    check_hand_length_mm(args.hand_length_mm)
    source = open_source(args.input)
    intr = load_intrinsics(args.intrinsics, source.width, source.height) if args.intrinsics else None
    options = TrackOptions(
        hand_length_mm=args.hand_length_mm, intrinsics=intr, mano_path=args.mano,
        mirrored=args.mirrored, keep_video=args.keep_video,
        smoothing=None if args.no_smoothing else OneEuroSettings(args.min_cutoff, args.beta),
    )
    progress = Progress()
    t = track(source, options, progress)
    t_refine = time.perf_counter()
    refined, keys = 0, None
    if not (args.no_refine or args.no_texture):  # it is there for the texture to agree with
        frames, refined, keys = refine_frames(t, args.input, progress)
        t = dataclasses.replace(t, frames=frames)
    seconds_refine = time.perf_counter() - t_refine
    t_texture = time.perf_counter()
    texture = None if args.no_texture else fuse_texture(t, args.input, args.texture_size,
                                                         progress, keys)
    seconds_texture = time.perf_counter() - t_texture
    if t.header.intrinsics.source == "default-fov":
        print("intrinsics: none given, assuming a 60 degree horizontal field of view")
    tracked = sum(f.tracked for f in t.frames)
    report = {
        "frames": len(t.frames),
        "frames_tracked": tracked,
        "fps": t.fps,
        "fps_detector_only": len(t.frames) / t.seconds_detect,
        "pose_bytes_per_frame": pose_bytes_per_frame(t),
        "reprojection_px_mean": float(np.nanmean(t.reprojection_px)),
        "hand": t.header.side,
        "scale_source": t.header.scale_source,
        "hand_length_mm": 1000 * t.model.hand_length(t.shape),
        "intrinsics_source": t.header.intrinsics.source,
        # The refinement and texture passes run after the pose pass: their costs on their own.
        "frames_refined": refined,  # refinements kept (they raised the silhouette overlap)
        "refine_seconds": seconds_refine,
        "texture_seconds": seconds_texture if texture else None,
        "texture_coverage": texture[2]["coverage"] if texture else None,
    }
    with SessionWriter(args.output, t.header) as w:
        for f in t.frames:
            w.write_pose(f)
        for f, jpeg in zip(t.frames, t.video_jpegs):
            w.write_blob("/vrmi/video", f.time_s, jpeg, {"index": f.index, "format": "jpeg"})
        if texture:
            from vrmi.texture.formats import write_session_blobs

            write_session_blobs(w, *texture, t.frames[-1].time_s)
        w.write_summary({"report": report, "created_unix": time.time()})
    if args.report:
        from vrmi.files import write_atomic

        write_atomic(args.report, (json.dumps(report, indent=2) + "\n").encode())
    print(f"{args.output}: {tracked}/{len(t.frames)} frames tracked, {t.header.side} hand, "
          f"{report['fps']:.1f} fps, reprojection {report['reprojection_px_mean']:.2f} px, "
          f"{report['pose_bytes_per_frame']} bytes per pose frame")
    return 0
