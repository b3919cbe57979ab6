"""The pose pipeline's hand mask removes a background that depth alone keeps."""

import json

import cv2
import numpy as np

from vrmi.reconstruct.handmask import HandMasker
from vrmi.reconstruct.pointcloud import CloudParams, foreground_mask
from vrmi.reconstruct.rgbd import RGBDFrame
from vrmi.records import Intrinsics
from vrmi.render import RayCaster


def test_hand_mask_excludes_a_wall_right_behind_the_hand(sample, right_hand):
    truth = np.load(sample / "truth.npz")
    k = json.loads((sample / "intrinsics.json").read_text())
    intr = Intrinsics(k["fx"], k["fy"], k["cx"], k["cy"], k["width"], k["height"])
    i = 0  # palm to the camera, fingers open
    image = next(f for n, f in enumerate(_frames(sample / "video.mp4")) if n == i)
    from vrmi.hand import HandShape

    rest = right_hand.rest(HandShape(truth["betas"], float(truth["scale"])))
    verts, _ = right_hand.pose(rest, truth["quats"][i], truth["translations"][i])
    hand = RayCaster(intr.K, intr.width, intr.height).cast(verts, right_hand.faces)
    wall = float(np.median(hand.depth[hand.mask])) + 0.06  # within the depth band
    depth = np.where(hand.mask, hand.depth, wall).astype(np.float32)
    frame = RGBDFrame(0, 0.0, depth, intr, color=cv2.cvtColor(image, cv2.COLOR_BGR2RGB))

    by_depth = foreground_mask(frame, CloudParams())
    mask = HandMasker()(frame)
    assert mask is not None
    with_mask = foreground_mask(RGBDFrame(0, 0.0, depth, intr, frame.color, mask=mask), CloudParams())
    # Depth alone takes the wall with the hand; the mask keeps the hand and little else.
    assert (by_depth & ~hand.mask).sum() > 5 * hand.mask.sum()
    assert (with_mask & hand.mask).sum() > 0.95 * hand.mask.sum()
    assert (with_mask & ~hand.mask).sum() < 0.5 * hand.mask.sum()


def _frames(path):
    from vrmi.capture import open_source

    for f in open_source(path):
        yield f.image
