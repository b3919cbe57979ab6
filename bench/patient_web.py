"""The patient's side in the browser (#15): out/bench/patient_web.json.

    .venv/bin/python bench/patient_web.py

- browser_detect_fps: the patient's page in headless Chromium here, a real hand video as its
  camera, against a real ClinicServer: landmarks a second from the page's own detection
  times (MediaPipe Hands on SwiftShader, this CPU; a phone's GPU runs it in real time).
- live_uplink_bytes_per_frame: the landmarks message with a hand (streaming/landmarks.py).
- server_ms_per_live_frame: the server's fit of one frame of landmarks (pipeline.remote_fit),
  the median over 300 frames of MediaPipe landmarks of a real video's frames, in this process;
  live_rooms_per_core: rooms at 30 frames a second that one core's fitting time holds.
- live_uplink_bytes_per_two_hand_frame, server_ms_per_two_hand_frame, two_hand_fit_ratio: the
  same frames each with its mirror twin as the second hand (both hands in view), run
  alternately with the one-hand frames in this process (medians of 3 runs each).
- upload_resume_ok: tests/test_web_patient.py's upload through a cut connection and a reload
  (the page resumes from the server's offset), run here.
- processing_*, distributed_*: bench/clinic_jobs.py's measure().
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "bench"))

OUT = ROOT / "out" / "bench" / "patient_web.json"


def browser_detect_fps() -> dict:
    from test_web_patient import VIDEO, Clinic, drive, make_cameras

    if not VIDEO.is_file():
        return {"browser_detect_fps": None, "browser_note": f"{VIDEO} absent"}
    with tempfile.TemporaryDirectory(prefix="vrmi-bench-web-") as tmp:
        cameras = make_cameras(Path(tmp))
        clinic = Clinic(Path(tmp) / "clinic")
        try:
            _, secret = clinic.invite()
            out = drive({"video": str(cameras["hd"]), "phone": True, "allowCamera": True, "steps": [
                {"goto": f"{clinic.base}/join#invite={secret}"},
                {"until": "s.screen === 'consent'"}, {"tap": "#consent-yes"},
                {"until": "s.detections >= 12", "timeout_ms": 240_000}]}, timeout_s=400)
        finally:
            clinic.close()
    ms = out["stats"][-1]["detectMs"][1:]  # the first includes MediaPipe's start
    return {"browser_detect_fps": round(1000 / statistics.median(ms), 2),
            "browser_detect_ms_median": round(statistics.median(ms)),
            "browser_note": "headless Chromium, WebGL on SwiftShader, this 2-core CPU"}


def _with_twin(m):
    """m with its mirror twin beside it (x mirrored, the other side) as the frame's second hand."""
    import dataclasses

    from vrmi.streaming.landmarks import HandLandmarks

    twin = HandLandmarks(m.score, "left" if m.side == "right" else "right",
                         m.image * [-1, 1] + [1, 0], m.world * [-1, 1, 1])
    return dataclasses.replace(m, second=twin)


def _fit_ms(frames) -> float:
    from vrmi.pipeline.remote_fit import RemoteFit

    fit, times = RemoteFit(), []
    for m in frames:
        began = time.perf_counter()
        fit.step(m)
        times.append((time.perf_counter() - began) * 1000)
    fit.close()
    return statistics.median(times[30:])  # past the start, the side votes and the shape fit


def server_fit() -> dict:
    from test_clinic_live_fit import landmark_frames
    from vrmi.streaming.landmarks import encode_landmarks

    frames = landmark_frames(300)
    two = [_with_twin(m) for m in frames]
    # Alternated, so that both see the same load; the medians of 3 runs each.
    one_ms, two_ms = [], []
    for _ in range(3):
        one_ms.append(_fit_ms(frames))
        two_ms.append(_fit_ms(two))
    ms, ms2 = statistics.median(one_ms), statistics.median(two_ms)
    return {"live_uplink_bytes_per_frame": len(encode_landmarks(frames[0])),
            "server_ms_per_live_frame": round(ms, 2),
            "live_rooms_per_core": round(1000 / (ms * 30), 1),
            "live_uplink_bytes_per_two_hand_frame": len(encode_landmarks(two[0])),
            "server_ms_per_two_hand_frame": round(ms2, 2),
            "two_hand_fit_ratio": round(ms2 / ms, 2)}


def upload_resume() -> dict:
    test = "tests/test_web_patient.py::test_phone_capture_recorded_and_sent_through_a_cut_and_a_reload"
    # This checkout's package, not whatever the interpreter's environment installs.
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT / "src"),
                                                                     os.environ.get("PYTHONPATH")]))}
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", test], cwd=ROOT, capture_output=True,
                       text=True, env=env)
    return {"upload_resume_ok": r.returncode == 0,
            "upload_resume_test": r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr[-300:]}


def main() -> int:
    from clinic_jobs import measure as jobs

    result = {**server_fit(), **browser_detect_fps(), **upload_resume(), **jobs()}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
