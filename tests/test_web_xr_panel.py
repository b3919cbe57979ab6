"""The in-headset panel of the doctor's page under IWER's emulated Quest 3 (#17 item 4), on the
clinic's server with a stored visit: the right controller's ray, then the right tracked hand's
pinch, pause, scrub, slow down and switch the views through it; a pinch on the hand's skin pins
a note that, after leaving VR and reloading, the desktop page shows on the hand. Screenshots
checked by their pixels: the panel drawn beside the hand, not over it."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageDraw

from test_hardening_page import only_reported
from test_web_clinic import PASSWORD, clinic  # noqa: F401 (fixture)
from test_web_doctor import BACKGROUND, pytestmark  # noqa: F401 (skip mark)
from test_web_workspace import magenta_at, stored_visit

XR_PANEL_JS = Path(__file__).resolve().parent / "js" / "xr_panel.mjs"
BUTTON = np.array([0x2B, 0x34, 0x40])  # the panel's idle button colour (web/xr_panel.js)


def run_panel(clinic, tmp_path, hand, shots: Path) -> dict:  # noqa: F811
    """tests/js/xr_panel.mjs on a stored visit of the clinic's server -> its JSON answer."""
    _, vid = stored_visit(clinic, tmp_path, hand)
    r = subprocess.run(["node", str(XR_PANEL_JS), clinic.base_url, vid, "moreau", PASSWORD, str(shots)],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_the_panel_pauses_scrubs_and_switches_views_by_ray_and_pinch_and_pins_a_note(
        clinic, tmp_path, right_hand, monkeypatch):  # noqa: F811
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "patient-home"))
    shots = Path(os.environ.get("VRMI_SHOTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    out = run_panel(clinic, tmp_path, right_hand, shots)
    # (401: the page asks who is signed in before the sign-in)
    assert only_reported(out["pageErrors"], "status of 401") == []
    steps = [s for s in out["steps"] if "by" in s]
    step = {(s["by"], s.get("button", "scrub" if "scrub" in s else "skin")): s for s in steps}
    ctl = lambda name: step[("controller", name)]  # noqa: E731
    hand = lambda name: step[("hand", name)]  # noqa: E731

    # Controller ray and trigger: pause; scrub to a quarter (a press on the bar pauses there);
    # one speed slower; the confidence map, the skeleton, the next light.
    assert ctl("pause")["paused"]
    assert ctl("scrub")["elapsedUs"] / ctl("scrub")["totalUs"] == pytest.approx(0.25, abs=0.03)
    assert ctl("slower")["speed"] == 0.5
    assert ctl("confidence")["panel"]["views"]["surface"] == "confidence"
    assert ctl("skeleton")["panel"]["views"]["skeleton"] is True
    assert ctl("lighting")["panel"]["views"]["lighting"] == "soft"
    # Tracked hand and pinch: the same, the other way.
    assert [s["paused"] for s in steps if s["by"] == "hand" and s.get("button") == "pause"] == [False, True]
    assert hand("scrub")["elapsedUs"] / hand("scrub")["totalUs"] == pytest.approx(0.75, abs=0.03)
    assert hand("faster")["speed"] == 1
    assert hand("texture")["panel"]["views"]["surface"] == "texture"
    assert hand("skeleton")["panel"]["views"]["skeleton"] is False
    # The panel's labels say what the page says; no press on it grabbed the hand.
    time_label = hand("scrub")["panel"]["texts"]["time"]
    assert "paused" in time_label and " / 00:02.0" in time_label, time_label
    assert not any(s["handGrabbed"] for s in steps)
    # Pin mode, then a pinch on the skin: one note, listed on the panel.
    assert hand("pin")["panel"]["pinning"] and hand("skin")["notes"] == 1
    assert not hand("skin")["panel"]["pinning"] and hand("skin")["panel"]["notes"] == ["@ pinned in VR"]

    # In VR: the panel is drawn where it is (its colours, its buttons, their text) and the
    # hand beside it: at most a tenth of the hand's box lies under the panel.
    rgb = np.asarray(Image.open(shots / "xr-panel.png").convert("RGB")).astype(int)
    view = out["view"]
    panel = Image.new("1", (rgb.shape[1], rgb.shape[0]))
    ImageDraw.Draw(panel).polygon([tuple(p) for p in view["panel"]], fill=1)
    under = np.asarray(panel)
    on_panel = rgb[under]
    assert under.sum() > 5000, view["panel"]
    assert (np.abs(on_panel - BACKGROUND).sum(axis=1) > 12).mean() > 0.6, "no panel drawn"
    assert (np.abs(on_panel - BUTTON).sum(axis=1) < 24).mean() > 0.1, "no buttons on the panel"
    assert (on_panel.min(axis=1) > 140).sum() > 300, "no text on the panel"  # light grey, anti-aliased
    hl, ht, hr, hb = (round(v) for v in view["hand"])
    assert under[ht:hb, hl:hr].mean() < 0.1, f"the panel {view['panel']} covers the hand {view['hand']}"
    box = rgb[ht:hb, hl:hr]
    assert (box[..., 0] - box[..., 2] > 30).mean() > 0.2, "no skin drawn where the hand is"

    # After leaving VR and a reload, the desktop page shows the note on the hand.
    note = out["desktop"]
    assert note["body"] == "pinned in VR" and note["visible"] and note["t_us"] is not None
    assert magenta_at(shots / "xr-desktop.png", note["screen"][:2], radius=3), "no marker where the note is"
