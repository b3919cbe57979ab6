"""A bank card beside the hand as a photo's scale: find the card's outline, then measure the
hand's wrist-to-middle-tip length in millimetres from it (#15, the patient's calibration).

A card of the ID-1 size (ISO/IEC 7810: 85.60 x 53.98 mm, every bank, ID and loyalty card)
held flat beside the hand, in the hand's plane, photographed from in front: its outline is a
convex quadrilateral of that aspect ratio whose sides, in pixels, give the photo's pixels per
millimetre there. Pure functions of plain arrays; pixels from the image's top-left corner.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

CARD_MM = (85.60, 53.98)  # ISO/IEC 7810 ID-1: long side, short side
CARD_ASPECT = CARD_MM[0] / CARD_MM[1]  # 1.586
ASPECT_TOLERANCE = 0.04  # a card seen a little obliquely (a flower or a tile may be 5 % off)
MAX_CORNER_DEG = 14.0  # how far from square a corner may look (the camera a little tilted)
MIN_AREA = 0.01  # of the image: smaller, a card beside a hand in view is too far to measure
MAX_AREA = 0.5  # of the image: larger is a table, a sheet or a screen, not a card beside a hand
MIN_FILL = 0.93  # the outline's area over its quadrilateral's: a card's corners are only rounded
# Edge maps tried in turn (Canny's thresholds): a card on a plain table shows at the first, one
# on a busy background or of low contrast at a later one.
CANNY = ((60, 180), (30, 90), (15, 45))


@dataclass(frozen=True)
class Card:
    corners: np.ndarray  # (4, 2) pixels, in order around the outline, a long side first
    px_per_mm: float  # the photo's scale at the card: its sides in pixels over their mm
    aspect: float  # its long sides over its short sides, as seen (CARD_ASPECT when square on)


def _corner_angles(quad: np.ndarray) -> np.ndarray:
    """(4,) the quadrilateral's inner angles in degrees."""
    prev, nxt = np.roll(quad, 1, axis=0) - quad, np.roll(quad, -1, axis=0) - quad
    cos = (prev * nxt).sum(1) / (np.linalg.norm(prev, axis=1) * np.linalg.norm(nxt, axis=1) + 1e-9)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def card_of_quad(quad: np.ndarray) -> Card | None:
    """quad: (4, 2) pixels in order around it -> the Card it would be, or None when it is not
    shaped like one (aspect ratio, square corners)."""
    quad = np.asarray(quad, np.float64).reshape(4, 2)
    sides = np.linalg.norm(np.roll(quad, -1, axis=0) - quad, axis=1)  # side i: corner i to i+1
    a, b = (sides[0] + sides[2]) / 2, (sides[1] + sides[3]) / 2
    if min(a, b) <= 0 or np.abs(_corner_angles(quad) - 90).max() > MAX_CORNER_DEG:
        return None
    if b > a:  # a long side first
        quad, (a, b) = np.roll(quad, -1, axis=0), (b, a)
    aspect = a / b
    if abs(aspect - CARD_ASPECT) > ASPECT_TOLERANCE * CARD_ASPECT:
        return None
    return Card(corners=quad, px_per_mm=float((a / CARD_MM[0] + b / CARD_MM[1]) / 2),
                aspect=float(aspect))


def _sharp_corners(contour: np.ndarray, quad: np.ndarray) -> np.ndarray | None:
    """The corners of the square-cornered rectangle a card's outline traces: a line fitted to
    the middle of each of quad's sides (a card's corners are rounded, 3.18 mm, so quad's
    corners lie inside the card's measured size), and adjacent lines crossed."""
    pts, lines = contour.reshape(-1, 2).astype(np.float64), []
    for i in range(4):
        p, q = quad[i].astype(np.float64), quad[(i + 1) % 4].astype(np.float64)
        length = np.linalg.norm(q - p)
        d = (q - p) / length
        along, off = (pts - p) @ d, np.abs((pts - p) @ np.array([-d[1], d[0]]))
        near = pts[(along > 0.15 * length) & (along < 0.85 * length) & (off < 0.05 * length)]
        if len(near) < 2:
            return None
        vx, vy, x0, y0 = cv2.fitLine(near.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()
        lines.append((np.array([x0, y0]), np.array([vx, vy])))
    corners = []
    for (p1, d1), (p2, d2) in zip(lines[-1:] + lines[:-1], lines, strict=True):
        m = np.array([d1, -d2]).T
        if abs(np.linalg.det(m)) < 1e-6:
            return None
        t = np.linalg.solve(m, p2 - p1)
        corners.append(p1 + t[0] * d1)
    return np.array(corners)


def _candidates(blurred: np.ndarray, low: int, high: int) -> list[Card]:
    """The card-shaped outlines in the edges of blurred's colour channels: a blue card on
    purple flowers has an edge in blue and red that its grey level lacks."""
    edges = np.max([cv2.Canny(blurred[..., i], low, high) for i in range(3)], axis=0)
    edges = cv2.dilate(edges, np.ones((3, 3), np.uint8))
    contours, _ = cv2.findContours(edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    area, found = blurred.shape[0] * blurred.shape[1], []
    for c in contours:
        c_area = cv2.contourArea(c)
        if not MIN_AREA * area <= c_area <= MAX_AREA * area:
            continue
        quad = cv2.approxPolyDP(c, 0.02 * cv2.arcLength(c, True), True).reshape(-1, 2)
        if len(quad) != 4 or not cv2.isContourConvex(quad):
            continue
        if c_area < MIN_FILL * cv2.contourArea(quad):
            continue
        sharp = _sharp_corners(c, quad)
        card = None if sharp is None else card_of_quad(sharp)
        if card is not None:
            found.append(card)
    return found


def find_card(bgr: np.ndarray) -> Card | None:
    """bgr: (H, W, 3) uint8 -> the card in the photo, or None when none is seen. Of several
    outlines (the dilated edge's inside and outside), the one whose aspect is the card's."""
    blurred = cv2.GaussianBlur(bgr, (5, 5), 0)
    for low, high in CANNY:
        found = _candidates(blurred, low, high)
        if found:
            best = min(found, key=lambda c: abs(c.aspect - CARD_ASPECT))
            # The edge's inside and outside outlines of the same card: their mean scale.
            centre, size = best.corners.mean(0), np.linalg.norm(best.corners[0] - best.corners[2])
            same = [c.px_per_mm for c in found
                    if np.linalg.norm(c.corners.mean(0) - centre) < 0.05 * size]
            return Card(best.corners, float(np.mean(same)), best.aspect)
    return None


def hand_length_mm(keypoints2d: np.ndarray, card: Card) -> float:
    """keypoints2d: (21, 2) pixels, MediaPipe's order (0 the wrist, 12 the middle fingertip),
    of the open hand flat beside the card -> wrist to middle fingertip in millimetres."""
    kp = np.asarray(keypoints2d, np.float64).reshape(21, 2)
    return float(np.linalg.norm(kp[12] - kp[0]) / card.px_per_mm)
