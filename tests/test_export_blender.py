"""The exported GLB opens in Blender: skinned mesh, armature, animation, texture."""

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from vrmi.export import write_glb
from vrmi.hand.articulation import build_articulation

SCRIPT = Path(__file__).parent / "blender" / "import_gltf.py"


@pytest.mark.skipif(shutil.which("blender") is None, reason="blender not installed (make test installs it)")
def test_blender_imports_the_animated_skinned_hand(right_hand, tmp_path):
    art = build_articulation(right_hand)
    params = np.zeros((24, 28))
    params[:, 3:6] = [0, 0, 0.4]
    params[:, 6 + 6::4] = np.linspace(0, 1.2, 24)[:, None]  # the fingers close over a second
    times = np.arange(24) / 24
    glb = tmp_path / "hand.glb"
    write_glb(glb, right_hand, right_hand.mean_shape(), times, art.quats(params), params[:, 3:6])
    r = subprocess.run(["blender", "-b", "--factory-startup", "--python", str(SCRIPT), "--", str(glb)],
                       capture_output=True, text=True, timeout=120)
    line = next((x for x in r.stdout.splitlines() if x.startswith("VRMI_RESULT ")), None)
    assert line, r.stdout[-2000:] + r.stderr[-2000:]
    got = json.loads(line.removeprefix("VRMI_RESULT "))
    assert got["meshes"] == 1 and got["vertices"] == [len(right_hand.v_template)]
    assert got["armatures"] == 1 and got["bones"] == [right_hand.num_joints]
    assert got["skinned"] == [True]
    (_, (start, end)), = got["actions"]
    assert end - start == pytest.approx(23, abs=0.5)  # 23/24 s at Blender's 24 fps
    assert got["images"] and got["images"][0][1][0] > 0
