"""Where the texture's error lies (issue 3): writes out/bench/texture_budget.json.

  .venv/bin/python bench/texture_budget.py

The synthetic sample of bench/texture.py, fused as that bench fuses it (the headline
PSNR, after one exposure gain per channel, over the texels seen), with one cause of error
taken away at a time:

1. True poses, the input's quality: the sample's video as decoded (what bench/texture.py
   scores); the same camera's frames not encoded (softness and sensor noise kept, another
   draw of the noise: what the video codec costs); the exact shaded frames (what the
   camera's softness and noise cost).
2. Estimated poses (refined, as `vrmi process` stores them), the geometry: each view's
   texels as placed and oriented by the estimated mesh; sampled where the true mesh puts
   them in the image (true placement: what the misregistration costs); delit with the true
   mesh's normals (true normals: what the shading error costs); both. The meshes share
   their topology, so a texel is the same point of the skin on both. The true shape posed
   by the true poses with the estimated shape's joints (true poses, estimated shape) says
   what the shape alone costs; the pose pipeline run again with the shape fixed to the true
   one (its shape fit replaced) says what a better shape fit would buy once the poses are
   estimated.
Also: the median angle between the estimated and the true normals over the texels seen,
and the median image distance of the estimated mesh's vertices from the true ones.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from texture import OUT, estimate, fuse, load_sample, render_along, scores  # noqa: E402
from vrmi.hand import lbs  # noqa: E402
from vrmi.render.raycast import vertex_normals  # noqa: E402
from vrmi.synth.skin import background as sample_background  # noqa: E402
from vrmi.texture.atlas import build_atlas  # noqa: E402
from vrmi.texture.keyframes import sharpness_factor  # noqa: E402
from vrmi.texture.state import TextureState  # noqa: E402
from vrmi.texture.view import _remap, extract_view  # noqa: E402


def psnr_of(state: TextureState, tex, truth) -> float:
    """The headline PSNR of tex over the texels state saw."""
    return scores(tex, truth, state.atlas.scatter(state.seen()))["psnr_db"]


def geometry_oracles(model, est_rest, frames, est_frames, chosen, rest, truth_npz, K,
                     truth) -> dict:
    """Fusion of the key frames with the estimated mesh, and with the true mesh's placement
    and/or normals in its place, texel by texel (same topology); TextureState as the fuser
    fills it (the key frame's weight by its relative sharpness: sharpness_factor).
    model: the hand model of both meshes (the pipeline loads the sample's own)."""
    atlas = build_atlas(model, 1024)
    views, angles, offsets = [], [], []
    for i in sorted(chosen):
        f = est_frames[i]
        est, _ = model.pose(est_rest, f.quats, f.translation)
        true, _ = model.pose(rest, truth_npz["quats"][i], truth_npz["translations"][i])
        view = extract_view(atlas, est, K, frames[i])
        if len(view.texels) < 50:
            continue
        at_true = lbs.project(atlas.points(true)[view.texels], K).astype(np.float32)
        n_true = atlas.points(vertex_normals(true, model.faces))[view.texels]
        n_true = (n_true / np.linalg.norm(n_true, axis=1, keepdims=True)).astype(np.float32)
        colour_true = _remap(frames[i], at_true, cv2.INTER_CUBIC)
        weight = view.weight * sharpness_factor(chosen[i])
        views.append((view, colour_true, n_true, weight))
        angles.append(np.degrees(np.arccos(np.clip(np.sum(n_true * view.normal, 1), -1, 1))))
        offsets.append(np.linalg.norm(at_true - view.pixels, axis=1))
    out = {"normal_error_deg_median": float(np.median(np.concatenate(angles))),
           "texel_offset_px_median": float(np.median(np.concatenate(offsets)))}
    for name, placement, normals in (("psnr_est_pose_db", False, False),
                                     ("psnr_est_true_placement_db", True, False),
                                     ("psnr_est_true_normals_db", False, True),
                                     ("psnr_est_true_geometry_db", True, True)):
        state = TextureState(atlas)
        for view, colour_true, n_true, weight in views:
            state.add(view.texels, colour_true if placement else view.colour,
                      n_true if normals else view.normal, weight)
        out[name] = psnr_of(state, state.texture(), truth)
    return out


def estimated_on_true_shape(sample, intr, K, frames, truth, truth_npz) -> float:
    """Texture PSNR with poses estimated (and refined) as usual, but on the true shape: the
    pose stage's shape fit (pose.sequence.fit_shape) replaced by one that returns it."""
    import vrmi.pose.sequence as sequence
    from vrmi.hand import HandShape

    true_shape = HandShape(truth_npz["betas"], float(truth_npz["scale"]))

    def true_shape_fit(fitter, detections, hand_length_m):
        fitter.set_shape(true_shape)
        return true_shape, [fitter.fit(kp, world) for kp, world in detections]

    fit_shape, sequence.fit_shape = sequence.fit_shape, true_shape_fit
    try:
        tr, refined, _, chosen, _ = estimate(sample, intr)
    finally:
        sequence.fit_shape = fit_shape
    fu, tex, _, _ = fuse(tr.model, tr.model.rest(tr.shape), K, frames,
                         [f.quats if f.tracked else None for f in refined],
                         [f.translation for f in refined], [f.time_s for f in refined], chosen)
    return psnr_of(fu.state, tex, truth)


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    sample, truth_npz, intr, K, truth, frames, model, rest = load_sample()
    start = time.perf_counter()
    res: dict = {}
    poses = (truth_npz["quats"], truth_npz["translations"], truth_npz["times"])
    background = sample_background(intr["width"], intr["height"], 0)  # as synthesize() draws it
    for key, images in (
            ("psnr_gt_pose_db", frames),
            ("psnr_gt_pose_not_encoded_db",
             render_along(model, rest, K, truth_npz, truth, background, np.random.default_rng(1))),
            ("psnr_gt_pose_exact_frames_db",
             render_along(model, rest, K, truth_npz, truth, background, None))):
        fu, tex, _, _ = fuse(model, rest, K, images, *poses)
        res[key] = psnr_of(fu.state, tex, truth)
        print(f"true poses, {key}: {res[key]:.2f} dB", flush=True)

    tr, refined, _, chosen, _ = estimate(sample, intr)
    est_rest = tr.model.rest(tr.shape)
    res.update(geometry_oracles(model, est_rest, frames, refined, chosen, rest, truth_npz, K,
                                truth))
    # The true poses on the estimated shape: each joint rotation as true, the mesh the
    # estimated one (its joints where the estimated shape puts them).
    fu, tex, _, _ = fuse(model, est_rest, K, frames, *poses)
    res["psnr_gt_pose_est_shape_db"] = psnr_of(fu.state, tex, truth)
    res["psnr_est_pose_true_shape_db"] = estimated_on_true_shape(sample, intr, K, frames, truth,
                                                                 truth_npz)
    res["seconds"] = time.perf_counter() - start
    for k, v in res.items():
        print(f"  {k}: {v:.2f}")
    (OUT / "texture_budget.json").write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {OUT / 'texture_budget.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
