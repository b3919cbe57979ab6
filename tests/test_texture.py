"""vrmi.texture: atlas, projection, lighting, fusion, formats, the two-photo CLI.

The synthetic sample (vrmi.synth) is the ground truth: a known texture
rendered along known poses. Real photos come from ../shared/testdata.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import pytest

from vrmi.capture import open_source
from vrmi.errors import VrmiError
from vrmi.hand import HandShape, load_hand_model
from vrmi.texture import FusionOptions, TextureFuser, build_atlas
from vrmi.texture import quality as Q
from vrmi.texture.fill import push_pull
from vrmi.texture.formats import CONFIDENCE, KEYFRAME, TEXTURE, compact_jpeg, decode
from vrmi.texture.shading import Lighting, sh_basis
from vrmi.texture.view import extract_view

TESTDATA = Path(__file__).resolve().parents[1].parent / "shared" / "testdata"
K = np.array([[560.0, 0, 320], [0, 560.0, 240], [0, 0, 1]])


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    from vrmi.synth.sample import synthesize

    out = synthesize(tmp_path_factory.mktemp("tex") / "sample", seconds=4.0, fps=7.5)
    frames = [f.image for f in open_source(out / "video.mp4")]
    truth = dict(np.load(out / "truth.npz"))
    model = load_hand_model("right")
    rest = model.rest(HandShape(truth["betas"], float(truth["scale"])))
    return {"dir": out, "frames": frames, "truth": truth, "model": model, "rest": rest,
            "texture": cv2.imread(str(out / "texture.png"))}


def test_atlas_texels_map_back_to_their_uv():
    model = load_hand_model("right")
    atlas = build_atlas(model, 512)
    uv = atlas.points(np.column_stack([model.uvs, np.zeros(len(model.uvs))]))[:, :2]
    texel = np.column_stack([atlas.index % 512, atlas.index // 512])
    err = np.abs(uv * 512 - 0.5 - texel).max(1)
    assert np.percentile(err, 99) < 0.75
    assert 0.35 < atlas.palm.mean() < 0.65  # palm and back each take about half
    assert atlas.area.sum() == pytest.approx(
        0.5 * np.linalg.norm(np.cross(*(model.v_template[model.faces][:, 1:] -
                                        model.v_template[model.faces][:, :1]).transpose(1, 0, 2)),
                             axis=1).sum(), rel=0.01)  # faces too thin for a texel drop out


def test_view_sees_the_palm_not_the_back(sample):
    s = sample
    atlas = build_atlas(s["model"], 512)
    v, _ = s["model"].pose(s["rest"], s["truth"]["quats"][0], s["truth"]["translations"][0])
    view = extract_view(atlas, v, K, s["frames"][0])
    palm = atlas.palm[view.texels].mean()
    assert palm > 0.8, "frame 0 shows the palm: the texels seen must be palm texels"
    # Seen texels land on the hand: their colour is skin, not the grey-ish background.
    assert (view.weight > 0).all() and len(view.texels) > 0.3 * atlas.palm.sum()


def test_lighting_recovers_shading_despite_freckles():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(20000, 3))
    n[:, 2] = -np.abs(n[:, 2])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    light = np.array([-0.3, -0.5, -0.8]) / np.linalg.norm([-0.3, -0.5, -0.8])
    true_s = 0.4 + 0.6 * np.clip(n @ light, 0, None)
    albedo = np.array([150.0, 175, 218]) * (1 + 0.03 * rng.normal(size=(len(n), 1)))
    albedo[rng.random(len(n)) < 0.05] *= 0.6  # freckles: outliers to the fit
    lit = Lighting()
    lit.add(albedo * true_s[:, None], n)
    est = lit.shading(n)[:, 1]
    ratio = true_s / est
    # One unknown scale (the light level); up to it, shading within a few percent.
    assert np.std(ratio / np.median(ratio)) < 0.06
    assert sh_basis(n).shape == (len(n), 9)


def test_push_pull_keeps_known_and_fills_holes():
    img = np.zeros((64, 64, 3), np.float32)
    img[:, :32] = 100
    img[:, 32:] = 200
    w = np.ones((64, 64), np.float32)
    w[20:40, 20:44] = 0
    out = push_pull(img * w[..., None], w)
    assert np.allclose(out[w > 0], img[w > 0], atol=1e-3)
    assert out[30, 22, 0] < out[30, 42, 0]  # a hole takes its own side's colour
    assert 100 <= out[30, 22, 0] <= 200


def test_fusion_ground_truth_poses(sample):
    s, tr = sample, sample["truth"]
    fu = TextureFuser(s["model"], s["rest"], K, 640, 480, size=512)
    keys = [fu.add(f, q, t, ts) for f, q, t, ts in
            zip(s["frames"], tr["quats"], tr["translations"], tr["times"])]
    assert 5 <= sum(keys) <= len(keys)
    cov = fu.coverage()
    assert cov["palm"] > 0.85 and cov["back"] > 0.85, cov
    tex, conf = fu.texture(), fu.confidence()
    truth = cv2.resize(s["texture"], (512, 512), interpolation=cv2.INTER_AREA)
    seen = conf > 0
    matched = Q.exposure_matched(tex, truth, seen)
    assert Q.psnr(matched, truth, seen) > 27.0
    assert Q.ssim(matched, truth, seen) > 0.7
    # Filled-in texels are marked, and the gutter holds skin, not black.
    assert (conf[~build_atlas(s["model"], 512).mask] == 0).all()
    assert tex[~seen].mean() > 80
    kf = fu.keyframes()
    assert len(kf) == sum(keys) and kf[0].image(fu.atlas).shape == (512, 512, 4)
    assert kf[-1].time_s > kf[0].time_s


def test_key_frames_skip_still_and_blurred_frames(sample):
    s, tr = sample, sample["truth"]
    fu = TextureFuser(s["model"], s["rest"], K, 640, 480, size=256)
    f, q, t = s["frames"][0], tr["quats"][0], tr["translations"][0]
    assert fu.add(f, q, t, 0.0)
    assert not fu.add(f, q, t, 0.5), "no motion, within max_gap_s: no new key frame"
    blurred = cv2.GaussianBlur(s["frames"][3], (0, 0), 6)
    assert not fu.add(blurred, tr["quats"][3], tr["translations"][3], 1.2)
    assert fu.frames_rejected_blur == 1
    assert fu.add(s["frames"][3], tr["quats"][3], tr["translations"][3], 1.3)


def test_background_fusion_matches_foreground(sample):
    s, tr = sample, sample["truth"]
    fu = TextureFuser(s["model"], s["rest"], K, 640, 480,
                      options=FusionOptions(size=256, background=True))
    accepted = sum(fu.add(f, q, t, ts) for f, q, t, ts in
                   zip(s["frames"], tr["quats"], tr["translations"], tr["times"]))
    fu.close()
    # Frames arrive faster than here in no real pipeline; key frames offered while the worker
    # is busy are dropped (add returns False), every accepted one is merged.
    assert accepted >= 2 and fu.state.views == accepted
    assert fu.coverage()["total"] > 0.2


def test_compact_jpeg_within_budget(sample):
    data, q = compact_jpeg(sample["texture"])
    assert len(data) <= 300_000 and q >= 50
    assert decode(data).shape == (1024, 1024, 3)


def _cli(argv):
    from vrmi.cli import texture

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    texture.add_parser(sub)
    return texture.run(p.parse_args(["texture", *argv]))


def test_cli_two_photos_to_session_and_glb(sample, tmp_path):
    from vrmi.recording import open_session

    palm, back = tmp_path / "palm.png", tmp_path / "back.png"
    cv2.imwrite(str(palm), sample["frames"][0])
    cv2.imwrite(str(back), sample["frames"][27])
    intr = sample["dir"] / "intrinsics.json"
    out = tmp_path / "t.mcap"
    assert _cli([str(palm), str(back), "-o", str(out), "--size", "256",
                 "--intrinsics", str(intr), "--hand-length-mm", "182"]) == 0
    s = open_session(out)
    tex = s.blobs(TEXTURE)
    assert len(tex) == 1 and decode(tex[0][2]).shape == (256, 256, 3)
    assert tex[0][1]["coverage"]["palm"] > 0.5 and tex[0][1]["coverage"]["back"] > 0.4
    assert decode(s.blobs(CONFIDENCE)[0][2]).shape == (256, 256)
    assert [decode(b[2]).shape for b in s.blobs(KEYFRAME)] == [(256, 256, 4)] * 2
    from vrmi.export import write_glb

    glb = tmp_path / "t.glb"
    write_glb(glb, load_hand_model("right"), HandShape(s.header.betas, s.header.scale),
              s.times, s.quats, s.translations, texture_png=tex[-1][2])
    assert tex[-1][2] in glb.read_bytes()  # the fused texture is the GLB's base colour


@pytest.mark.parametrize("case, message", [
    ("small", "image too small"),
    ("blank", "no hand found"),
    ("same", "shows the palm of the hand, like"),
    ("blur", "too blurred"),
])
def test_cli_bad_input_names_photo_and_writes_nothing(sample, tmp_path, case, message):
    palm = tmp_path / "palm.png"
    cv2.imwrite(str(palm), sample["frames"][0])
    other = tmp_path / f"{case}.png"
    img = {"small": cv2.resize(sample["frames"][27], (100, 75)),
           "blank": np.full((480, 640, 3), 128, np.uint8),
           "same": sample["frames"][4],
           "blur": cv2.GaussianBlur(sample["frames"][27], (0, 0), 6)}[case]
    cv2.imwrite(str(other), img)
    out = tmp_path / "out"
    with pytest.raises(VrmiError, match=message) as e:
        _cli([str(palm), str(other), "-o", str(out)])
    assert str(other) in str(e.value)
    assert not out.exists()


def test_real_photos_same_side_refused(tmp_path):
    folder = TESTDATA / "hands" / "mediapipe_samples"
    if not folder.exists():
        pytest.skip(f"{folder} absent (shared test data not installed)")
    photo = folder / "hand_landmarker_test_image.jpg"
    out = tmp_path / "out"
    with pytest.raises(VrmiError) as e:
        _cli([str(photo), str(photo), "-o", str(out)])
    assert str(photo) in str(e.value)
    assert not out.exists()
