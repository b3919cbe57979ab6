"""`vrmi reconstruct INPUT -o SESSION`: per-frame hand meshes from RGB-D into a session."""

from __future__ import annotations

import argparse

HELP = "reconstruct a mesh of the hand per RGB-D frame into a session (Draco meshes)"
DESCRIPTION = """\
Reconstruct the hand's surface for every frame of an RGB-D input and store the
meshes (Draco-compressed) in a session on channel /vrmi/mesh.

INPUT is a recorded sequence (TUM, Redwood/Open3D or plain folder, or a single
depth image), a stereo pair/video (--right, --stereo-calib), colour images or a
video with a monocular depth model (--onnx), or a live camera: "oakd" or
"realsense". Methods: realtime (meshes the depth image; >=10 frames/s),
poisson and ball-pivoting (the original system's offline methods).
Export meshes with `vrmi export SESSION --format meshes -o out.glb` (or -o FOLDER for PLY files).
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("reconstruct", help=HELP, description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", help="folder, depth image, video, or 'oakd' / 'realsense'")
    p.add_argument("-o", "--output", required=True, help="session file to write")
    p.add_argument("--method", choices=("realtime", "poisson", "ball-pivoting"), default="realtime")
    g = p.add_argument_group("input")
    g.add_argument("--layout", choices=("auto", "tum", "redwood", "folder"), default="auto")
    g.add_argument("--intrinsics",
                   help="camera file: Open3D JSON, {fx,fy,cx,cy,width,height} JSON or PCL XML")
    g.add_argument("--depth-unit", help="metres per depth count or a name: m, cm, mm, 0.1mm, sr305, tum")
    g.add_argument("--color", help="colour image for a single depth image INPUT")
    g.add_argument("--masks",
                   help="folder of hand masks (one image per frame, sorted) from the pose pipeline")
    g.add_argument("--no-hand-mask", action="store_true",
                   help="do not find the hand in colour frames (MediaPipe + the fitted model's "
                        "silhouette); remove the background by depth range only")
    g.add_argument("--fps", type=float, default=30.0, help="frame rate of inputs without timestamps (30)")
    g.add_argument("--frames", type=int, help="stop after this many frames")
    g.add_argument("--right", help="right image/folder/video: INPUT is the left one (stereo)")
    g.add_argument("--stereo-calib", help="stereo calibration JSON (K1, D1, K2, D2, R, T, width, height)")
    g.add_argument("--onnx", help="monocular depth model (ONNX): INPUT is colour images or a video")
    g.add_argument("--onnx-output", choices=("depth", "inverse"), default="depth")
    g.add_argument("--onnx-scale", type=float, default=1.0, help="model output -> metres (1)")
    g = p.add_argument_group("pipeline")
    g.add_argument("--depth-range", type=float, nargs=2, metavar=("NEAR", "FAR"),
                   help="keep depth in [NEAR, FAR] m (default: nearest surface + --band)")
    g.add_argument("--band", type=float, default=0.15,
                   help="automatic depth band behind the nearest surface, m")
    g.add_argument("--voxel", type=float, default=0.003, help="voxel size, m (poisson, ball-pivoting)")
    g.add_argument("--stride", type=int, default=2, help="pixel step of the realtime mesh grid (2)")
    g.add_argument("--poisson-depth", type=int, default=8)
    g.add_argument("--bpa-radii", type=float, nargs="+",
                   help="ball-pivoting radii, m (default: from spacing)")
    g.add_argument("--views", action="store_true",
                   help="merge all frames as views of one hand (ICP) into one mesh")
    g.add_argument("--quantization-bits", type=int, default=12, help="Draco position bits (12)")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    return p


def _params(args):
    from vrmi.reconstruct import (
        BallPivotingParams,
        CloudParams,
        CodecParams,
        PoissonParams,
        RealtimeParams,
        ReconstructParams,
    )

    return ReconstructParams(
        method=args.method,
        cloud=CloudParams(depth_range=tuple(args.depth_range) if args.depth_range else None,
                          band_m=args.band, voxel_m=args.voxel),
        realtime=RealtimeParams(stride=args.stride),
        poisson=PoissonParams(depth=args.poisson_depth),
        ball_pivoting=BallPivotingParams(radii_m=tuple(args.bpa_radii) if args.bpa_radii else None),
        codec=CodecParams(quantization_bits=args.quantization_bits))


def run(args) -> int:
    """Run `vrmi reconstruct`; bad input raises VrmiError (one line and exit 2 from vrmi.cli)."""
    from vrmi.pipeline.rgbd import RGBDInput, reconstruct_rgbd

    inp = RGBDInput(args.input, args.intrinsics, args.layout, args.depth_unit, args.fps, args.color,
                    args.masks, args.frames, args.right, args.stereo_calib, args.onnx,
                    args.onnx_output, args.onnx_scale)
    report = reconstruct_rgbd(inp, args.output, _params(args), hand_mask=not args.no_hand_mask,
                              views=args.views)
    if not args.quiet:
        print("\n".join(report.lines()))
    return 0
