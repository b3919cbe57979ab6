"""`make demo`: the main job on the embedded sample, every output under one folder.

    python -m vrmi.demo out/demo

Synthesises the sample once (kept for later runs), processes it, evaluates it
against its ground truth, exports the GLB and per-frame keypoints, draws the
overlay video and contact sheet, and prints a short summary.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from vrmi.cli import main as vrmi


def run(out: Path) -> int:
    sample = out / "sample"
    if not (sample / "truth.json").exists() and vrmi(["synth", "-o", str(sample)]):
        return 1
    hand_length = json.loads((sample / "truth.json").read_text())["hand_length_mm"]
    session = str(out / "session.mcap")
    video = str(sample / "video.mp4")
    for step in [
        # The demo patient measured their hand, as the app asks them to.
        ["process", video, "-o", session, "--intrinsics", str(sample / "intrinsics.json"),
         "--hand-length-mm", str(hand_length), "--keep-video", "--report", str(out / "report.json")],
        ["evaluate", session, "--truth", str(sample), "-o", str(out / "evaluation.json")],
        ["export", session, "-o", str(out / "hand.glb")],
        ["export", session, "--format", "json", "-o", str(out / "frames.json")],
        ["overlay", session, "--input", video, "--video", str(out / "overlay.mp4"),
         "--sheet", str(out / "contact_sheet.png")],
        ["measure", session, "-o", str(out / "measures")],  # measures.json, angles.csv, report.pdf
    ]:
        print(f"$ vrmi {' '.join(step)}", flush=True)
        if vrmi(step):
            return 1
    report = json.loads((out / "report.json").read_text())
    ev = json.loads((out / "evaluation.json").read_text())
    print(f"\nvrmi demo, outputs in {out}/:")
    print(f"  tracked {report['frames_tracked']}/{report['frames']} frames of the {report['hand']} "
          f"hand at {report['fps']:.1f} fps ({report['pose_bytes_per_frame']} bytes per pose frame)")
    print(f"  reprojection {report['reprojection_px_mean']:.2f} px; against ground truth: "
          f"MPJPE {ev['mpjpe_mm']:.1f} mm, PA-MPJPE {ev['pa_mpjpe_mm']:.1f} mm, "
          f"2D {ev['keypoints2d_px_mean']:.2f} px")
    print("  hand.glb (animated, skinned), frames.json, overlay.mp4, contact_sheet.png")
    return 0


if __name__ == "__main__":
    sys.exit(run(Path(sys.argv[1] if len(sys.argv) > 1 else "out/demo")))
