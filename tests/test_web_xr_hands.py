"""The doctor's VR view under IWER's emulated Quest 3 with tracked hands, no controllers:
a pinch grabs the hand model at the pinch point, it follows the hand and stays where it was
let go; a pinch with both hands scales it with the distance between them."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from test_web_doctor import create_room, pytestmark, server  # noqa: F401  (the module's server fixture)

XR_HANDS_JS = Path(__file__).resolve().parent / "js" / "xr_hands.mjs"


def test_tracked_hands_pinch_to_grab_move_turn_and_scale_the_hand_in_vr(server):  # noqa: F811
    room = create_room(server)
    r = subprocess.run(["node", str(XR_HANDS_JS), room["doctor_link"] + "&xr=emulate"],
                       capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["pageErrors"] == []
    steps = out["steps"]
    pos = {name: np.asarray(step["position"]) for name, step in steps.items()}
    scale = {name: step["scale"] for name, step in steps.items()}

    def pinch(name: str, when: str, side: str) -> np.ndarray:
        return np.asarray(steps[name][when][side])

    # One hand. A pinch and let go leaves the model where it was: no jump when it takes hold.
    assert np.linalg.norm(pos["tap"] - pos["start"]) < 0.002
    assert scale["tap"] == pytest.approx(scale["start"], rel=1e-3)
    # Carried with the pinching hand, 0.2 m right and 5 cm up, as its pinch point moved.
    carried = pinch("carry", "moved", "right") - pinch("carry", "held", "right")
    assert carried == pytest.approx([0.2, 0.05, 0], abs=1e-3)
    assert pos["carry"] - pos["tap"] == pytest.approx([0.2, 0.05, 0], abs=0.005)
    # Turned 90° about +Y with the hand: the model keeps its offset from the pinch point,
    # turned with it (so it turns about the pinch point, not about some other point).
    before = pos["carry"] - pinch("turn", "held", "right")
    after = pos["turn"] - pinch("turn", "moved", "right")
    assert np.linalg.norm(before) > 0.1  # the model is well away from the pinching fingers
    assert after == pytest.approx([before[2], before[1], -before[0]], abs=0.005)
    # Not pinching, the hand moves and turns back: the model stays.
    assert pos["away"] == pytest.approx(pos["turn"], abs=1e-4)

    # Both hands pinch and are drawn apart: the model is scaled by the ratio of the
    # distances between their pinch points, and keeps that scale once let go.
    d0 = np.linalg.norm(pinch("apart", "held", "right") - pinch("apart", "held", "left"))
    d1 = np.linalg.norm(pinch("apart", "moved", "right") - pinch("apart", "moved", "left"))
    assert d1 / d0 > 1.3
    assert scale["apart"] / scale["away"] == pytest.approx(d1 / d0, rel=0.01)
    # A hand that goes away while pinching (controllers picked up) lets go of the model.
    assert steps["switched"]["grabbedBefore"] and not steps["switched"]["grabbed"]
