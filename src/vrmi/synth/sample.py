"""The embedded sample: a rendered video of the hand model with ground truth.

Nothing is downloaded at run time, so the demo's input is made here: a few
seconds of a personalised hand (non-mean shape, its own skin) that opens and
closes, spreads its fingers and turns from palm to back, rendered by ray
casting with texture and lighting over a background.

Output folder:
  video.mp4        the frames (mp4v)
  intrinsics.json  fx, fy, cx, cy, width, height
  texture.png      the true skin texture (model UV layout)
  truth.npz        times (N,), params (N, 28), quats (N, J, 4), translations (N, 3),
                   keypoints3d (N, 21, 3) camera space metres, keypoints2d (N, 21, 2)
                   pixels, betas (B,), scale ()
  truth.json       side, hand length, frame count, fps
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from vrmi.hand import HandModel, HandShape, lbs, load_hand_model
from vrmi.hand.articulation import NUM_PARAMS, build_articulation
from vrmi.render import RayCaster, shade
from vrmi.synth.skin import background, skin_texture

WIDTH, HEIGHT = 640, 480
FOCAL = 560.0
HAND_LENGTH_M = 0.182


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0, 1)
    return x * x * (3 - 2 * x)


def motion(times: np.ndarray, duration: float, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Pose parameters (N, 28) for the sample's choreography.

    Palm to the camera while the fingers close and open, then a turn that shows
    the back while the fingers spread and relax, with a slow sway throughout.
    """
    n = len(times)
    u = times / duration
    p = np.zeros((n, NUM_PARAMS))
    turn = np.pi * _smoothstep((u - 0.45) / 0.35)  # palm (0) -> back (pi)
    sway = 0.18 * np.sin(2 * np.pi * u * 1.3)
    tilt = 0.15 * np.sin(2 * np.pi * u * 0.9 + 1.0)
    palm_to_camera = Rotation.from_matrix(np.diag([-1.0, -1.0, 1.0]))
    root = (Rotation.from_euler("y", (turn + sway)[:, None]) * Rotation.from_euler("x", tilt[:, None])
            * palm_to_camera)
    p[:, 0:3] = root.as_rotvec()
    p[:, 3] = 0.02 * np.sin(2 * np.pi * u * 0.7)
    p[:, 4] = 0.075 + 0.015 * np.sin(2 * np.pi * u * 1.1)  # wrist below centre: fingers in view
    p[:, 5] = 0.45 + 0.03 * np.sin(2 * np.pi * u * 0.5)
    grip = 0.5 - 0.5 * np.cos(2 * np.pi * np.clip(u / 0.45, 0, 1) * 1.5)  # close, open, close
    grip *= _smoothstep((0.5 - u) / 0.1) * 0.7  # fully open before the turn
    spread = np.sin(2 * np.pi * np.clip((u - 0.5) / 0.5, 0, 1) * 2) * _smoothstep((u - 0.5) / 0.1)
    fingers = p[:, 6:]
    fingers[:, 0] = 0.15 + 0.25 * grip  # thumb CMC flexion
    fingers[:, 3] = 0.1 + 0.5 * grip  # thumb MCP
    fingers[:, 5] = 0.1 + 0.6 * grip  # thumb IP
    for f in range(4):
        o = 6 + 4 * f
        phase = 0.08 * f  # fingers close one after another, as real hands do
        g = np.clip(grip * (1 + phase) - phase / 2, 0, 1)
        fingers[:, o] = 0.05 + 1.2 * g
        fingers[:, o + 1] = (0.25 - 0.17 * f) * spread  # fan out around the middle finger
        fingers[:, o + 2] = 0.1 + 1.4 * g
        fingers[:, o + 3] = 0.05 + 0.9 * g
    return np.clip(p, lower, upper)


def render_frame(caster: RayCaster, model: HandModel, vertices: np.ndarray, texture: np.ndarray,
                 background: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
    """One frame of the sample as its camera takes it: the posed mesh vertices (V, 3) shaded with
    texture (T, T, 3) over background (H, W, 3), softened and with sensor noise (rng; None: the
    exact shaded image) -> (H, W, 3) uint8 BGR, before the video codec."""
    frame = shade(caster.cast(vertices, model.faces), vertices, model.faces, model.uvs, texture,
                  background)
    if rng is None:
        return frame
    frame = cv2.GaussianBlur(frame, (3, 3), 0.6)  # a camera's softness
    return np.clip(frame + rng.normal(0, 2.0, frame.shape), 0, 255).astype(np.uint8)


def synthesize(
    out_dir: str | Path,
    seconds: float = 4.0,
    fps: float = 30.0,
    side: str = "right",
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    model: HandModel | None = None,
) -> Path:
    """Render the sample into out_dir (replaced whole, never left half-written)."""
    out = Path(out_dir)
    model = model or load_hand_model(side)
    rng = np.random.default_rng(seed)
    shape = model.with_length(HandShape(rng.normal(0, 0.8, model.num_betas)), HAND_LENGTH_M)
    rest = model.rest(shape)
    art = build_articulation(model)
    times = np.arange(int(round(seconds * fps))) / fps
    params = motion(times, seconds, art.lower, art.upper)
    quats = art.quats(params)
    K = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1]])
    caster = RayCaster(K, WIDTH, HEIGHT)
    texture = skin_texture(1024, seed)
    bg = background(WIDTH, HEIGHT, seed)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        writer = cv2.VideoWriter(str(tmp / "video.mp4"), cv2.VideoWriter.fourcc(*"mp4v"), fps,
                                 (WIDTH, HEIGHT))
        kp3d = np.empty((len(times), 21, 3))
        for i in range(len(times)):
            verts, kp = model.pose(rest, quats[i], params[i, 3:6])
            kp3d[i] = kp
            writer.write(render_frame(caster, model, verts, texture, bg, rng))
            if progress:
                progress(i + 1, len(times))
        writer.release()
        cv2.imwrite(str(tmp / "texture.png"), texture)
        (tmp / "intrinsics.json").write_text(json.dumps(
            {"fx": FOCAL, "fy": FOCAL, "cx": WIDTH / 2, "cy": HEIGHT / 2,
             "width": WIDTH, "height": HEIGHT}, indent=2))
        np.savez(tmp / "truth.npz", times=times, params=params, quats=quats,
                 translations=params[:, 3:6], keypoints3d=kp3d,
                 keypoints2d=lbs.project(kp3d, K), betas=shape.betas, scale=shape.scale)
        (tmp / "truth.json").write_text(json.dumps(
            {"side": side, "hand_length_mm": HAND_LENGTH_M * 1000, "frames": len(times),
             "fps": fps, "hand_model": model.name}, indent=2))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
