"""vrmi process: a hand video in, a session of fitted poses out."""

from __future__ import annotations

from vrmi.cli.progress import Progress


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
                        "silhouette (key frames and every 6th frame, carried to the others) "
                        "before the texture is fused (faster, the skin less well registered; off "
                        "with --no-texture)")
    p.add_argument("--no-temporal", action="store_true",
                   help="fit each frame on its own (the live path's causal fit) instead of all "
                        "frames jointly over time")
    p.add_argument("--hands", type=int, choices=(1, 2), default=2,
                   help="the most hands tracked: with 2, a second hand in view is stored too "
                        "(its poses; the texture and refinement are the first hand's)")
    p.add_argument("--report", help="write a JSON report of the run here")


def run(args) -> int:
    from vrmi.pipeline.offline import ProcessOptions, process_recording
    from vrmi.pose.smoothing import OneEuroSettings

    options = ProcessOptions(
        output=args.output, intrinsics=args.intrinsics, hand_length_mm=args.hand_length_mm,
        mano_path=args.mano, mirrored=args.mirrored, keep_video=args.keep_video,
        smoothing=None if args.no_smoothing else OneEuroSettings(args.min_cutoff, args.beta),
        texture=not args.no_texture, texture_size=args.texture_size, refine=not args.no_refine,
        temporal=not args.no_temporal, hands=args.hands, report=args.report)
    report = process_recording(args.input, options, Progress()).report
    if report["intrinsics_source"] == "default-fov":
        print("intrinsics: none given, assuming a 60 degree horizontal field of view")
    print(f"{args.output}: {report['frames_tracked']}/{report['frames']} frames tracked, "
          f"{report['hand']} hand, {report['fps']:.1f} fps, reprojection "
          f"{report['reprojection_px_mean']:.2f} px, {report['pose_bytes_per_frame']} bytes per "
          "pose frame")
    if report["second_hand"]:
        o = report["second_hand"]
        print(f"  and the {o['hand']} hand: {o['frames_tracked']} frames tracked, reprojection "
              f"{o['reprojection_px_mean']:.2f} px")
    return 0
