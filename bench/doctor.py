"""The doctor's page on the clinic's server, timed in headless Chromium (#17): a visit whose
device uploaded the phone-style moving hand of tests/test_web_workspace.py, opened by a
signed-in clinician, played at 1x with an annotation pinned on the hand.

    .venv/bin/python bench/doctor.py [--seconds 6] [-o out/bench/doctor.json]

page_frame_ms_p95: the page's own script time per frame (scene update, follow, skinning of
the annotation anchors, draw submission; not the wait for the GPU), desktop, one hand.
page_frame_ms_p95_two_hands_panel: the same in VR (IWER's emulated Quest 3, both eyes drawn),
with the in-headset panel shown and a second copy of the hand beside the first, posed as it
(window.vrmi.secondHand, until side-by-side comparison draws two recordings), over 300 frames.
annotation_anchor_error_px: the marker as drawn against its anchor skinned from the bone
matrices the draw used, over the frames sampled. time_to_first_frame_ms: from the visit
page's navigation start until the hand is first posed and drawn (model and recording
fetched, decoded, the GLB parsed). Chromium draws with SwiftShader (software GL) here.
page_frame_ms_breakdown: for each configuration, each part of the frame's [median, p95] in ms
(web/stats.js's PARTS: render is three's draw submission, panelLayout three-mesh-ui's update).
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "tests"))

from test_hardening_page import Page  # noqa: E402
from test_web_clinic import PASSWORD  # noqa: E402
from test_web_workspace import VIEW, stored_visit, to_the_visits  # noqa: E402
from test_web_xr_panel import XR_PANEL_JS  # noqa: E402
from vrmi.clinic import accounts  # noqa: E402
from vrmi.clinic.server import ClinicConfig, ClinicServer  # noqa: E402
from vrmi.hand import load_hand_model  # noqa: E402
from vrmi.streaming.log import setup_logging  # noqa: E402


def measure(server: ClinicServer, tmp: Path, seconds: float) -> dict:
    _, visit = stored_visit(server, tmp, load_hand_model("right"))
    page = Page(server.base_url + "/")
    try:
        to_the_visits(page)
        page.ask(click="#visits .row")
        s = page.until("s.modelLoads === 1 && s.recordingFrames > 0 && s.firstPoseMs !== null", 60)
        first_ms = s["firstPoseMs"]
        s = page.ask(press="End")["stats"]  # paused, the hand still: the pin lands where aimed
        s = page.until(f"s.rendered > {s['rendered'] + 60}")
        x, y, _ = s["handScreen"]
        page.ask(click="#pin")
        page.ask(clickAt=[round(x), round(y)])
        page.ask(fill={"#note-body": "bench"}, click="#note-save")
        s = page.until("s.notes.length === 1 && s.notes[0].visible")
        pin_px = math.dist(s["notes"][0]["screen"][:2], (round(x), round(y)))
        page.ask(press="Space")
        errors, end = [], s["rendered"] + 60 * seconds
        while s["rendered"] < end:
            s = page.until(f"s.rendered > {s['rendered'] + 3}")
            n = s["notes"][0]
            if n["visible"]:
                errors.append(math.dist(n["screen"][:2], n["skinnedScreen"][:2]))
    finally:
        page.close()
    xr = measure_xr(server, visit, tmp)
    return {"page_frame_ms_p95": s["scriptMsP95"], "page_frame_ms_p95_two_hands_panel": xr["scriptMsP95"],
            "page_frame_ms_p50": s["scriptMsP50"], "page_frame_ms_p50_two_hands_panel": xr["scriptMsP50"],
            "page_frame_ms_breakdown": {"one_hand": s["scriptMsParts"],
                                        "two_hands_panel": xr["scriptMsParts"]},
            "load_average": os.getloadavg()[0], "xr_frames": xr["frames"],
            "xr_frames_per_s": round(xr["frames"] / xr["seconds"], 1),
            "annotation_anchor_error_px": max(errors),
            "annotation_pin_error_px": pin_px, "time_to_first_frame_ms": first_ms,
            "anchor_samples": len(errors), "frames": s["rendered"], "viewport": list(VIEW),
            "browser": "headless Chromium, SwiftShader WebGL", "hands": 1}


def measure_xr(server: ClinicServer, visit: str, tmp: Path, frames: int = 300) -> dict:
    """The visit in VR with the panel and two hands (tests/js/xr_panel.mjs --bench)."""
    r = subprocess.run(["node", str(XR_PANEL_JS), server.base_url, visit, "moreau", PASSWORD, str(tmp),
                        "--bench", str(frames)], capture_output=True, text=True, timeout=330)
    if r.returncode != 0:
        raise SystemExit(f"bench/doctor.py: the VR run failed: {r.stderr.strip()[-500:]}")
    out = json.loads(r.stdout)
    if not out["panel"] or out["paused"] or out["frames"] < frames:
        raise SystemExit(f"bench/doctor.py: the VR run did not play with the panel shown: {out}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("-o", "--out", type=Path, default=ROOT / "out" / "bench" / "doctor.json")
    args = ap.parse_args(argv)
    setup_logging(io.StringIO())
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["XDG_DATA_HOME"] = str(Path(tmp) / "patient-home")  # the device's credential
        server = ClinicServer(ClinicConfig(data=Path(tmp) / "data", port=0, quic=False))
        asyncio.run_coroutine_threadsafe(server.start(), loop).result(20)
        try:
            with server.clinic.db.session() as s:
                accounts.add_clinician(s, "moreau", "Dr Ada Moreau", PASSWORD)
            figures = measure(server, Path(tmp), args.seconds)
        finally:
            asyncio.run_coroutine_threadsafe(server.stop(), loop).result(20)
            loop.call_soon_threadsafe(loop.stop)
    text = json.dumps(figures, indent=2)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
