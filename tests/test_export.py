"""vrmi.export: the animated GLB (checked by the Khronos validator and by
three.js in headless Chromium) and the per-frame keypoint JSON.

The JS checks need `npm ci` at the repo root (the Makefile runs it before the
tests); without node_modules they skip, saying so.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from vrmi.errors import VrmiError
from vrmi.export import write_frames_json, write_glb
from vrmi.export.gltf import top_influences
from vrmi.export.skin_texture import neutral_skin_png
from vrmi.hand import KEYPOINT_NAMES, HandShape, lbs, load_hand_model
from vrmi.records import Intrinsics

REPO = Path(__file__).resolve().parents[1]
JS = REPO / "tests" / "js"
NODE_MODULES = REPO / "node_modules"
CHROMIUM = Path("/usr/bin/chromium")
FPS = 30.0


# ---------------------------------------------------------------- helpers


def _require_node(*packages: str) -> str:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not on PATH (needed for the glTF validator / three.js checks)")
    for p in packages:
        if not (NODE_MODULES / p / "package.json").exists():
            pytest.skip(f"node_modules/{p} missing: run `npm ci` at the repo root")
    return node


def _run_node(script: str, *args: str, timeout: float = 180) -> dict:
    node = shutil.which("node")
    proc = subprocess.run([node, str(JS / script), *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, f"{script} failed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    return json.loads(proc.stdout)


def _validate(path: Path) -> dict:
    _require_node("gltf-validator")
    return _run_node("validate_gltf.mjs", str(path))


def _three_load(path: Path, *args: str) -> dict:
    _require_node("three", "playwright-core")
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not installed (Debian's chromium runs the three.js check)")
    return _run_node("three_load.mjs", str(path), *args)


def _axis_angle_quat(axis, angle) -> np.ndarray:
    """(..., 4) quaternion (x, y, z, w) for rotations about a fixed unit axis."""
    angle = np.asarray(angle, dtype=np.float64)
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    return np.concatenate([np.sin(angle / 2)[..., None] * axis, np.cos(angle / 2)[..., None]],
                          axis=-1)


def _camera_from_gltf(p) -> np.ndarray:
    """glTF world (Y up, -Z forward) -> vrmi camera space (y down, z forward)."""
    p = np.asarray(p, dtype=np.float64)
    return p * np.array([1.0, -1.0, -1.0])


def _posed_joints(model, rest, quats, translation) -> np.ndarray:
    _, pos = lbs.forward_kinematics(lbs.quat_to_rotmat(quats), rest.joints, model.parents)
    return pos + translation


def _skin4(model, rest, quats, translation) -> np.ndarray:
    """Skinning with the exported 4 renormalised influences per vertex."""
    joints4, w4 = top_influences(model.weights, 4)
    w = np.zeros_like(model.weights, dtype=np.float64)
    np.add.at(w, (np.arange(len(w))[:, None], joints4), w4.astype(np.float64))
    rots, pos = lbs.forward_kinematics(lbs.quat_to_rotmat(quats), rest.joints, model.parents)
    return lbs.skin(rest.vertices, w, rots, pos, rest.joints) + translation


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def model():
    return load_hand_model("right")


@pytest.fixture(scope="module")
def shape(model):
    betas = np.random.default_rng(3).normal(0.0, 0.6, model.num_betas)
    return model.with_length(HandShape(betas), 0.185)


@pytest.fixture(scope="module")
def anim(model):
    """35 capture frames at 30 fps; frames 12-16 untracked (a gap in the GLB).

    Fingers flex progressively, the hand turns about the camera's z and
    drifts; times start at 1.5 s (the export must start the clip at 0).
    """
    n_all, J = 35, model.num_joints
    times_all = 1.5 + np.arange(n_all) / FPS
    tracked = np.ones(n_all, dtype=bool)
    tracked[12:17] = False
    s = np.linspace(0.0, 1.0, n_all)
    quats = np.zeros((n_all, J, 4))
    quats[..., 3] = 1.0
    for f in range(5):
        for k, j in enumerate(model.finger_joints[f]):
            # flexion towards the palm (-z side), more at the distal joints
            quats[:, j] = _axis_angle_quat([1.0, 0.0, 0.1 * (f - 2)], -(0.5 + 0.3 * k) * 1.4 * s)
    quats[:, 0] = _axis_angle_quat([0.2, 0.3, 1.0], 0.8 * s - 0.3)
    translations = np.stack([0.03 * np.sin(3 * s), -0.02 + 0.01 * s, 0.40 + 0.05 * s], axis=1)
    quats_nan = quats.copy()
    quats_nan[~tracked] = np.nan  # untracked rows carry no pose
    trans_nan = translations.copy()
    trans_nan[~tracked] = np.nan
    return {
        "times_all": times_all, "tracked": tracked,
        "quats_all": quats_nan, "translations_all": trans_nan,
        "times": times_all[tracked], "quats": quats[tracked], "translations": translations[tracked],
    }


@pytest.fixture(scope="module")
def glb(model, shape, anim, tmp_path_factory):
    path = tmp_path_factory.mktemp("glb") / "hand.glb"
    write_glb(path, model, shape, anim["times"], anim["quats"], anim["translations"])
    return path


@pytest.fixture(scope="module")
def intrinsics():
    return Intrinsics(fx=910.0, fy=905.0, cx=640.5, cy=359.25, width=1280, height=720,
                      source="file")


# ---------------------------------------------------------------- texture


def test_neutral_skin_png_is_a_faint_skin_tone():
    from PIL import Image

    data = neutral_skin_png(size=256)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert neutral_skin_png(size=256) == data  # deterministic
    img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.float64)
    assert img.shape == (256, 256, 3)
    mean = img.reshape(-1, 3).mean(axis=0)
    assert mean[0] > mean[1] > mean[2] > 100  # light, warm: red > green > blue
    lum = img.mean(axis=2)
    assert 0.5 < lum.std() < 6.0  # some variation, but faint
    # low frequency: neighbouring pixels differ far less than the overall spread
    assert np.abs(np.diff(lum, axis=1)).mean() < 0.2 * lum.std() + 0.6
    with pytest.raises(ValueError):
        neutral_skin_png(size=1)


# ---------------------------------------------------------------- GLB contents


def test_glb_accessors_read_back(model, shape, anim, glb):
    import pygltflib

    g = pygltflib.GLTF2.load(str(glb))
    blob = g.binary_blob()
    dtypes = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}
    ncomp = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}

    def read(i: int) -> np.ndarray:
        a = g.accessors[i]
        v = g.bufferViews[a.bufferView]
        start = (v.byteOffset or 0) + (a.byteOffset or 0)
        arr = np.frombuffer(blob, dtype=dtypes[a.componentType], count=a.count * ncomp[a.type],
                            offset=start)
        return arr.reshape(a.count, ncomp[a.type]) if ncomp[a.type] > 1 else arr

    rest = model.rest(shape)
    J, V = model.num_joints, len(rest.vertices)
    assert len(g.meshes) == 1 and len(g.meshes[0].primitives) == 1 and len(g.skins) == 1
    prim = g.meshes[0].primitives[0]
    pos = read(prim.attributes.POSITION)
    assert pos.shape == (V, 3)
    np.testing.assert_allclose(pos, rest.vertices, atol=1e-7)
    nrm = read(prim.attributes.NORMAL)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    # normals point outwards: the faces are counter-clockwise from outside
    # (positive enclosed volume) and the vertex normals agree with them
    f = model.faces
    a_, b_, c_ = (pos[f[:, k]].astype(np.float64) for k in range(3))
    assert np.einsum("fi,fi->f", a_, np.cross(b_, c_)).sum() / 6 > 0
    face_n = np.cross(b_ - a_, c_ - a_)
    agree = np.einsum("fi,fi->f", face_n, nrm[f].sum(axis=1)) > 0
    assert agree.mean() > 0.97
    np.testing.assert_array_equal(read(prim.attributes.TEXCOORD_0), model.uvs.astype(np.float32))
    np.testing.assert_array_equal(read(prim.indices).reshape(-1, 3), model.faces)
    joints4 = read(prim.attributes.JOINTS_0).astype(np.int64)
    w4 = read(prim.attributes.WEIGHTS_0).astype(np.float64)
    assert joints4.shape == (V, 4) and joints4.max() < J
    np.testing.assert_allclose(w4.sum(axis=1), 1.0, atol=1e-6)
    # the 4 largest model weights, renormalised, largest first
    order = np.argsort(-model.weights, axis=1)[:, :4]
    top = np.take_along_axis(model.weights.astype(np.float64), order, axis=1)
    top /= top.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(w4, top, atol=1e-6)
    used = w4 > 0
    np.testing.assert_array_equal(joints4[used], order[used])

    skin = g.skins[0]
    assert len(skin.joints) == J
    assert [g.nodes[n].name for n in skin.joints] == list(model.joint_names)
    ibm = read(skin.inverseBindMatrices).reshape(J, 4, 4).transpose(0, 2, 1)  # column-major
    expected = np.tile(np.eye(4), (J, 1, 1))
    expected[:, :3, 3] = -rest.joints
    np.testing.assert_allclose(ibm, expected, atol=1e-7)
    # joint nodes: rest offsets from the parent, identity rotation (the bind pose)
    for j, n in enumerate(skin.joints):
        node = g.nodes[n]
        p = model.parents[j]
        offset = rest.joints[j] - (rest.joints[p] if p >= 0 else 0.0)
        np.testing.assert_allclose(node.translation or [0, 0, 0], offset, atol=1e-12)
        assert node.rotation in (None, [0, 0, 0, 1])
        assert sorted(node.children or []) == sorted(
            skin.joints[c] for c in np.flatnonzero(model.parents == j))
    # top node converts camera space to glTF: 180 degrees about X; it is the
    # root joint's parent; the mesh node sits at the scene root, untransformed
    root_node = skin.joints[int(np.flatnonzero(model.parents < 0)[0])]
    tops = [n for n in g.scenes[g.scene].nodes if g.nodes[n].mesh is None]
    assert len(tops) == 1 and g.nodes[tops[0]].rotation == [1.0, 0.0, 0.0, 0.0]
    assert g.nodes[tops[0]].children == [root_node]
    mesh_nodes = [n for n in g.scenes[g.scene].nodes if g.nodes[n].mesh is not None]
    assert len(mesh_nodes) == 1 and g.nodes[mesh_nodes[0]].skin == 0
    assert g.nodes[mesh_nodes[0]].translation is None and g.nodes[mesh_nodes[0]].rotation is None

    (a,) = g.animations
    t0 = anim["times"] - anim["times"][0]
    by_target = {(c.target.node, c.target.path): a.samplers[c.sampler] for c in a.channels}
    assert len(by_target) == J + 1
    for j, n in enumerate(skin.joints):
        s = by_target[(n, "rotation")]
        assert s.interpolation == "LINEAR"
        np.testing.assert_allclose(read(s.input), t0, atol=1e-6)
        q = read(s.output).astype(np.float64)
        sign = np.sign(np.einsum("nc,nc->n", q, anim["quats"][:, j]))
        np.testing.assert_allclose(q * sign[:, None], anim["quats"][:, j], atol=1e-6)
        assert np.all(np.einsum("nc,nc->n", q[1:], q[:-1]) >= 0)  # sign-continuous
    tr = read(by_target[(root_node, "translation")].output)
    np.testing.assert_allclose(tr, anim["translations"], atol=1e-7)
    assert g.accessors[by_target[(root_node, "translation")].input].max[0] == pytest.approx(
        t0[-1], abs=1e-6)

    # the default texture is the neutral skin PNG, embedded
    (img,) = g.images
    v = g.bufferViews[img.bufferView]
    assert img.mimeType == "image/png"
    assert blob[v.byteOffset:v.byteOffset + v.byteLength] == neutral_skin_png(512)
    mat = g.materials[prim.material]
    assert g.textures[mat.pbrMetallicRoughness.baseColorTexture.index].source == 0


def test_glb_embeds_a_given_texture(model, shape, anim, tmp_path):
    import pygltflib
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (64, 32), (10, 200, 30)).save(buf, format="PNG")
    png = buf.getvalue()
    path = tmp_path / "tex.glb"
    write_glb(path, model, shape, anim["times"][:3], anim["quats"][:3], anim["translations"][:3],
              texture_png=png)
    g = pygltflib.GLTF2.load(str(path))
    v = g.bufferViews[g.images[0].bufferView]
    assert g.binary_blob()[v.byteOffset:v.byteOffset + v.byteLength] == png


# ---------------------------------------------------------------- validator


def test_glb_passes_khronos_validator(model, glb):
    report = _validate(glb)
    issues = report["issues"]
    assert issues["numErrors"] == 0, issues["messages"]
    assert issues["numWarnings"] == 0, issues["messages"]
    info = report["info"]
    assert info["totalVertexCount"] == len(model.v_template)
    assert info["totalTriangleCount"] == len(model.faces)
    assert info["animationCount"] == 1 and info["hasSkins"] and info["hasTextures"]
    assert info["maxInfluences"] == 4
    (image,) = [r for r in info["resources"] if r["pointer"] == "/images/0"]
    assert image["image"]["width"] == 512 and image["mimeType"] == "image/png"


def test_left_hand_single_frame_glb_passes_validator(tmp_path):
    left = load_hand_model("left")
    q = np.zeros((1, left.num_joints, 4))
    q[..., 3] = 1.0
    path = tmp_path / "left.glb"
    write_glb(path, left, left.mean_shape(), np.array([7.25]), q, np.array([[0.0, 0.0, 0.5]]))
    issues = _validate(path)["issues"]
    assert issues["numErrors"] == 0, issues["messages"]


def test_validator_catches_a_broken_glb(glb, tmp_path):
    # The check above means something only if the validator does flag errors.
    bad = tmp_path / "broken.glb"
    data = bytearray(glb.read_bytes())
    data[8:12] = (len(data) + 100).to_bytes(4, "little")  # wrong total length in the header
    bad.write_bytes(bytes(data))
    assert _validate(bad)["issues"]["numErrors"] > 0


# ---------------------------------------------------------------- three.js


@pytest.fixture(scope="module")
def three_result(glb, anim):
    k = 20  # a keyframe after the gap
    t = float(anim["times"][k] - anim["times"][0])
    return k, _three_load(glb, "--time", repr(t), "--vertices")


def test_three_loads_skinned_animated_textured_hand(model, anim, three_result):
    _, r = three_result
    assert r["pageErrors"] == []
    assert r["skinnedMeshes"] == 1
    assert r["bones"] == model.num_joints
    assert r["boneNames"] == list(model.joint_names)
    assert r["vertexCount"] == len(model.v_template)
    (clip,) = r["clips"]
    assert clip["duration"] == pytest.approx(anim["times"][-1] - anim["times"][0], abs=1e-5)
    assert clip["tracks"] == model.num_joints + 1
    tex = r["texture"]
    assert tex["decoded"] and (tex["width"], tex["height"]) == (512, 512)
    from PIL import Image

    png = np.asarray(Image.open(io.BytesIO(neutral_skin_png(512))).convert("RGB"), dtype=float)
    np.testing.assert_allclose(tex["meanRGB"], png.reshape(-1, 3).mean(axis=0), atol=2.0)


def test_three_pose_matches_model(model, shape, anim, three_result):
    """three.js's animated skeleton and skinned vertices, back in camera
    space, equal vrmi's own forward kinematics and (4-influence) skinning."""
    k, r = three_result
    rest = model.rest(shape)
    q, t = anim["quats"][k], anim["translations"][k]
    bones = _camera_from_gltf(r["sample"]["boneWorld"])
    np.testing.assert_allclose(bones, _posed_joints(model, rest, q, t), atol=2e-6)
    verts = _camera_from_gltf(r["sample"]["vertices"])
    np.testing.assert_allclose(verts, _skin4(model, rest, q, t), atol=5e-6)
    # and close to the full-weight model: dropping influences costs < 1 mm
    full, _ = model.pose(rest, q, t)
    assert np.abs(verts - full).max() < 1e-3


def test_three_renders_a_frame(three_result):
    _, r = three_result
    render = r["render"]
    if not render["webgl"]:
        pytest.skip(f"headless chromium offers no WebGL here: {render['reason']}")
    # the hand, 40-45 cm in front of the recording camera, covers part of the frame
    assert 200 < render["nonBackgroundPixels"] < 0.5 * render["width"] * render["height"]
    red, green, blue = render["meanRGB"]
    assert red > green > blue  # lit skin texture, not an untextured grey or black


# ---------------------------------------------------------------- frames JSON


def test_frames_json_matches_model_pose(model, shape, anim, intrinsics, tmp_path):
    path = tmp_path / "frames.json"
    write_frames_json(path, model, shape, intrinsics, anim["times_all"], anim["tracked"],
                      anim["quats_all"], anim["translations_all"])

    def no_nan(c):
        raise AssertionError(f"non-standard JSON constant {c}")

    doc = json.loads(path.read_text(encoding="utf-8"), parse_constant=no_nan)
    assert doc["format"] == "vrmi.frames/1"
    assert doc["keypoint_names"] == list(KEYPOINT_NAMES)
    assert doc["intrinsics"] == {"fx": 910.0, "fy": 905.0, "cx": 640.5, "cy": 359.25,
                                 "width": 1280, "height": 720, "source": "file"}
    frames = doc["frames"]
    assert len(frames) == len(anim["times_all"])
    rest = model.rest(shape)
    n_tracked = 0
    for i, fr in enumerate(frames):
        assert fr["time_s"] == pytest.approx(anim["times_all"][i], abs=1e-12)
        assert fr["tracked"] is bool(anim["tracked"][i])
        if not fr["tracked"]:
            assert fr["keypoints3d_m"] is None and fr["keypoints2d_px"] is None
            continue
        n_tracked += 1
        _, kp = model.pose(rest, anim["quats_all"][i], anim["translations_all"][i])
        kp3 = np.asarray(fr["keypoints3d_m"])
        kp2 = np.asarray(fr["keypoints2d_px"])
        assert kp3.shape == (21, 3) and kp2.shape == (21, 2)
        np.testing.assert_allclose(kp3, kp, atol=1e-7)
        np.testing.assert_allclose(kp2, lbs.project(kp, intrinsics.K), atol=1e-4)
    assert n_tracked == int(anim["tracked"].sum()) == 30
    # the fingertips really moved: first and last tracked frames differ by cm
    first, last = (np.asarray(f["keypoints3d_m"]) for f in (frames[0], frames[-1]))
    assert np.linalg.norm(first[8] - last[8]) > 0.02


def test_frames_json_projection_convention(model, intrinsics, tmp_path):
    """A point on the optical axis lands on (cx, cy); x right / y down in pixels."""
    J = model.num_joints
    q = np.zeros((2, J, 4))
    q[..., 3] = 1.0
    shape = model.mean_shape()
    wrist_rest = model.rest(shape).keypoints[0]  # at rest, identity pose, no translation
    # translations that put the wrist keypoint on the optical axis, then off it
    tr = np.array([[0.0, 0.0, 0.5], [0.05, 0.02, 0.5]]) - wrist_rest
    path = tmp_path / "axis.json"
    write_frames_json(path, model, shape, intrinsics, [0.0, 0.1], [True, True], q, tr)
    f0, f1 = json.loads(path.read_text())["frames"]
    assert f0["keypoints2d_px"][0] == pytest.approx([640.5, 359.25], abs=1e-4)  # the wrist
    u, v = f1["keypoints2d_px"][0]
    assert u == pytest.approx(640.5 + 910.0 * 0.1, abs=1e-3)
    assert v == pytest.approx(359.25 + 905.0 * 0.04, abs=1e-3)


# ---------------------------------------------------------------- errors, atomicity


def _exports(model, shape, anim, intrinsics):
    return {
        "glb": lambda p: write_glb(p, model, shape, anim["times"], anim["quats"],
                                   anim["translations"]),
        "json": lambda p: write_frames_json(p, model, shape, intrinsics, anim["times_all"],
                                            anim["tracked"], anim["quats_all"],
                                            anim["translations_all"]),
    }


@pytest.mark.parametrize("kind", ["glb", "json"])
def test_unwritable_path_raises_and_leaves_nothing(kind, model, shape, anim, intrinsics,
                                                   tmp_path):
    export = _exports(model, shape, anim, intrinsics)[kind]
    # a folder that does not exist
    with pytest.raises(VrmiError, match="cannot write"):
        export(tmp_path / "missing" / f"out.{kind}")
    assert list(tmp_path.iterdir()) == []
    # a path that is a folder: the temporary file is made, the rename fails
    target = tmp_path / f"out.{kind}"
    target.mkdir()
    with pytest.raises(VrmiError, match="cannot write"):
        export(target)
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]
    assert list(target.iterdir()) == []


@pytest.mark.parametrize("kind", ["glb", "json"])
def test_failed_write_keeps_the_previous_file(kind, model, shape, anim, intrinsics, tmp_path,
                                              monkeypatch):
    export = _exports(model, shape, anim, intrinsics)[kind]
    target = tmp_path / f"out.{kind}"
    target.write_bytes(b"previous export")

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(VrmiError, match="No space left"):
        export(target)
    assert target.read_bytes() == b"previous export"
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]
    monkeypatch.undo()
    export(target)  # and a successful export replaces it
    assert target.read_bytes() != b"previous export"
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]


def test_bad_input_is_rejected_before_writing(model, shape, anim, intrinsics, tmp_path):
    path = tmp_path / "bad.glb"
    times, quats, trans = anim["times"], anim["quats"], anim["translations"]
    swapped = times.copy()
    swapped[[3, 4]] = swapped[[4, 3]]
    with pytest.raises(VrmiError, match="strictly increasing"):
        write_glb(path, model, shape, swapped, quats, trans)
    with pytest.raises(VrmiError, match="quats has shape"):
        write_glb(path, model, shape, times, quats[:, :5], trans)
    with pytest.raises(VrmiError, match="at least one frame"):
        write_glb(path, model, shape, times[:0], quats[:0], trans[:0])
    with pytest.raises(VrmiError, match="NaN"):
        write_glb(path, model, shape, times, anim["quats_all"][: len(times)], trans)
    with pytest.raises(VrmiError, match="not a PNG"):
        write_glb(path, model, shape, times, quats, trans, texture_png=b"GIF89a....")
    with pytest.raises(VrmiError, match="tracked frame"):
        nan_tracked = anim["tracked"].copy()
        nan_tracked[14] = True  # a frame whose pose is NaN
        write_frames_json(tmp_path / "bad.json", model, shape, intrinsics, anim["times_all"],
                          nan_tracked, anim["quats_all"], anim["translations_all"])
    assert list(tmp_path.iterdir()) == []


def test_top_influences_keeps_largest_and_renormalises():
    w = np.array([[0.1, 0.5, 0.05, 0.2, 0.15, 0.0],
                  [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    joints, weights = top_influences(w, 4)
    assert joints[0].tolist() == [1, 3, 4, 0]
    np.testing.assert_allclose(weights[0], np.array([0.5, 0.2, 0.15, 0.1]) / 0.95, atol=1e-7)
    assert joints[1].tolist() == [2, 0, 0, 0] and weights[1].tolist() == [1.0, 0.0, 0.0, 0.0]
    assert math.isclose(float(weights.sum(axis=1, dtype=np.float32)[0]), 1.0, abs_tol=1e-7)
