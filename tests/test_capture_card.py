"""The card calibration (vrmi.capture.card) on a real hand photo (FreiHAND's open palm on a
flowered cloth, shared test data) with a bank card COMPOSITED into it here: drawn at a known
scale (the scale at which that hand is 185 mm long), rotated, with rounded corners and a chip,
on the busy background beside the hand. The hand's keypoints are MediaPipe's on the photo
(as the patient's page detects them). Without the card, the same photo gives no card."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import shared_testdata
from vrmi.capture.card import CARD_ASPECT, CARD_MM, card_of_quad, find_card, hand_length_mm

TRUE_MM = 185.0
SHOTS = Path(os.environ["VRMI_SHOTS"]) if os.environ.get("VRMI_SHOTS") else None


def rounded_rect(w: float, h: float, r: float, centre, angle_deg: float) -> np.ndarray:
    """(N, 2) pixels: a w x h rectangle with corners of radius r, turned by angle_deg."""
    pts = []
    for cx, cy, a0 in ((w / 2 - r, h / 2 - r, 0), (-w / 2 + r, h / 2 - r, 90),
                       (-w / 2 + r, -h / 2 + r, 180), (w / 2 - r, -h / 2 + r, 270)):
        for t in np.radians(np.linspace(a0, a0 + 90, 10)):
            pts.append((cx + r * np.cos(t), cy + r * np.sin(t)))
    th = np.radians(angle_deg)
    turn = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return np.array(pts) @ turn.T + np.asarray(centre, np.float64)


def draw(image: np.ndarray, poly: np.ndarray, colour) -> None:
    cv2.fillPoly(image, [np.round(poly * 16).astype(np.int32)], colour, cv2.LINE_AA, shift=4)


@pytest.fixture(scope="module")
def photo() -> tuple[np.ndarray, np.ndarray]:
    return real_photo()


def real_photo() -> tuple[np.ndarray, np.ndarray]:
    """The real photo at 4x (a phone's resolution), widened by the cloth's own edge (tiled)
    to make room beside the hand -> (image, the hand's keypoints (21, 2) px)."""
    from vrmi.pose.detector import HandDetector

    image = cv2.imread(str(shared_testdata("hands", "freihand_eval_handmesh", "64_img.jpg")))
    image = cv2.resize(image, None, fx=4, fy=4, interpolation=cv2.INTER_CUBIC)
    cloth = image[:, -110:]
    image = np.hstack([image, cloth[:, ::-1], cloth, cloth[:, ::-1], cloth])
    hand = HandDetector(video=False).detect(image)
    assert hand is not None
    return image, hand.keypoints2d


def with_card(image: np.ndarray, px_per_mm: float, centre, angle_deg: float) -> np.ndarray:
    """image with a blue card of the ID-1 size drawn at px_per_mm, centred at centre, turned."""
    out = image.copy()
    w, h = CARD_MM[0] * px_per_mm, CARD_MM[1] * px_per_mm
    draw(out, rounded_rect(w, h, 3.18 * px_per_mm, centre, angle_deg), (150, 80, 20))
    chip_centre = np.asarray(centre) + np.array([-0.3 * w, 0.0]) @ np.array(
        [[np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))],
         [-np.sin(np.radians(angle_deg)), np.cos(np.radians(angle_deg))]])
    draw(out, rounded_rect(11 * px_per_mm, 8.5 * px_per_mm, px_per_mm, chip_centre, angle_deg),
         (80, 180, 210))
    return out


@pytest.mark.parametrize("angle_deg", [8.0, -25.0])
def test_the_card_beside_the_hand_gives_its_length(photo, angle_deg):
    image, keypoints = photo
    scale = np.linalg.norm(keypoints[12] - keypoints[0]) / TRUE_MM  # px per mm
    assert keypoints[:, 0].max() < 800  # the card goes right of the hand, on the cloth
    composite = with_card(image, scale, (1100, 300), angle_deg)
    if SHOTS:
        cv2.imwrite(str(SHOTS / f"card_{angle_deg:+.0f}.png"), composite)
    card = find_card(composite)
    assert card is not None
    assert card.px_per_mm == pytest.approx(scale, rel=0.01)
    assert card.aspect == pytest.approx(CARD_ASPECT, rel=0.02)
    assert np.linalg.norm(card.corners.mean(0) - (1100, 300)) < 3  # that card, not a flower
    assert hand_length_mm(keypoints, card) == pytest.approx(TRUE_MM, rel=0.015)


def test_the_photo_without_a_card_gives_none(photo):
    image, _ = photo
    assert find_card(image) is None


def test_only_a_card_shaped_outline_is_a_card():
    card = card_of_quad(np.array([[0, 0], [171.2, 0], [171.2, 107.96], [0, 107.96]]))
    assert card is not None and card.px_per_mm == pytest.approx(2.0)
    upright = card_of_quad(np.array([[0, 0], [54, 0], [54, 85.6], [0, 85.6]]))
    assert upright is not None and upright.aspect == pytest.approx(CARD_ASPECT, rel=0.01)
    assert card_of_quad(np.array([[0, 0], [100, 0], [100, 100], [0, 100]])) is None  # square
    assert card_of_quad(np.array([[0, 0], [160, 0], [200, 100], [40, 100]])) is None  # slanted


def test_no_card_in_the_shared_hand_photos():
    """46 real photos of hands (rooms, doors, fridges, cloths), none with a card: none seen."""
    folder = shared_testdata("hands")
    photos = sorted(folder.rglob("*.jpg"))
    assert len(photos) >= 40
    seen = [p.name for p in photos if find_card(cv2.imread(str(p))) is not None]
    assert seen == []


def test_the_device_route_measures_the_card_and_keeps_no_photo(photo, tmp_path, database_url):
    """POST /api/device/card over real HTTPS: the composite gives the hand's length; the photo
    without the card says so plainly; a file that is no JPEG, a bad hand, no credential:
    refused. The audit records each measurement, the photo is not kept."""
    import aiohttp
    import sqlalchemy as sa

    from test_clinic_server import run
    from test_clinic_tus import visit_and_device
    from vrmi.clinic import schema

    image, keypoints = photo
    scale = np.linalg.norm(keypoints[12] - keypoints[0]) / TRUE_MM
    composite = cv2.imencode(".jpg", with_card(image, scale, (1100, 300), 8.0))[1].tobytes()
    bare = cv2.imencode(".jpg", image)[1].tobytes()
    hand = (keypoints / (image.shape[1], image.shape[0])).tolist()

    async def body(server, b):
        visit_id, dev = await visit_and_device(server, b, b.http)

        async def send(jpeg: bytes, landmarks, credential: str | None = dev.credential):
            form = aiohttp.FormData()
            form.add_field("hand", json.dumps(landmarks))
            form.add_field("photo", jpeg, filename="card.jpg", content_type="image/jpeg")
            headers = {"Authorization": f"Bearer {credential}"} if credential else {}
            async with b.http.post(server.base_url + "/api/device/card", data=form, ssl=dev.pin,
                                   headers=headers) as r:
                return r.status, await r.json()

        status, got = await send(composite, hand)
        assert status == 200 and got["found"] is True, got
        assert got["hand_length_mm"] == pytest.approx(TRUE_MM, rel=0.015)
        assert await send(bare, hand) == (200, {"found": False, "reason": "no_card"})
        status, got = await send(b"%PDF-1.7" + bytes(100), hand)
        assert status == 415 and "not a JPEG" in got["error"]
        status, got = await send(composite, hand[:20])
        assert status == 400 and "21 landmarks" in got["error"]
        assert (await send(composite, hand, None))[0] == 401
        with server.clinic.db.session() as s:
            events = s.scalars(sa.select(schema.AuditEvent.outcome).where(
                schema.AuditEvent.visit_id == visit_id,
                schema.AuditEvent.action == "card_measured")).all()
            kinds = s.scalars(sa.select(schema.Recording.kind).where(
                schema.Recording.visit_id == visit_id)).all()
        assert sorted(events) == ["failed", "ok"] and kinds == []

    run(tmp_path, database_url, body)
