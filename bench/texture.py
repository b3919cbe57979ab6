"""Texture benchmark (issue 3): writes out/bench/texture.json and side-by-side pictures.

  .venv/bin/python bench/texture.py [--quick]

1. Synthetic sample (known texture and poses, out/bench/texture_sample, made
   here): online fusion with ground-truth poses and with the pose pipeline's
   estimated poses (as tracked, and refined on the silhouette as `vrmi process` stores them:
   refine_track, with the mesh's mean vertex error in the image against the true mesh); PSNR, MSE,
   SSIM over the texels seen, coverage of palm and back; JPEG size. Speed:
   fusion in-line after the pose pass (fps_ratio_with_fusion) and in the
   background beside MediaPipe (fps_ratio_background_fusion).
   PSNR is given as measured ("abs", the albedo convention of shading.py) and
   after one exposure gain per channel (the unknowable light level, see
   quality.exposure_matched): the headline figures are the latter.
2. Detail: a texture with 2.5 mm dark spots and thin lines, rendered along the
   sample's ground-truth poses, fused, and the spots' contrast kept measured.
3. Two photos (a palm and a back frame of the sample): seconds (median of 3)
   and PSNR.
4. Real video (../shared/testdata): texture from even key frames, re-rendered
   into held-out frames under each one's own light, fitted on the frame divided by the
   texture and levelled per channel (rerender_psnr_real_db; a tint of the whole texture
   does not show in it), or fitted on the frame alone (rerender_psnr_real_photo_light_db);
   PSNR / SSIM inside the hand's mask; pictures saved.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from vrmi.hand import HandShape, load_hand_model  # noqa: E402
from vrmi.render.raycast import SPECULAR_EXPONENT, SPECULAR_PEAK  # noqa: E402
from vrmi.texture import BackgroundFuser, FusionOptions, TextureFuser  # noqa: E402
from vrmi.texture import quality as Q  # noqa: E402
from vrmi.texture.formats import compact_jpeg  # noqa: E402

OUT = REPO / "out" / "bench"
TESTDATA = REPO.parent / "shared" / "testdata"


def read_frames(path: Path) -> list[np.ndarray]:
    from vrmi.capture import open_source

    return [f.image for f in open_source(str(path))]


def load_sample():
    """The synthetic sample (made here once): (folder, truth.npz, intrinsics dict, K (3, 3), true
    texture, decoded frames, model, true rest hand)."""
    from vrmi.synth.sample import synthesize

    sample = OUT / "texture_sample"
    if not (sample / "truth.npz").exists():
        synthesize(sample, seconds=4.0, fps=30.0)
    truth_npz = np.load(sample / "truth.npz")
    intr = json.loads((sample / "intrinsics.json").read_text())
    K = np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
    model = load_hand_model("right")
    rest = model.rest(HandShape(truth_npz["betas"], float(truth_npz["scale"])))
    return (sample, truth_npz, intr, K, cv2.imread(str(sample / "texture.png")),
            read_frames(sample / "video.mp4"), model, rest)


def track_options(intr):
    from vrmi.pose import TrackOptions
    from vrmi.records import Intrinsics

    return TrackOptions(hand_length_mm=182.0, intrinsics=Intrinsics(
        intr["fx"], intr["fy"], intr["cx"], intr["cy"], intr["width"], intr["height"]))


def estimate(sample: Path, intr: dict):
    """The pose pipeline on the sample's video, refined as `vrmi process` refines it (every 6th
    frame and the texture's key frames): (track, refined frames, frames refined, key frames
    {index: relative sharpness}, seconds refining)."""
    from vrmi.capture import open_source
    from vrmi.pipeline.offline import refine_frames
    from vrmi.pose import track

    tr = track(open_source(str(sample / "video.mp4")), track_options(intr))
    cv2.setRNGSeed(0)  # GrabCut's start: the same refinement whatever ran before in this process
    start = time.perf_counter()
    refined, n_refined, chosen = refine_frames(tr, str(sample / "video.mp4"), lambda *a: None)
    return tr, refined, n_refined, chosen, time.perf_counter() - start


def fuse(model, rest, K, frames, quats, translations, times, chosen=None, **opts):
    """chosen: {frame position: relative sharpness} of key frames chosen beforehand (as
    `vrmi process` does while refining); else the fuser chooses."""
    h, w = frames[0].shape[:2]
    fu = TextureFuser(model, rest, K, w, h, options=FusionOptions(keep_keyframes=False, **opts))
    start = time.perf_counter()
    keys = 0
    for i, (f, q, t, s) in enumerate(zip(frames, quats, translations, times)):
        if q is None or not np.all(np.isfinite(q)):
            continue
        if chosen is None:
            keys += fu.add(f, q, t, s)
        elif i in chosen:
            keys += fu.add_key(f, q, t, s, chosen[i])
    tex = fu.texture()
    seconds = time.perf_counter() - start
    return fu, tex, seconds, keys


def scores(tex, truth, seen):
    matched = Q.exposure_matched(tex, truth, seen)
    return {"psnr_abs_db": Q.psnr(tex, truth, seen), "psnr_db": Q.psnr(matched, truth, seen),
            "mse": Q.mse(matched, truth, seen), "ssim": Q.ssim(matched, truth, seen)}


def detail_texture(base: np.ndarray, atlas, rng) -> tuple[np.ndarray, np.ndarray, float]:
    """Dark 2.5 mm spots and 0.5 mm lines on the sample's skin; (texture, spot centres, radius)."""
    tex = base.copy()
    mm_per_texel = float(np.sqrt(np.median(atlas.area))) * 1000
    radius = 1.25 / mm_per_texel
    mask = cv2.erode(atlas.mask.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    ys, xs = np.nonzero(mask)
    pick = rng.choice(len(xs), 400, replace=False)
    centres = []
    for i in pick:
        c = np.array([xs[i], ys[i]], float)
        if all(np.hypot(*(c - d)) > 8 * radius for d in centres):
            centres.append(c)
        if len(centres) == 80:
            break
    for c in centres:
        cv2.circle(tex, (int(c[0] * 16), int(c[1] * 16)), int(radius * 16), (60, 70, 100), -1,
                   cv2.LINE_AA, shift=4)
    for _ in range(20):
        i = rng.integers(len(xs))
        p = np.array([xs[i], ys[i]])
        q = p + rng.integers(-60, 60, 2)
        cv2.line(tex, tuple(int(v) for v in p), tuple(int(v) for v in q), (70, 80, 110),
                 max(1, int(round(0.5 / mm_per_texel))), cv2.LINE_AA)
    return tex, np.array(centres), radius


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer frames and runs (a smoke test)")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    sample, truth_npz, intr, K, truth, frames, model, rest = load_sample()
    n = len(frames)
    res: dict = {}

    # 1a. ground-truth poses
    fu, tex, sec, keys = fuse(model, rest, K, frames, truth_npz["quats"], truth_npz["translations"],
                              truth_npz["times"])
    seen = fu.atlas.scatter(fu.state.seen())
    gt = scores(tex, truth, seen)
    cov = fu.coverage()
    light = fu.state.lighting.refit()
    jpeg, jq = compact_jpeg(tex)
    res.update(psnr_gt_pose_db=gt["psnr_db"], psnr_gt_pose_abs_db=gt["psnr_abs_db"],
               mse_gt_pose=gt["mse"], ssim_gt_pose=gt["ssim"],
               coverage_back=cov["back"], coverage_palm=cov["palm"],
               texture_bytes_jpeg=len(jpeg), texture_jpeg_quality=jq,
               texture_bytes_png=len(cv2.imencode(".png", tex)[1]),
               fusion_ms_per_frame=1000 * sec / n, fusion_ms_per_key_frame=1000 * sec / max(keys, 1),
               key_frames=keys, frames=n, **highlight_found(light))
    cv2.imwrite(str(OUT / "texture_gt_pose.png"), np.hstack([tex, truth]))
    print(f"GT poses: {keys} key frames of {n}, PSNR {gt['psnr_db']:.2f} dB "
          f"(abs {gt['psnr_abs_db']:.2f}), SSIM {gt['ssim']:.3f}, coverage palm "
          f"{cov['palm']:.3f} back {cov['back']:.3f}, {1000 * sec / n:.1f} ms/frame, "
          f"JPEG {len(jpeg)} B; highlight found {res['highlight_off_deg']} degrees off the "
          f"renderer's, exponent {light.p:.0f} ({SPECULAR_EXPONENT:.0f}), peak {light.ks:.0f} "
          f"({SPECULAR_PEAK:.0f}) grey levels")

    # 1b. estimated poses (the pose pipeline on the same video)
    from vrmi.records import Intrinsics, PoseFrame

    tr, refined_frames, n_refined, chosen, sec_refine = estimate(sample, intr)
    est_rest = tr.model.rest(tr.shape)
    times = [f.time_s for f in tr.frames]
    est = {}
    for refine, track_frames in ((False, tr.frames), (True, refined_frames)):
        q = [f.quats if f.tracked else None for f in track_frames]
        t = [f.translation if f.tracked else None for f in track_frames]
        fu_e, tex_e, sec_e, keys_e = fuse(tr.model, est_rest, K, frames, q, t, times,
                                          chosen if refine else None)
        seen_e = fu_e.atlas.scatter(fu_e.state.seen())
        est[refine] = (scores(tex_e, truth, seen_e), fu_e.coverage(), sec_e, tex_e,
                       vertex_error_px(tr.model, est_rest, track_frames, model, rest, truth_npz, K))
    q = [f.quats if f.tracked else None for f in tr.frames]
    t = [f.translation if f.tracked else None for f in tr.frames]
    bg = live_ratio(frames, tr, K, q, t, times, track_options(intr))
    e0, e1 = est[False][0], est[True][0]
    res.update(psnr_est_pose_db=e1["psnr_db"], psnr_est_pose_abs_db=e1["psnr_abs_db"],
               mse_est_pose=e1["mse"], ssim_est_pose=e1["ssim"],
               psnr_est_pose_unrefined_db=e0["psnr_db"], ssim_est_pose_unrefined=e0["ssim"],
               coverage_back_est=est[True][1]["back"], coverage_palm_est=est[True][1]["palm"],
               pipeline_fps=tr.fps, mediapipe_fps=n / tr.seconds_detect,
               fps_ratio_with_fusion=(n / (tr.seconds + est[False][2])) / (n / tr.seconds_detect),
               vertex_error_px_est=est[False][4], vertex_error_px_refined=est[True][4],
               jitter_mm_est=jitter_mm(tr.model, est_rest, tr.frames),
               jitter_mm_refined=jitter_mm(tr.model, est_rest, refined_frames),
               jitter_mm_truth=jitter_mm(model, rest, [
                   PoseFrame(i, float(ts), True, 1.0, q_, t_) for i, (ts, q_, t_) in enumerate(
                       zip(truth_npz["times"], truth_npz["quats"], truth_npz["translations"]))]),
               frames_refined=n_refined, refine_ms_per_frame=1000 * sec_refine / n, **bg)
    cv2.imwrite(str(OUT / "texture_est_pose.png"), np.hstack([est[True][3], truth]))
    print(f"refinement: {n_refined} frames refined, median vertex error in the image "
          f"{est[False][4]:.2f} -> {est[True][4]:.2f} px, {1000 * sec_refine / n:.0f} ms/frame; "
          f"keypoint jitter {res['jitter_mm_est']:.2f} -> {res['jitter_mm_refined']:.2f} mm/frame² "
          f"(truth {res['jitter_mm_truth']:.2f})")
    print(f"estimated poses: PSNR {e1['psnr_db']:.2f} dB refined, {e0['psnr_db']:.2f} unrefined; "
          f"SSIM {e1['ssim']:.3f} / {e0['ssim']:.3f}; MSE {e1['mse']:.1f}; pipeline+fusion at "
          f"{res['fps_ratio_with_fusion']:.2f} of MediaPipe-alone fps in-line, "
          f"{bg['fps_ratio_background_fusion']:.2f} with fusion in the background "
          f"({bg['key_frames_background']} key frames merged)")

    # 2. detail contrast
    rng = np.random.default_rng(3)
    dtex, centres, radius = detail_texture(truth, fu.atlas, rng)
    step = 4 if args.quick else 2
    dframes = render_along(model, rest, K, truth_npz, dtex, frames[0] * 0 + 110, rng, step)
    fu_d, tex_d, _, _ = fuse(model, rest, K, dframes, truth_npz["quats"][::step],
                             truth_npz["translations"][::step], truth_npz["times"][::step])
    seen_d = fu_d.atlas.scatter(fu_d.state.seen())
    ok = np.array([seen_d[int(c[1]), int(c[0])] for c in centres])
    kept = Q.detail_contrast(Q.exposure_matched(tex_d, dtex, seen_d).astype(np.uint8), dtex,
                             centres[ok], radius)
    res.update(detail_contrast_kept=float(np.median(kept)), detail_spots=int(ok.sum()),
               detail_spot_radius_texels=float(radius),
               detail_spots_visible_share=float(np.mean(kept > 0.5)))
    print(f"detail: {ok.sum()} spots of 2.5 mm seen, median contrast kept "
          f"{np.median(kept):.2f}, {100 * np.mean(kept > 0.5):.0f} % keep more than half")

    # 3. two photos
    from vrmi.texture.photos import texture_from_photos

    cam = Intrinsics(intr["fx"], intr["fy"], intr["cx"], intr["cy"], intr["width"], intr["height"])
    runs = []
    for _ in range(1 if args.quick else 3):
        r = texture_from_photos(frames[0], frames[105], intrinsics=(cam, cam), hand_length_mm=182)
        runs.append(r)
    seen_p = r.confidence > 0
    sp = scores(r.texture, truth, seen_p)
    res.update(seconds_two_photos=float(np.median([x.seconds for x in runs])),
               seconds_two_photos_after_fit=float(np.median([x.seconds - x.seconds_fit
                                                             for x in runs])),
               psnr_two_photos_db=sp["psnr_db"], coverage_two_photos=r.coverage)
    # The same machine's speed in this run, for the absolute target: the time in MediaPipe
    # tracking frames (~12 ms each on a quiet machine of this kind).
    res["two_photos_in_mediapipe_frames"] = res["seconds_two_photos"] * res["mediapipe_fps"]
    print(f"two photos: {res['seconds_two_photos']:.2f} s (after detection+fit "
          f"{res['seconds_two_photos_after_fit']:.2f} s; the time of "
          f"{res['two_photos_in_mediapipe_frames']:.0f} MediaPipe frames in this run), PSNR "
          f"{sp['psnr_db']:.2f} dB, coverage {r.coverage}")

    # 4. real video: re-render error on held-out frames
    video = TESTDATA / "video" / "mediapipe_samples" / "hand_landmarker_test_video.mp4"
    if video.exists():
        res.update(rerender_real(video, quick=args.quick))
    else:
        res["rerender_psnr_real_db"] = None
        print(f"real video: {video} absent, skipped")

    (OUT / "texture.json").write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {OUT / 'texture.json'}")
    return 0


def render_along(model, rest, K, truth, texture, background, rng, step: int = 1) -> list:
    """The sample's camera (synth.sample.render_frame; rng None: exact shading, no softness or
    noise) along its true poses, every step-th frame, with another texture, not encoded."""
    from vrmi.render import RayCaster
    from vrmi.synth.sample import render_frame

    h, w = background.shape[:2]
    caster = RayCaster(K, w, h)
    return [render_frame(caster, model, model.pose(rest, q, t)[0], texture, background, rng)
            for q, t in zip(truth["quats"][::step], truth["translations"][::step])]


def highlight_found(light) -> dict:
    """The highlight the lighting fit found against the one the sample was rendered with
    (render.shade: Blinn-Phong around the half vector of the light and the camera axis)."""
    from vrmi.render.raycast import LIGHT_DIR

    half = LIGHT_DIR / np.linalg.norm(LIGHT_DIR) + np.array([0.0, 0, -1])
    half /= np.linalg.norm(half)
    off = float(np.degrees(np.arccos(np.clip(light.h @ half, -1, 1)))) if light.ks > 0 else None
    return {"highlight_off_deg": off, "highlight_exponent": light.p, "highlight_peak": light.ks}


def jitter_mm(model, rest, frames) -> float:
    """Median over keypoints and frames of |second difference| of the 21 posed keypoints,
    mm per frame^2: how much the stored animation shakes (tracked runs only)."""
    kp = [model.pose(rest, f.quats, f.translation)[1] if f.tracked else None for f in frames]
    acc = [np.linalg.norm(a - 2 * b + c, axis=1) for a, b, c in zip(kp, kp[1:], kp[2:])
           if a is not None and b is not None and c is not None]
    return 1000 * float(np.median(np.concatenate(acc)))


def vertex_error_px(model, rest, frames, true_model, true_rest, truth, K) -> float:
    """Median over tracked frames of the per-frame mean image distance between the posed mesh's
    vertices and the true mesh's (same topology), pixels."""
    from vrmi.hand import lbs

    errors = []
    for f in frames:
        if f.tracked:
            v, _ = model.pose(rest, f.quats, f.translation)
            g, _ = true_model.pose(true_rest, truth["quats"][f.index], truth["translations"][f.index])
            errors.append(np.linalg.norm(lbs.project(v, K) - lbs.project(g, K), axis=1).mean())
    return float(np.median(errors))


def live_ratio(frames, tr, K, quats, translations, times, options, runs: int = 3) -> dict:
    """Fusion beside a live pose pipeline, on decoded frames, back to back, medians of runs:
    MediaPipe alone; the pose pipeline (track, as bench/pose.py times it); MediaPipe with each
    tracked frame offered to a background TextureFuser (its worker process) as it comes. The
    pipeline with fusion = MediaPipe-with-fusion time + the pipeline's own non-detection time."""
    import statistics

    from vrmi.capture.source import Frame, FrameSource
    from vrmi.pipeline.live_texture import KEY_FRAME_GAP_S
    from vrmi.pose import track
    from vrmi.pose.detector import HandDetector

    h, w = frames[0].shape[:2]
    n = len(frames)
    # As `vrmi patient` runs it (pipeline/live_texture.py: LiveTexture); `vrmi process` fuses after
    # the pose pass instead (fps_ratio_with_fusion).
    fu = BackgroundFuser(tr.model, tr.model.rest(tr.shape), K, w, h, options=FusionOptions(
        keep_keyframes=False, min_gap_s=KEY_FRAME_GAP_S))
    fu.flush()  # the worker process started (as a live session's is before the hand shows)
    def mediapipe_alone():
        with HandDetector(video=True) as det:
            det.detect(frames[0])  # model start-up outside the timings
            start = time.perf_counter()
            for f in frames:
                det.detect(f)
            return time.perf_counter() - start

    def pose_pipeline_extra():
        source = FrameSource("bench", (Frame(i, t, im) for i, (t, im) in enumerate(zip(times, frames))),
                             w, h, 30.0, n)
        t = track(source, options)
        return t.seconds - t.seconds_detect

    def mediapipe_with_fusion(run):
        with HandDetector(video=True) as det:
            det.detect(frames[0])
            start = time.perf_counter()
            for f, qq, tt, ts in zip(frames, quats, translations, times):
                det.detect(f)
                if qq is not None:
                    fu.add(f, qq, tt, ts + 1000.0 * run)  # each run's frames after the last's
            return time.perf_counter() - start

    alone, fit, live = [], [], []
    for run in range(runs):
        # The order alternates, so a machine that speeds up or slows down favours neither.
        steps = [(alone, mediapipe_alone, ()), (fit, pose_pipeline_extra, ()),
                 (live, mediapipe_with_fusion, (run,))]
        for out, measure, args in (steps if run % 2 == 0 else steps[::-1]):
            out.append(measure(*args))
    views = fu.views
    fu.close()
    a, f_, l_ = (statistics.median(x) for x in (alone, fit, live))
    per_run = [(x + y) / (z + y) for x, y, z in zip(alone, fit, live)]
    return {"fps_ratio_background_fusion": (n / (l_ + f_)) / (n / a),
            "fps_ratio_pose_only": (n / (a + f_)) / (n / a),
            # The same over the pose pipeline without fusion: what the fusion itself costs.
            "fps_ratio_background_vs_pose": (a + f_) / (l_ + f_),
            "fps_ratio_background_vs_pose_runs": per_run,
            "key_frames_background": views}


def rerender_real(video: Path, quick: bool) -> dict:
    """Build the texture from even frames' key frames, re-render odd frames, compare in the mask."""
    from vrmi.capture import open_source
    from vrmi.pose import TrackOptions, track
    from vrmi.pose.refine import refine_track
    from vrmi.texture import KeyFrameChooser
    from vrmi.texture.shading import Lighting
    from vrmi.texture.view import extract_view

    tr = track(open_source(str(video)), TrackOptions())
    frames = read_frames(video)
    K = tr.header.intrinsics.K
    h, w = frames[0].shape[:2]
    rest = tr.model.rest(tr.shape)
    # The poses and texture as `vrmi process` makes them (refine_frames, fuse_texture), the key
    # frames chosen among the even frames only (held-out frames are never refined themselves):
    # refined on the silhouette there and every 6th frame, the corrections carried to the
    # others, the texture fused from those key frames. Each PSNR is over the mask of the mesh
    # as posed for that figure.
    chooser = KeyFrameChooser(tr.model, rest, K, w, h, FusionOptions())
    cv2.setRNGSeed(0)
    tr.frames, _ = refine_track(tr.model, rest, K, frames, tr.frames, tr.articulation.moving_joints,
                                also=lambda f, image: f.index % 2 == 0 and chooser.pick(f, image))
    fu, tex, _, _ = fuse(tr.model, rest, K, frames, [f.quats if f.tracked else None for f in tr.frames],
                         [f.translation for f in tr.frames], [f.time_s for f in tr.frames],
                         chooser.chosen)
    held = [f for f in tr.frames[1::2] if f.tracked]
    held = held[:: max(1, len(held) // (4 if quick else 12))]
    ps, ss, ps_alone, pics = [], [], [], []
    for f in held:
        v, _ = tr.model.pose(rest, f.quats, f.translation)
        photo = frames[f.index]
        view = extract_view(fu.atlas, v, K, photo)
        saw = fu.state.seen()[view.texels]
        if saw.sum() < 100:
            continue
        # The held-out frame's light is fitted, the texture never is. Headline: the light's
        # harmonics on the photo divided by the texture (over texels the texture saw), as if
        # the skin were all of its mean colour, then one level per channel (exposure_matched,
        # over the pixels scored): a tint of the whole texture cannot show in it. Also, as
        # measured before: the light fitted on the photo's colours alone at the fit's own
        # level, so the skin's own variation goes into the light, and a frame that shows few
        # of the normals where the fitted shading peaks renders too dark or tinted.
        albedo = fu.atlas.gather(tex)[view.texels].astype(np.float32)
        against_texture, photo_alone = Lighting(), Lighting()
        flat = (view.colour / np.maximum(albedo, 10) * albedo[saw].mean(0))[saw]
        against_texture.add(view.texels[saw], flat, view.normal[saw], view.weight[saw])
        photo_alone.add(view.texels, view.colour, view.normal, view.weight)
        img, mask = Q.render(K, w, h, v, tr.model.faces, tr.model.uvs, tex, against_texture.refit())
        mask = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        if mask.sum() < 500:
            continue
        img = np.rint(Q.exposure_matched(img, photo, mask)).astype(np.uint8)
        alone, _ = Q.render(K, w, h, v, tr.model.faces, tr.model.uvs, tex, photo_alone.refit())
        ps_alone.append(Q.psnr(alone, photo, mask))
        ps.append(Q.psnr(img, photo, mask))
        ss.append(Q.ssim(img, photo, mask))
        if len(pics) < 3:
            diff = np.clip(np.abs(img.astype(int) - photo.astype(int)) * 3, 0, 255).astype(np.uint8)
            diff[~mask] = 0
            comp = photo.copy()
            comp[mask] = img[mask]
            pics.append(np.hstack([photo, comp, diff]))
    for i, p in enumerate(pics):
        cv2.imwrite(str(OUT / f"texture_rerender_{i}.png"), p)
    out = {"rerender_psnr_real_db": float(np.median(ps)) if ps else None,
           "rerender_psnr_real_photo_light_db": float(np.median(ps_alone)) if ps else None,
           "rerender_ssim_real": float(np.median(ss)) if ss else None,
           "rerender_frames": len(ps), "coverage_real": fu.coverage()}
    print(f"real video: re-render PSNR {out['rerender_psnr_real_db']} dB, SSIM "
          f"{out['rerender_ssim_real']} over {len(ps)} held-out frames (the light fitted on "
          f"the photo alone: {out['rerender_psnr_real_photo_light_db']} dB)")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
