"""Clinical measurement accuracy (#16): synthetic recordings with known angles, measured as a
user measures them (`vrmi process` then `vrmi measure` on the video), against the same angle
functions applied to the true poses, so the convention is the same and the error the pipeline's.

    .venv/bin/python bench/clinical.py [--seconds 6]

Four recordings of a hand other than the demo's (another shape, length, skin, light and
background), each from its own view: "rom" from 60 degrees to the side (fist,
hyperextension, spread, opposition) and "rom-front" the same motion palm to the camera (the
two views' disagreement is the multi-view check), "tapping" from 30 degrees (thumb to index at 2.5 Hz, the
opening shrinking to half), "tremor" palm to the camera (held up, swaying slowly, a 6 Hz,
2 mm tremor), the last processed twice: as vrmi process does by default and with
--no-smoothing (the One Euro filter's effect on tremor). Writes out/bench/clinical.json; the
videos, sessions and measures stay in out/bench/clinical/ (--reuse measures those again).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from vrmi.hand import HandShape, load_hand_model
from vrmi.hand.articulation import build_articulation
from vrmi.measure import ANGLES, measure_recording
from vrmi.measure.motion import LOW_CONFIDENCE
from vrmi.pipeline.measure import run_measure
from vrmi.render import RayCaster
from vrmi.synth.sample import FOCAL, HEIGHT, WIDTH, render_frame
from vrmi.synth.skin import background, skin_texture

ROOT = Path(__file__).resolve().parents[1]
FPS = 30.0
HAND_LENGTH_MM = 172.0
TREMOR_HZ, TREMOR_MM = 6.0, 2.0
TAP_HZ = 2.5
_D = np.pi / 180


def _bump(u: np.ndarray, a: float, b: float) -> np.ndarray:
    """0 outside [a, b], rising to 1 at the middle and back (a raised cosine)."""
    x = np.clip((u - a) / (b - a), 0, 1)
    return 0.5 - 0.5 * np.cos(2 * np.pi * x)


def _root(n: int, yaw_deg: float) -> np.ndarray:
    palm_to_camera = Rotation.from_matrix(np.diag([-1.0, -1.0, 1.0]))
    return np.tile((Rotation.from_euler("y", yaw_deg * _D) * palm_to_camera).as_rotvec(), (n, 1))


def rom_motion(t: np.ndarray, yaw_deg: float = 60) -> np.ndarray:
    """(N, 28): fist, hyperextension, spread, opposition, seen yaw_deg from the palm's front."""
    u = t / t[-1]
    p = np.zeros((len(t), 28))
    p[:, 0:3] = _root(len(t), yaw_deg)
    p[:, 3:6] = [0.0, 0.06, 0.42]
    fist, hyper, spread, opp = _bump(u, 0, 0.3), _bump(u, 0.3, 0.5), _bump(u, 0.5, 0.7), _bump(u, 0.7, 1)
    for f in range(4):
        o = 12 + 4 * f
        p[:, o] = (85 * fist - 25 * hyper) * _D
        p[:, o + 1] = (0.75 - 0.5 * f) * 20 * spread * _D * (1 if f < 2 else 1.3)
        p[:, o + 2] = (100 * fist) * _D
        p[:, o + 3] = (70 * fist - 8 * hyper) * _D
    p[:, 6] = (30 * fist + 50 * opp) * _D
    p[:, 7] = (20 * spread) * _D
    p[:, 8] = (-25 * opp) * _D
    p[:, 9] = (40 * fist + 35 * opp) * _D
    p[:, 11] = (60 * fist + 50 * opp - 15 * hyper) * _D
    return p


# A pinch of this hand shape (thumb CMC flexion, abduction, twist, MCP flexion, abduction, IP;
# index MCP, PIP, DIP, degrees): the tips meet (found by least squares on the rest skeleton).
PINCH_THUMB = (10.0, -24.0, 4.0, 8.0, -1.0, 4.0)
PINCH_INDEX = (35.0, 45.0, 20.0)
OPEN_THUMB = (0.0, 15.0, 0.0, 0.0, 0.0, 0.0)


def tapping_motion(t: np.ndarray) -> np.ndarray:
    """(N, 28): thumb to index at TAP_HZ, the opening shrinking from full to half."""
    p = np.zeros((len(t), 28))
    p[:, 0:3] = _root(len(t), 30)
    p[:, 3:6] = [0.0, 0.05, 0.42]
    depth = np.interp(t, [0, t[-1]], [1.0, 0.5])
    closed = 1 - depth * 0.5 * (1 - np.cos(2 * np.pi * TAP_HZ * t))
    thumb, index = np.array(PINCH_THUMB), np.array(PINCH_INDEX)
    p[:, 6:12] = (np.array(OPEN_THUMB) + closed[:, None] * (thumb - OPEN_THUMB)) * _D
    p[:, [12, 14, 15]] = closed[:, None] * index * _D
    for f in range(1, 4):  # the other fingers half curled, out of the way
        p[:, 12 + 4 * f], p[:, 14 + 4 * f], p[:, 15 + 4 * f] = 50 * _D, 70 * _D, 40 * _D
    return p


def tremor_motion(t: np.ndarray) -> np.ndarray:
    """(N, 28): the hand held up, palm to the camera, fingers relaxed, swaying slowly, with a
    TREMOR_HZ tremor of TREMOR_MM across the image."""
    p = np.zeros((len(t), 28))
    p[:, 0:3] = _root(len(t), 0)
    p[:, 3:6] = [0.0, 0.06, 0.42]
    p[:, 3] += 0.01 * np.sin(2 * np.pi * 0.3 * t) + TREMOR_MM / 1000 * np.sin(2 * np.pi * TREMOR_HZ * t)
    for f in range(4):
        p[:, 12 + 4 * f], p[:, 14 + 4 * f], p[:, 15 + 4 * f] = 10 * _D, 15 * _D, 5 * _D
    p[:, 6], p[:, 9] = 10 * _D, 10 * _D
    return p


def render(folder: Path, params: np.ndarray, model, shape: HandShape, seed: int) -> Path:
    K = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1]])
    caster = RayCaster(K, WIDTH, HEIGHT)
    art = build_articulation(model)
    rest = model.rest(shape)
    texture, bg = skin_texture(1024, seed), background(WIDTH, HEIGHT, seed)
    texture = np.clip(texture * np.array([0.8, 0.9, 1.05]), 0, 255).astype(np.uint8)  # another skin
    rng = np.random.default_rng(seed)
    video = folder / "video.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"mp4v"), FPS, (WIDTH, HEIGHT))
    quats = art.quats(params)
    for i in range(len(params)):
        verts, _ = model.pose(rest, quats[i], params[i, 3:6])
        frame = render_frame(caster, model, verts, texture, bg, rng)
        writer.write(np.clip(frame * 0.85 + 10, 0, 255).astype(np.uint8))  # dimmer light
    writer.release()
    (folder / "intrinsics.json").write_text(json.dumps(
        {"fx": FOCAL, "fy": FOCAL, "cx": WIDTH / 2, "cy": HEIGHT / 2, "width": WIDTH, "height": HEIGHT}))
    return video


def truth_measures(params: np.ndarray, t: np.ndarray, model, shape: HandShape):
    art = build_articulation(model)
    return measure_recording(model, shape, "user-hand-length", "file", art.quats(params), params[:, 3:6],
                             np.ones(len(t)), t, np.arange(len(t)))


def run_clip(name: str, params: np.ndarray, t: np.ndarray, model, shape, work: Path, reuse: bool,
             seed: int, variant: str = "", process_args: tuple[str, ...] = ()) -> dict:
    """Render (once), process with process_args into session<variant>.mcap (unless reuse and
    it is there) and measure one recording, timing `vrmi measure`'s job."""
    folder = work / name
    session = folder / f"session{variant}.mcap"
    if not (reuse and session.exists()):
        folder.mkdir(parents=True, exist_ok=True)
        video = folder / "video.mp4"
        if not (reuse and video.exists()) or not variant:
            render(folder, params, model, shape, seed)
        cmd = [sys.executable, "-m", "vrmi.cli", "process", str(video), "-o", str(session), "--intrinsics",
               str(folder / "intrinsics.json"), "--hand-length-mm", str(HAND_LENGTH_MM), "--no-texture",
               *process_args]
        subprocess.run(cmd, check=True, capture_output=True)
    start = time.perf_counter()
    doc = run_measure(session, folder / f"measures{variant}")
    seconds = time.perf_counter() - start
    from vrmi.pipeline.measure import measure_session

    got = measure_session(session).measured
    return {"doc": doc, "got": got, "truth": truth_measures(params, t, model, shape), "seconds": seconds,
            "duration_s": float(t[-1] - t[0] + 1 / FPS)}


GROUPS = {"finger MCP flexion": ("mcp", "flexion"), "PIP flexion": ("pip", "flexion"),
          "DIP flexion": ("dip", "flexion"), "MCP abduction": ("mcp", "abduction")}


def group_of(s) -> str:
    if s.finger == "thumb":
        return "thumb"
    return next(g for g, (j, m) in GROUPS.items() if (s.joint, s.motion) == (j, m))


def angle_errors(clips: list[dict]) -> dict:
    errs: dict[str, list[np.ndarray]] = {}
    big_flagged, big = 0, 0
    for c in clips:
        got, truth = c["got"], c["truth"]
        err = np.abs(got.angles - truth.angles)
        seen = np.isfinite(err) & (got.confidence >= LOW_CONFIDENCE)
        for k, s in enumerate(ANGLES):
            errs.setdefault(group_of(s), []).append(err[seen[:, k], k])
        large = np.isfinite(err) & (err > 10)
        big += int(large.sum())
        big_flagged += int((large & (got.confidence < LOW_CONFIDENCE)).sum())
    groups = {g: float(np.concatenate(v).mean()) for g, v in errs.items() if len(np.concatenate(v))}
    per_joint = {}
    for k, s in enumerate(ANGLES):
        e = np.concatenate([np.abs(c["got"].angles[:, k] - c["truth"].angles[:, k])[
            c["got"].confidence[:, k] >= LOW_CONFIDENCE] for c in clips])
        e = e[np.isfinite(e)]
        per_joint[s.name] = {"mae_deg": float(e.mean()) if len(e) else None, "frames_seen": int(len(e))}
    allerr = np.concatenate([np.concatenate(v) for v in errs.values()])
    return {"angle_mae_deg": float(allerr.mean()), "groups": groups, "per_joint": per_joint,
            "angle_mae_deg_worst_group": max(groups.values()),
            "low_confidence_flagged_ratio": big_flagged / big if big else None, "frames_error_over_10": big}


def all_frames_mae(clips: list[dict]) -> float:
    """The angle error over every tracked frame, confident or not: what the confidence saves."""
    return float(np.nanmean(np.concatenate([np.abs(c["got"].angles - c["truth"].angles).ravel()
                                            for c in clips])))


def two_views(a: dict, b: dict) -> dict:
    """The same motion seen from two views: how far the two measurements of each flexion
    angle disagree (every tracked frame of both), as two real cameras on one hand would show."""
    flexion = [k for k, s in enumerate(ANGLES) if s.motion == "flexion"]
    d = np.abs(a["got"].angles[:, flexion] - b["got"].angles[:, flexion])
    d = d[np.isfinite(d)]
    return {"flexion_disagreement_deg_mean": float(d.mean()),
            "flexion_disagreement_deg_median": float(np.median(d))}


def rom_tam_errors(clip: dict) -> dict:
    got, truth = clip["got"].measures, clip["truth"].measures
    rom, extremes = {}, {}
    for s in ANGLES:
        g, t = got["rom"][s.name], truth["rom"][s.name]
        if g["status"] == t["status"] == "ok" and t["arc_deg"] > 10:
            rom[s.name] = max(abs(g["min_deg"] - t["min_deg"]), abs(g["max_deg"] - t["max_deg"]))
            extremes[s.name] = {"measured": [round(g["min_deg"], 1), round(g["max_deg"], 1)],
                                "true": [round(t["min_deg"], 1), round(t["max_deg"], 1)],
                                "confidence": [round(g["min_confidence"], 2), round(g["max_confidence"], 2)],
                                "low_confidence": g["low_confidence"]}
    tam = {f: abs(got["tam"][f]["tam_deg"] - truth["tam"][f]["tam_deg"])
           for f in ("index", "middle", "ring", "little")
           if got["tam"][f]["status"] == truth["tam"][f]["status"] == "ok"}
    return {"rom_extreme_error_deg": rom, "rom_extremes": extremes, "tam_error_deg": tam}


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--reuse", action="store_true", help="measure the sessions a last run left in "
                    "out/bench/clinical/ again, without rendering and processing")
    args = ap.parse_args()
    model = load_hand_model("right")
    shape = model.with_length(HandShape(np.random.default_rng(42).normal(0, 1.0, model.num_betas)),
                              HAND_LENGTH_MM / 1000)
    t = np.arange(int(args.seconds * FPS)) / FPS
    work = ROOT / "out" / "bench" / "clinical"
    rom = run_clip("rom", rom_motion(t), t, model, shape, work, args.reuse, 7)
    front = run_clip("rom-front", rom_motion(t, 0), t, model, shape, work, args.reuse, 10)
    tap = run_clip("tapping", tapping_motion(t), t, model, shape, work, args.reuse, 8)
    shaky = run_clip("tremor", tremor_motion(t), t, model, shape, work, args.reuse, 9)
    raw = run_clip("tremor", tremor_motion(t), t, model, shape, work, args.reuse, 9, "-raw",
                   ("--no-smoothing",))
    angles = angle_errors([rom, front, tap, shaky])
    rt = rom_tam_errors(rom)
    tremor = {f: v for f, v in shaky["got"].measures["tremor"].items() if v["status"] == "ok"}
    tremor_raw = {f: v for f, v in raw["got"].measures["tremor"].items() if v["status"] == "ok"}
    got_tap, true_tap = tap["got"].measures["tapping"], tap["truth"].measures["tapping"]
    minutes = sum(c["duration_s"] for c in (rom, front, tap, shaky)) / 60
    result = {
        "angle_mae_deg": angles["angle_mae_deg"],
        "angle_mae_deg_worst_group": angles["angle_mae_deg_worst_group"],
        "rom_extreme_error_deg_max": max(rt["rom_extreme_error_deg"].values()),
        "tam_error_deg_mean": float(np.mean(list(rt["tam_error_deg"].values()))),
        "tremor_freq_error_hz": _mean([abs(v["frequency_hz"] - TREMOR_HZ) for v in tremor.values()]),
        "tremor_amp_error_ratio": _mean([abs(v["amplitude_mm"] / TREMOR_MM - 1) for v in tremor.values()]),
        "tremor_amp_error_ratio_no_smoothing": _mean([abs(v["amplitude_mm"] / TREMOR_MM - 1)
                                                      for v in tremor_raw.values()]),
        "tapping_rate_error_ratio": abs(got_tap["rate_hz"] / TAP_HZ - 1)
        if got_tap["status"] == "ok" else None,
        "tapping_amplitude_error_ratio": abs(got_tap["amplitude_mm"] / true_tap["amplitude_mm"] - 1)
        if got_tap["status"] == "ok" else None,
        "low_confidence_flagged_ratio": angles["low_confidence_flagged_ratio"],
        "measure_seconds_per_minute": sum(c["seconds"] for c in (rom, front, tap, shaky)) / minutes,
        "detail": {"mae_deg_per_clip": {c: angle_errors([x])["angle_mae_deg"]
                                        for c, x in (("rom, 60 deg", rom), ("rom, front", front),
                                                     ("tapping, 30 deg", tap), ("tremor, front", shaky))},
                   "mae_deg_all_tracked_frames": all_frames_mae([rom, front, tap, shaky]),
                   "two_views": two_views(rom, front),
                   "groups_mae_deg": angles["groups"], "per_joint": angles["per_joint"],
                   "frames_error_over_10": angles["frames_error_over_10"], **rt,
                   "tremor": {f: {k: v[k] for k in ("frequency_hz", "amplitude_mm")}
                              for f, v in tremor.items()},
                   "tremor_no_smoothing": {f: {k: v[k] for k in ("frequency_hz", "amplitude_mm")}
                                           for f, v in tremor_raw.items()},
                   "tremor_truth_measured": {f: {k: v.get(k) for k in ("frequency_hz", "amplitude_mm")}
                                             for f, v in shaky["truth"].measures["tremor"].items()},
                   "tremor_truth": {"frequency_hz": TREMOR_HZ, "amplitude_mm": TREMOR_MM},
                   "tapping": {k: got_tap.get(k) for k in ("taps", "rate_hz", "amplitude_mm",
                                                            "amplitude_decrement", "reason")},
                   "tapping_truth": {k: true_tap.get(k) for k in ("taps", "rate_hz", "amplitude_mm",
                                                                   "amplitude_decrement")},
                   "tracked": {"rom": rom["doc"]["frames"], "rom-front": front["doc"]["frames"],
                               "tapping": tap["doc"]["frames"],
                               "tremor": shaky["doc"]["frames"]},
                   "seconds_per_clip": args.seconds, "fps": FPS}}
    out = ROOT / "out" / "bench" / "clinical.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "detail"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
