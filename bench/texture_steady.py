"""How steady the texture's PSNR is under changes that have nothing to do with quality.

  .venv/bin/python bench/texture_steady.py [--perturbations N] [--seeds N] [--samples N]
                                           [--label NAME]

The depth map every view's occlusion test reads (render.depth.depth_map, as view.py calls
it) is multiplied by 1 + eps for a few eps of 1e-7 to 3e-7, which flips the visibility of a
texel or two per view and nothing else, and the demo sample's texture is fused again on the
estimated, refined poses (as bench/texture.py's psnr_est_pose_db: poses estimated once and
kept in out/bench/texture_steady_poses.pkl, so every run fuses the same poses) and on the
true poses. Writes out/bench/texture_steady[_LABEL].json: each run's PSNR (exposure-matched,
over the texels seen), their spread (max - min) and the fusion's CPU seconds (median). With
--seeds N also the unperturbed PSNR under N other seeds of the light's sample (Lighting's
seed): what a fit of the light on another sample gives, to compare averages rather than draws.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import pickle
import statistics
import time
from pathlib import Path

import numpy as np

_SPEC = importlib.util.spec_from_file_location("texture_bench", Path(__file__).with_name("texture.py"))
assert _SPEC is not None and _SPEC.loader is not None
T = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(T)

import vrmi.texture.state as state_module  # noqa: E402
import vrmi.texture.view as view_module  # noqa: E402

EPSILONS = (0.0, 1e-7, -1e-7, 2e-7, -2e-7, 3e-7, -3e-7)
POSES = T.OUT / "texture_steady_poses.pkl"


def estimated_poses(sample: Path, intr: dict) -> dict:
    """The refined track's poses and key frames (bench/texture.py's estimate), cached."""
    if POSES.exists():
        return pickle.loads(POSES.read_bytes())
    tr, refined, _, chosen, _ = T.estimate(sample, intr)
    out = {"quats": [f.quats if f.tracked else None for f in refined],
           "translations": [f.translation if f.tracked else None for f in refined],
           "times": [f.time_s for f in tr.frames], "chosen": chosen,
           "model": tr.model, "rest": tr.model.rest(tr.shape)}
    POSES.write_bytes(pickle.dumps(out))
    return out


def perturbed_depth(eps: float):
    """depth_map with its depths multiplied by 1 + eps."""
    original = view_module.depth_map

    def depth_map(*args, **kwargs):
        depth, box = original(*args, **kwargs)
        return depth * np.float32(1 + eps) if eps else depth, box
    return depth_map


def fused_psnr(truth: np.ndarray, model, rest, K, frames, quats, translations, times,
               chosen) -> tuple[float, float]:
    """(exposure-matched PSNR over the texels seen, CPU seconds of the fusion)."""
    cpu = time.process_time()
    fu, tex, _, _ = T.fuse(model, rest, K, frames, quats, translations, times, chosen)
    cpu = time.process_time() - cpu
    seen = fu.atlas.scatter(fu.state.seen())
    return float(T.scores(tex, truth, seen)["psnr_db"]), cpu


def seeded(seeds: int, truth, truth_npz, K, frames, model, rest, est) -> dict:
    """The unperturbed PSNRs with the light's sample drawn under seeds 1..seeds."""
    lighting = state_module.Lighting
    est_db, true_db = [], []
    try:
        for seed in range(1, seeds + 1):
            state_module.Lighting = functools.partial(lighting, seed=seed)  # type: ignore[misc]
            est_db.append(fused_psnr(truth, est["model"], est["rest"], K, frames, est["quats"],
                                     est["translations"], est["times"], est["chosen"])[0])
            true_db.append(fused_psnr(truth, model, rest, K, frames, truth_npz["quats"],
                                      truth_npz["translations"], truth_npz["times"], None)[0])
            print(f"seed {seed}: estimated poses {est_db[-1]:.3f} dB, true poses "
                  f"{true_db[-1]:.3f} dB", flush=True)
    finally:
        state_module.Lighting = lighting  # type: ignore[misc]
    return {"seeds_est_db": est_db, "seeds_true_db": true_db,
            "seeds_est_mean_db": statistics.mean(est_db), "seeds_true_mean_db": statistics.mean(true_db)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--perturbations", type=int, default=6, help="how many eps besides 0 (at most 6)")
    ap.add_argument("--label", default="", help="a name for this run in the output file")
    ap.add_argument("--seeds", type=int, default=0, help="also this many other light samples")
    ap.add_argument("--samples", type=int, default=0, help="texels the light is fitted on, if not "
                    "shading.SAMPLES")
    args = ap.parse_args()
    if args.samples:
        state_module.Lighting = functools.partial(  # type: ignore[misc]
            state_module.Lighting, samples=args.samples)
    sample, truth_npz, intr, K, truth, frames, model, rest = T.load_sample()
    est = estimated_poses(sample, intr)
    original = view_module.depth_map
    runs: dict[str, list] = {"est": [], "true": [], "cpu_est": [], "cpu_true": []}
    try:
        for eps in EPSILONS[:1 + args.perturbations]:
            view_module.depth_map = perturbed_depth(eps)
            p, c = fused_psnr(truth, est["model"], est["rest"], K, frames, est["quats"],
                              est["translations"], est["times"], est["chosen"])
            runs["est"].append(p)
            runs["cpu_est"].append(c)
            p, c = fused_psnr(truth, model, rest, K, frames, truth_npz["quats"],
                              truth_npz["translations"], truth_npz["times"], None)
            runs["true"].append(p)
            runs["cpu_true"].append(c)
            print(f"eps {eps:+.0e}: estimated poses {runs['est'][-1]:.3f} dB, true poses "
                  f"{runs['true'][-1]:.3f} dB (CPU {runs['cpu_est'][-1]:.1f} + "
                  f"{runs['cpu_true'][-1]:.1f} s)", flush=True)
    finally:
        view_module.depth_map = original
    res = {"epsilons": list(EPSILONS[:len(runs["est"])]), **runs,
           "psnr_est_pose_db": runs["est"][0], "psnr_gt_pose_db": runs["true"][0],
           "spread_est_db": max(runs["est"]) - min(runs["est"]),
           "spread_true_db": max(runs["true"]) - min(runs["true"]),
           "cpu_s_est_median": statistics.median(runs["cpu_est"]),
           "cpu_s_true_median": statistics.median(runs["cpu_true"])}
    if args.seeds:
        res.update(seeded(args.seeds, truth, truth_npz, K, frames, model, rest, est))
    print(f"spread: estimated poses {res['spread_est_db']:.3f} dB, true poses "
          f"{res['spread_true_db']:.3f} dB")
    path = T.OUT / f"texture_steady{'_' + args.label if args.label else ''}.json"
    path.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
