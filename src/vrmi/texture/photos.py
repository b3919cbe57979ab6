"""The complete texture from two photos: the palm and the back of one hand.

Each photo is fitted on its own (MediaPipe in still-image mode, then the
reprojection fit), the hand's shape over both; each photo is projected onto
the UV map through its fitted mesh (view.py) and the two are fused
(state.py); what neither photo sees (the sides of the fingers between
them, mostly) is filled in and marked in the confidence map.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vrmi.capture import read_image
from vrmi.errors import VrmiError
from vrmi.hand import HandModel, HandShape, RestHand
from vrmi.texture.atlas import Atlas
from vrmi.texture.keyframes import sharpness
from vrmi.texture.view import ViewSample

if TYPE_CHECKING:
    from vrmi.pose.detector import Detection
    from vrmi.pose.fit import PoseFitter

MIN_SIDE_PX = 128  # shorter photo side: below this a hand has too few pixels to texture
MIN_SHARPNESS = 2.3  # Laplacian variance inside the hand at 256 px: below, extreme blur
# (calibrated: real test photos score 2.6-200, the sample blurred by sigma 4 px 2.2)
MIN_HAND_PX = 80  # the hand's box, longer side, pixels


@dataclass
class PhotoTexture:
    """What texture_from_photos returns."""

    texture: np.ndarray  # (T, T, 3) uint8 BGR albedo, model UV layout
    confidence: np.ndarray  # (T, T) uint8, 0 = filled in
    coverage: dict  # {'palm', 'back', 'total'} share of surface seen
    model: HandModel
    shape: HandShape
    params: list[np.ndarray]  # (28,) fitted pose of each photo, palm first
    intrinsics: list  # Intrinsics of each photo
    keyframes: list  # the two partial textures, (T, T, 4) BGRA
    seconds: float
    seconds_fit: float
    timings: dict = field(default_factory=dict)


def load_photo(path: str | Path) -> np.ndarray:
    """A photo as (H, W, 3) uint8 BGR; VrmiError for a file that is not one, too large or
    cut off (a photo is checked whole: a cut-off one would texture the hand grey)."""
    return read_image(path, whole=True)


def palm_facing(model: HandModel, quats: np.ndarray) -> float:
    """How much the palm faces the camera, -1 (back to it) to 1, from the root rotation."""
    from vrmi.hand import lbs

    r = lbs.quat_to_rotmat(quats[0])
    palm_normal = r @ np.array([0.0, 0.0, -1.0])  # model +z leaves the back of the hand
    return float(-palm_normal[2])  # the camera looks along +z


def texture_from_photos(palm: np.ndarray, back: np.ndarray, names: tuple[str, str] = ("palm", "back"),
                        intrinsics: tuple | None = None, hand_length_mm: float | None = None,
                        size: int = 1024, mano_path: str | None = None,
                        refine: bool = True) -> PhotoTexture:
    """palm, back: (H, W, 3) uint8 BGR photos of one hand -> PhotoTexture.

    names label the photos in error messages (their paths, from the CLI).
    intrinsics: (Intrinsics, Intrinsics) or None for the default field of view.
    Raises VrmiError naming the photo: too small, no hand, extreme blur,
    photos of two different hands, or both photos of the same side.
    """
    from vrmi.capture import default_intrinsics
    from vrmi.hand import load_hand_model
    from vrmi.texture.atlas import build_atlas

    # 1. Both photos usable, a hand found in each, of one side.
    start = time.perf_counter()
    images = [palm, back]
    _check_images(images, names)
    dets = _detect(images, names)
    # 2. One shape over both photos, a pose for each.
    model = load_hand_model(dets[0].side, mano_path)
    intr = list(intrinsics) if intrinsics else [default_intrinsics(i.shape[1], i.shape[0])
                                                for i in images]
    Ks = [i.K for i in intr]
    fitter, shape, params = _fit(model, dets, Ks, hand_length_mm)
    rest = model.rest(shape)
    seconds_fit = time.perf_counter() - start
    timings = {"fit": seconds_fit}
    # 3. Which photo shows the palm; each projected onto the map (refined first), then fused.
    order = _palm_first(model, [fitter.art.quats(p) for p in params], names)
    atlas = build_atlas(model, size)
    poses = [(fitter.art.quats(p), p[3:6]) for p in params]
    views = _project(model, rest, atlas, poses, Ks, images, order, fitter.art.moving_joints,
                     refine, timings)
    t0 = time.perf_counter()
    texture, confidence, coverage, partials = _fuse(atlas, views, order, names)
    timings["fuse"] = time.perf_counter() - t0
    return PhotoTexture(texture, confidence, coverage, model, shape, params, intr, partials,
                        time.perf_counter() - start, seconds_fit, timings)


def _check_images(images: list[np.ndarray], names: tuple[str, str]) -> None:
    """Each image an 8-bit colour image, its shorter side at least MIN_SIDE_PX."""
    for img, name in zip(images, names):
        if img is None or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise VrmiError(f"{name}: not an 8-bit colour image")
        if min(img.shape[:2]) < MIN_SIDE_PX:
            raise VrmiError(f"{name}: image too small ({img.shape[1]}x{img.shape[0]}; the "
                            f"shorter side needs at least {MIN_SIDE_PX} px)")


def _detect(images: list[np.ndarray], names: tuple[str, str]) -> list[Detection]:
    """MediaPipe in still-image mode on each photo: a hand large and sharp enough in each, the
    same side in both."""
    from vrmi.pose.detector import HandDetector

    with HandDetector(video=False) as det:
        found = [det.detect(img) for img in images]
    dets = []
    for d, name in zip(found, names):
        if d is None:
            raise VrmiError(f"{name}: no hand found in the photo")
        dets.append(d)
    for d, img, name in zip(dets, images, names):
        extent = float((d.keypoints2d.max(0) - d.keypoints2d.min(0)).max())
        if extent < MIN_HAND_PX:
            raise VrmiError(f"{name}: the hand is too small in the photo ({extent:.0f} px; "
                            f"at least {MIN_HAND_PX} px)")
        s = sharpness(img, _keypoint_box(d.keypoints2d, img), length=256)
        if s < MIN_SHARPNESS:
            raise VrmiError(f"{name}: too blurred to texture (sharpness {s:.1f}, need "
                            f"{MIN_SHARPNESS}); hold the camera still and focus on the hand")
    if dets[0].side != dets[1].side:
        raise VrmiError(f"{names[1]}: shows a {dets[1].side} hand, {names[0]} a {dets[0].side} "
                        f"hand; photograph the palm and the back of the same hand")
    return dets


def _keypoint_box(kp2d: np.ndarray, image: np.ndarray) -> tuple[int, int, int, int]:
    """The keypoints' pixel box (x0, y0, x1, y1), inside the image."""
    h, w = image.shape[:2]
    x0, y0 = np.floor(kp2d.min(0)).astype(int)
    x1, y1 = np.ceil(kp2d.max(0)).astype(int)
    return max(int(x0), 0), max(int(y0), 0), min(int(x1), w), min(int(y1), h)


def _fit(model: HandModel, dets: list[Detection], Ks: list[np.ndarray],
         hand_length_mm: float | None) -> tuple[PoseFitter, HandShape, list[np.ndarray]]:
    """One fitter in the palm photo's camera, one shape over both photos: (fitter, shape, each
    photo's params (28,))."""
    from vrmi.pose.fit import fit_shape, make_fitter

    # The back photo's keypoints are moved into the palm photo's camera (a pure change of
    # intrinsics is exact for a pinhole), so the shape is fitted over both.
    kp = [dets[0].keypoints2d, _reproject(dets[1].keypoints2d, Ks[1], Ks[0])]
    length, _ = model.scale_for(hand_length_mm)
    fitter = make_fitter(model, Ks[0], length)
    shape, params = fit_shape(fitter, [(k, d.world) for k, d in zip(kp, dets)], length)
    params = [fitter.fit(k, d.world, init=p, iterations=10) for k, d, p in zip(kp, dets, params)]
    return fitter, shape, params


def _palm_first(model: HandModel, quats: list[np.ndarray], names: tuple[str, str]) -> list[int]:
    """[0, 1], or [1, 0] for photos given the other way round; raises VrmiError unless one shows
    the palm and the other the back."""
    facing = [palm_facing(model, q) for q in quats]
    if facing[0] < 0 and facing[1] > 0:  # given the other way round: use them as they are
        facing = facing[::-1]
        order = [1, 0]
    else:
        order = [0, 1]
    if facing[0] * facing[1] > 0 or min(abs(f) for f in facing) < 0.15:
        what = "palm" if facing[1] > 0 else "back"
        raise VrmiError(f"{names[1]}: shows the {what} of the hand, like {names[0]}; "
                        f"photograph the palm and the back")
    return order


def _project(model: HandModel, rest: RestHand, atlas: Atlas,
             poses: list[tuple[np.ndarray, np.ndarray]], Ks: list[np.ndarray],
             images: list[np.ndarray], order: list[int], joints: np.ndarray, refine: bool,
             timings: dict) -> dict[int, ViewSample]:
    """Each photo's view of the map, its pose (quats, translation) refined on the silhouette
    first when refine is set; timings gets each one's seconds as view_<i>."""
    from vrmi.pose.refine import refine_pose
    from vrmi.texture.view import extract_view

    def one(i: int) -> ViewSample:
        t0 = time.perf_counter()
        quats, translation = poses[i]
        # The back photo's fit lives in the palm photo's camera; its camera-space mesh is the same.
        mask = None
        if refine:
            # Lighter than for a recording's frames, so the two photos are done in under a second.
            r = refine_pose(model, rest, quats, translation, Ks[i], images[i], joints,
                            rounds=2, iterations=3, crop_px=240)
            verts, mask = r.vertices, r.mask
        else:
            verts, _ = model.pose(rest, quats, translation)
        view = extract_view(atlas, verts, Ks[i], images[i], mask=mask)
        timings[f"view_{i}"] = time.perf_counter() - t0
        return view

    # The photos are independent until they are merged, and GrabCut, the ray casts and the
    # big array operations release the GIL: one thread per photo.
    with ThreadPoolExecutor(2) as pool:
        return dict(zip(order, pool.map(one, order)))


def _fuse(atlas: Atlas, views: dict[int, ViewSample], order: list[int], names: tuple[str, str],
          ) -> tuple[np.ndarray, np.ndarray, dict[str, float], list[np.ndarray]]:
    """Both views merged, palm first: (texture, confidence, coverage, each photo's partial
    (T, T, 4) in the photos' order)."""
    from vrmi.texture.keyframes import delit
    from vrmi.texture.state import TextureState

    state = TextureState(atlas, slots=2)  # two views at most: no room for 16
    for i in order:
        view = views[i]
        if len(view.texels) < 100:
            raise VrmiError(f"{names[i]}: the fitted hand falls outside the photo")
        state.add(view.texels, view.colour, view.normal, view.weight)
    texture, confidence, coverage = state.texture(), state.confidence(), state.coverage()
    light = state.lighting.refit()
    partials = [delit(light, i, views[i].texels, views[i].colour, views[i].normal,
                      views[i].weight, 1.0).image(atlas) for i in sorted(views)]
    return texture, confidence, coverage, partials


def _reproject(kp2d: np.ndarray, K_from: np.ndarray, K_to: np.ndarray) -> np.ndarray:
    """Pixels in one pinhole camera -> the same rays' pixels in another (same centre and axes)."""
    h = np.column_stack([kp2d, np.ones(len(kp2d))]) @ np.linalg.inv(K_from).T @ K_to.T
    return h[:, :2] / h[:, 2:]
