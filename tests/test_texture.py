"""vrmi.texture: atlas, projection, lighting, fusion, formats, the two-photo CLI.

The synthetic sample (vrmi.synth) is the ground truth: a known texture
rendered along known poses. Real photos come from ../shared/testdata.
"""

from __future__ import annotations

import argparse
import functools
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from vrmi.capture import open_source
from vrmi.errors import VrmiError
from vrmi.hand import HandShape, load_hand_model
from vrmi.texture import BackgroundFuser, FusionOptions, TextureFuser, TextureState, build_atlas, formats
from vrmi.texture import quality as Q
from vrmi.texture import texels as T
from vrmi.texture.fill import push_pull
from vrmi.texture.formats import CONFIDENCE, KEYFRAME, TEXTURE, best_within, compact_jpeg, decode, encode
from vrmi.texture.shading import Lighting, fit_light, sh_basis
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
    for away in ([5.0, 0, 0], [0, 0, -1.0]):  # beside the image, behind the camera: nothing seen
        assert len(extract_view(atlas, v + away, K, s["frames"][0]).texels) == 0


def test_view_hides_texels_behind_a_nearer_surface():
    from vrmi.texture.atlas import Atlas, _rasterise

    # Two squares facing the camera: a small one 10 cm in front of a large one, each on its
    # own half of the UV map.
    quad = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    verts = np.vstack([np.column_stack([quad * 0.05, np.full(4, 0.5)]),
                       np.column_stack([quad * 0.02, np.full(4, 0.4)])])
    faces = np.array([[0, 2, 1], [0, 3, 2], [4, 6, 5], [4, 7, 6]])  # normals towards -z
    uvs = np.vstack([(quad + 1) / 2 * [0.45, 0.9] + 0.05, (quad + 1) / 2 * [0.45, 0.9]
                     + [0.5, 0.05]])
    index, face, bary = _rasterise(uvs, faces, 128)
    atlas = Atlas(128, index, face, bary, np.zeros(len(index), bool),
                  np.ones(len(index)), faces)
    image = np.full((480, 640, 3), 200, np.uint8)
    view = extract_view(atlas, verts, K, image)
    seen = np.zeros(len(index), bool)
    seen[view.texels] = True
    p = atlas.points(verts)
    back = face >= 2
    behind = ~back & (np.abs(p[:, :2]).max(1) < 0.024)
    # The near square's shadow on the far one reaches 0.02 * 0.5 / 0.4 = 0.025 m from the axis.
    clear = ~back & (np.abs(p[:, :2]).max(1) > 0.03) & (np.abs(p[:, :2]).max(1) < 0.045)
    assert not seen[behind].any(), "the near square hides what lies behind it"
    assert seen[clear].all() and seen[back & (np.abs(p[:, :2]) < 0.015).all(1)].all()


def test_state_keeps_each_texels_best_views():
    atlas = build_atlas(load_hand_model("right"), 64)
    n, rng = len(atlas.index), np.random.default_rng(1)
    state = TextureState(atlas, slots=3)
    offered = [[] for _ in range(n)]
    for v in range(7):
        texels = np.sort(rng.choice(n, n // 2, replace=False))
        weight = rng.choice([0.2, 0.5, 1.0, 1.5], len(texels)).astype(np.float32)  # with ties
        colour = np.full((len(texels), 3), v, np.float32)
        normal = np.tile(np.float32([0, 0, -1]), (len(texels), 1))
        state.add(texels, colour, normal, weight)
        for t, w in zip(texels, weight):
            offered[t].append((float(w), v))
    for t in range(0, n, 7):
        best = sorted((w for w, _ in offered[t]), reverse=True)[:3]
        kept = [(float(w), int(c)) for w, c in zip(state.weight[t], state.colour[t, :, 0]) if w > 0]
        assert sorted((w for w, _ in kept), reverse=True) == best  # the best weights, ties either way
        assert all(k in offered[t] for k in kept), "each slot holds one view's own weight and colour"
        assert np.isclose(state.w1[t], best[0] if best else 0)


def test_albedo_follows_the_consensus_not_an_outlying_best_view(monkeypatch):
    # The agreement rule alone: matching each view's level first (tested below) would take
    # out the best view's uniform 3 grey levels this test measures the weighting by.
    monkeypatch.setattr(T, "match_levels", lambda *args: None)

    atlas = build_atlas(load_hand_model("right"), 64)
    n, rng = len(atlas.index), np.random.default_rng(2)
    normal = rng.normal(size=(n, 3)).astype(np.float32)
    normal[:, 2] = -np.abs(normal[:, 2])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    texels = np.arange(n)
    # The best view is 60 grey levels off on half the texels (a misaligned freckle), 3 on the
    # rest; the two views behind it agree with each other.
    best = np.where(np.arange(n) % 2 == 0, 160.0, 103.0)
    state = TextureState(atlas)
    for colour, w in ((best, 1.0), (np.full(n, 100.0), 0.9), (np.full(n, 100.0), 0.8)):
        state.add(texels, np.repeat(colour[:, None], 3, 1).astype(np.float32), normal,
                  np.full(n, w, np.float32))
    level = state.lighting.refit().colour(state.albedo(), normal)[:, 0]  # back to camera units
    assert np.allclose(level[::2], 100, atol=0.01), "the outlier is left out, not averaged in"
    assert (level[1::2] > 101.0).all() and (level[1::2] < 103.0).all(), \
        "agreeing views are averaged, the best one weighing most"


def _skin_under_light(rng, count=20000, highlight=0.0):
    n = rng.normal(size=(count, 3))
    n[:, 2] = -np.abs(n[:, 2])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    light = np.array([-0.3, -0.5, -0.8]) / np.linalg.norm([-0.3, -0.5, -0.8])
    half = (light + [0, 0, -1]) / np.linalg.norm(light + [0, 0, -1])
    true_s = 0.4 + 0.6 * np.clip(n @ light, 0, None)
    albedo = np.array([150.0, 175, 218]) * (1 + 0.03 * rng.normal(size=(len(n), 1)))
    albedo[rng.random(len(n)) < 0.05] *= 0.6  # freckles: outliers to the fit
    spec = highlight * np.clip(n @ half, 0, 1) ** 24
    return n, albedo, true_s, half, albedo * true_s[:, None] + spec[:, None]


def test_lighting_recovers_shading_despite_freckles():
    n, _, true_s, _, colour = _skin_under_light(np.random.default_rng(0))
    lit = Lighting()
    lit.add(np.arange(len(n)), colour, n)
    model = lit.refit()
    ratio = true_s / model.shading(n)[:, 1]
    # One unknown scale (the light level); up to it, shading within a few percent.
    assert np.std(ratio / np.median(ratio)) < 0.06
    assert model.ks == 0, "no highlight is invented where there is none"
    assert sh_basis(n).shape == (len(n), 9)


def test_lighting_takes_a_white_highlight_out_of_the_albedo():
    rng = np.random.default_rng(1)
    n, albedo, _, half, colour = _skin_under_light(rng, highlight=30.0)
    colour = colour + rng.normal(0, 4.0, colour.shape)  # a camera's noise
    lit = Lighting()
    for part in np.array_split(np.arange(len(n)), 4):  # four views
        lit.add(part, colour[part], n[part])
    model = lit.refit()
    assert np.degrees(np.arccos(np.clip(model.h @ half, -1, 1))) < 4
    assert 15 <= model.p <= 40 and 20 <= model.ks <= 40
    est = model.albedo(colour, n)
    # Up to the light level, the albedo's chromaticity holds where the highlight is strongest:
    # a highlight left in would whiten it (B/R up by ~10 % at the peak).
    peak = np.clip(n @ half, 0, 1) ** 24 > 0.5
    true_br = albedo[peak, 0] / albedo[peak, 2]
    assert abs(np.median(est[peak, 0] / est[peak, 2]) / np.median(true_br) - 1) < 0.02
    ratio = est[:, 1] / albedo[:, 1]
    assert np.std(ratio / np.median(ratio)) < 0.06
    # Rendering back gives what the camera saw.
    assert np.median(np.abs(model.colour(est, n) - colour)) < 1.0


def test_lighting_leaves_coloured_light_to_the_diffuse_fit():
    """Light bluer on one side of the hand is not a highlight, though it shows in the colour
    direction the highlight is searched in."""
    from vrmi.texture.shading import MAX_HIGHLIGHT_DEG

    rng = np.random.default_rng(6)
    n, _, _, half, colour = _skin_under_light(rng)
    blue = 30 * np.clip(n @ half, 0, 1) ** 24
    tinted = colour + np.column_stack([blue, 0.3 * blue, 0 * blue])  # BGR: a blue lobe
    assert fit_light(tinted, n).ks == 0
    # A white rim light from behind the hand (half vector 66 degrees off the axis): the lobe is
    # never put out there, where the outline's mixed pixels would mislead it.
    rim = np.array([0.9, -0.15, -0.4]) / np.linalg.norm([0.9, -0.15, -0.4])
    lit = fit_light(colour + 40 * (np.clip(n @ rim, 0, 1) ** 60)[:, None], n)
    assert lit.ks == 0 or np.degrees(np.arccos(-lit.h[2])) <= MAX_HIGHLIGHT_DEG + 0.5


def test_lighting_refits_when_asked_and_only_then():
    from vrmi.texture.shading import SAMPLES

    rng = np.random.default_rng(4)
    n, _, _, _, colour = _skin_under_light(rng, count=40000)
    lit = Lighting()
    with pytest.raises(ValueError, match="no view"):
        lit.refit()
    lit.add(np.arange(2000), colour[:2000], n[:2000])
    first = lit.refit()
    lit.add(np.arange(2000, 2100), colour[2000:2100], n[2000:2100])
    assert lit.refit() is not first, "refit() takes every sample in"
    assert lit.refit() is lit.refit(), "and only once"
    for part in np.array_split(np.arange(4000, 40000), 6):
        lit.add(part, colour[part], n[part])
    assert len(lit._weight) == SAMPLES  # a bounded sample of all the views


def test_lighting_is_steady_when_a_view_sees_one_texel_less():
    """The light's sample is chosen texel by texel (shading.sample_keys), not drawn per view:
    a view that sees one texel less (its visibility flipped at an occlusion's edge) moves
    the light by one sample's worth. A draw per view took a new sample every time (shading
    up to 3e-3 apart here, the highlight found in one fit and not in another)."""
    from vrmi.texture.shading import sample_keys

    rng = np.random.default_rng(7)
    n, _, _, _, colour = _skin_under_light(rng, highlight=30.0, count=60000)
    colour = colour + rng.normal(0, 4.0, colour.shape)
    views = [np.sort(rng.choice(len(n), 20000, replace=False)) for _ in range(6)]  # overlapping

    def fitted(drop: int | None):
        lit = Lighting()
        for i, v in enumerate(views):
            v = v[v != drop] if i == 1 else v
            lit.add(v, colour[v], n[v])
        return lit.refit()

    kept = int(views[1][np.argmin(sample_keys(views[1], 1))])  # surely in the sample
    probe = n[rng.choice(len(n), 5000, replace=False)]
    light = fitted(None)
    assert light.ks > 0
    for drop in (kept, int(views[1][7])):
        other = fitted(drop)
        assert np.abs(other.shading(probe) - light.shading(probe)).max() < 1e-4
        assert other.p == light.p and abs(other.ks - light.ks) < 0.05


def test_fused_texture_is_steady_under_a_depth_moved_by_1e_7(sample, monkeypatch):
    """Depths scaled by 1 + 2e-7 flip the visibility of a texel here and there, and the fused
    texture must change there only: nothing global (the light, a view's level) may jump. (One
    texel flipped in one view of ten here; with the light's sample drawn per view, the albedo
    moved by 1.8 grey levels at the median texel.)"""
    import vrmi.texture.view as view_module

    s, tr = sample, sample["truth"]
    depth_map = view_module.depth_map

    def fused(scale: float):
        monkeypatch.setattr(view_module, "depth_map", lambda *a: (
            lambda d, box: (d * np.float32(scale), box))(*depth_map(*a)))
        fu = TextureFuser(s["model"], s["rest"], K, 640, 480, size=512)  # 256: no texel flips
        for f, q, t, ts in list(zip(s["frames"], tr["quats"], tr["translations"], tr["times"]))[::3]:
            fu.add_view(f, s["model"].pose(s["rest"], q, t)[0], ts)
        return fu.state.lighting.refit(), fu.state.albedo(), fu.state.seen()

    (light, albedo, seen), (light2, albedo2, seen2) = fused(1.0), fused(1 + 2e-7)
    both = seen & seen2
    assert both.sum() > 0.99 * seen.sum()
    probe = np.random.default_rng(0).normal(size=(4000, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    assert np.abs(light.shading(probe) - light2.shading(probe)).max() < 1e-3
    diff = np.abs(albedo[both] - albedo2[both]).max(1)
    assert np.median(diff) < 0.01 and np.mean(diff > 0.5) < 0.005, (np.median(diff), np.mean(diff > 0.5))


def test_fusion_matches_each_views_level_before_averaging(monkeypatch):
    """A view exposed 30 % brighter than the others is brought to their level, also on a spot
    only it saw: the spot keeps its true contrast instead of the view's exposure."""
    atlas = build_atlas(load_hand_model("right"), 128)
    rng = np.random.default_rng(7)
    n = len(atlas.index)
    inside = cv2.distanceTransform(atlas.mask.astype(np.uint8), cv2.DIST_L2, 5)
    i, j = np.unravel_index(np.argmax(inside), inside.shape)
    block = np.zeros_like(atlas.mask)
    block[i - 1:i + 2, j - 1:j + 2] = True
    spot = atlas.gather(block)  # (N,) 9 texels deep inside a chart
    normal = np.column_stack([rng.normal(0, 0.3, (n, 2)), -np.ones(n)])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    albedo = np.where(spot, 100.0, 150.0)[:, None] * np.ones(3)
    colour = albedo * (0.6 - 0.4 * normal[:, 2:])  # lit from the camera's side
    state = TextureState(atlas, slots=4)
    everywhere, around = np.arange(n), np.flatnonzero(~spot)
    for texels, gain in ((around, 1.0), (around, 1.0), (everywhere, 1.3)):
        noisy = colour[texels] * gain + rng.normal(0, 1.0, (len(texels), 3))
        state.add(texels, noisy.astype(np.float32), normal[texels].astype(np.float32),
                  np.ones(len(texels), np.float32))
    out = state.albedo()
    ratio = out[spot, 1].mean() / np.median(out[~spot, 1])
    assert abs(ratio - 100 / 150) < 0.03, ratio  # unmatched: 130 / 150
    monkeypatch.setattr(T, "match_levels", functools.partial(T.match_levels, chunk=1))  # a view at a time
    assert np.allclose(state.albedo(), out, atol=1e-3)


def test_weighted_median_matches_its_definition():
    rng = np.random.default_rng(5)
    values = rng.integers(0, 6, (16, 400)).astype(np.float32)  # ties
    # Weights in general position: a cumulated weight exactly at half is a rounding coin-toss.
    weights = (rng.uniform(0.1, 2.0, (16, 400)) * (rng.random((16, 400)) > 0.3)).astype(np.float32)
    weights[:, :5] = 0  # columns no view saw
    got = T.weighted_median(values, weights)
    for j in range(values.shape[1]):
        w, v = weights[:, j], values[:, j]
        if w.sum() == 0:
            assert got[j] == np.inf
            continue
        ok = [x for x in v[w > 0] if w[v <= x].sum() >= 0.5 * w.sum()]
        assert got[j] == min(ok)


def test_state_memory_is_bounded_and_empty_views_do_not_count(monkeypatch):
    from vrmi.texture import state as S

    atlas = build_atlas(load_hand_model("right"), 64)
    n = len(atlas.index)
    monkeypatch.setattr(S, "STATE_BYTES_MAX", 18 * n * 6)
    assert TextureState(atlas).slots == 6
    monkeypatch.setattr(S, "STATE_BYTES_MAX", 18 * n)
    assert TextureState(atlas).slots == S.MIN_SLOTS
    state = TextureState(atlas, slots=3)
    state.add(np.zeros(0, np.int64), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32),
              np.zeros(0, np.float32))
    assert state.views == 0 and not state.seen().any()
    assert (state.texture() == 0).all()


def test_light_model_table_matches_the_exact_evaluation():
    from vrmi.texture.shading import LightModel

    rng = np.random.default_rng(3)
    n = rng.normal(size=(50000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)  # both hemispheres: the map's fold too
    coef = np.zeros((9, 3))
    coef[0], coef[3], coef[8] = 0.6, -0.4, 0.05
    h = np.array([-0.15, -0.28, -0.95]) / np.linalg.norm([-0.15, -0.28, -0.95])
    model = LightModel(coef, h, 60.0, 30.0)
    exact = model.exact(n)
    assert np.abs(model.shading(n) / exact[:, :3] - 1).max() < 0.005
    assert np.abs(model.highlight(n)[:, 0] - exact[:, 3]).max() < 0.3
    albedo = rng.uniform(50, 200, (len(n), 3))
    assert np.allclose(model.albedo(model.colour(albedo, n), n), albedo, rtol=1e-4, atol=1e-3)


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
    # The first key frame's partial is delit with the light of all the views, as the fused
    # texture is, not with the one known when it came (fitted on that view alone).
    from vrmi.texture.shading import Lighting
    from vrmi.texture.view import extract_view

    first = int(np.argmin(np.abs(tr["times"] - kf[0].time_s)))
    posed = s["model"].pose(s["rest"], tr["quats"][first], tr["translations"][first])[0]
    view = extract_view(fu.atlas, posed, K, s["frames"][first])
    assert np.array_equal(view.texels, kf[0].texels)
    whole = np.clip(fu.state.lighting.refit().albedo(view.colour, view.normal), 0, 255)
    alone = Lighting()
    alone.add(view.texels, view.colour, view.normal, view.weight)
    own = np.clip(alone.refit().albedo(view.colour, view.normal), 0, 255)
    err, err_own = np.abs(kf[0].albedo - whole).mean(), np.abs(kf[0].albedo - own).mean()
    assert err < 1.0 and err < 0.2 * err_own, (err, err_own)


def test_kept_key_frames_are_thinned_evenly_past_their_limit(sample, monkeypatch):
    """A long recording keeps at most KEYFRAMES_KEPT partials, every k-th key frame (k a power
    of two), while the fused texture still takes every key frame."""
    import vrmi.texture.keyframes as keyframes

    monkeypatch.setattr(keyframes, "KEYFRAMES_KEPT", 4)
    s, tr = sample, sample["truth"]
    fu = TextureFuser(s["model"], s["rest"], K, 640, 480, size=256)
    for f, q, t, ts in zip(s["frames"], tr["quats"], tr["translations"], tr["times"]):
        fu.add_key(f, q, t, ts)
    merged = fu.state.views
    assert merged == len(s["frames"]) > 16
    step = 1
    while -(-merged // step) > 4:
        step *= 2
    assert [k.time_s for k in fu.keyframes()] == list(tr["times"][::step])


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
    opts = dict(size=256, keep_keyframes=False)
    bg = BackgroundFuser(s["model"], s["rest"], K, 640, 480, options=FusionOptions(**opts))
    fg = TextureFuser(s["model"], s["rest"], K, 640, 480, options=FusionOptions(**opts))
    accepted = 0
    try:
        for f, q, t, ts in zip(s["frames"], tr["quats"], tr["translations"], tr["times"]):
            a = bg.add(f, q, t, ts)
            bg.flush()  # key frames come far apart in a real pipeline: none dropped here
            assert a == fg.add(f, q, t, ts)
            accepted += a
        assert accepted >= 2 and bg.views == accepted
        # The worker gets the hand's crop, not the frame: the same texels, the same colours.
        assert bg.coverage() == pytest.approx(fg.coverage())
        assert np.abs(bg.texture().astype(int) - fg.texture().astype(int)).mean() < 0.5
        worker = bg.process
        assert worker.pid != os.getpid() and worker.is_alive(), "fusion runs in its own process"
    finally:
        bg.close()
    assert not worker.is_alive()
    for late in (bg.texture, bg.flush, lambda: bg.add(s["frames"][0], tr["quats"][0],
                                                      tr["translations"][0], 99.0)):
        with pytest.raises(RuntimeError, match="closed"):
            late()


def _within(fn, seconds=60.0):
    """fn() in a thread: its result or exception, or a failure when it hangs."""
    out = {}

    def go():
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001
            out["error"] = e

    t = threading.Thread(target=go, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"{fn.__name__} hung"
    if "error" in out:
        raise out["error"]
    return out.get("value")


# The worker process builds a fuser of the class it is given: these run their add_view there.
class FailsOnFirstKeyFrame(TextureFuser):
    def add_view(self, image, vertices, time_s=0.0, *rest, **kw):
        if time_s == 0.0:
            raise RuntimeError("boom in key frame")
        return super().add_view(image, vertices, time_s, *rest, **kw)


class AlwaysFails(TextureFuser):
    def add_view(self, *view, **kw):
        raise ValueError("bad frame")


class Slow(TextureFuser):
    def add_view(self, *view, **kw):
        time.sleep(0.5)
        return super().add_view(*view, **kw)


def test_background_worker_failure_is_raised_and_does_not_hang(sample):
    s, tr = sample, sample["truth"]
    fu = BackgroundFuser(s["model"], s["rest"], K, 640, 480, options=FusionOptions(size=256),
                         fuser=FailsOnFirstKeyFrame)
    try:
        assert fu.add(s["frames"][0], tr["quats"][0], tr["translations"][0], 0.0)
        with pytest.raises(RuntimeError, match="boom in key frame"):
            _within(fu.flush)
        assert fu.views == 0
        # The worker is still there: the next key frame is merged, flush neither hangs nor
        # raises the old error again.
        assert fu.add(s["frames"][3], tr["quats"][3], tr["translations"][3], 1.3)
        _within(fu.flush)
        assert fu.views == 1 and [k.time_s for k in _within(fu.keyframes)] == [1.3]
    finally:
        _within(fu.close)


def test_background_error_still_closes_the_worker(sample):
    s, tr = sample, sample["truth"]
    fu = BackgroundFuser(s["model"], s["rest"], K, 640, 480, options=FusionOptions(size=256),
                         fuser=AlwaysFails)
    worker = fu.process
    assert fu.add(s["frames"][0], tr["quats"][0], tr["translations"][0], 0.0)
    with pytest.raises(ValueError, match="bad frame"):
        _within(fu.close)
    assert not worker.is_alive()


def test_background_worker_that_dies_is_a_clear_error(sample):
    s = sample
    fu = BackgroundFuser(s["model"], s["rest"], K, 640, 480, options=FusionOptions(size=256))
    fu.process.kill()
    fu.process.join(10)
    with pytest.raises(RuntimeError, match="texture worker process ended"):
        _within(fu.coverage)
    with pytest.raises(RuntimeError, match="texture worker process ended"):
        _within(fu.close)


def test_background_coverage_waits_for_the_worker(sample):
    s, tr = sample, sample["truth"]
    fu = BackgroundFuser(s["model"], s["rest"], K, 640, 480, options=FusionOptions(size=256),
                         fuser=Slow)
    try:
        assert fu.add(s["frames"][0], tr["quats"][0], tr["translations"][0], 0.0)
        assert fu.coverage()["total"] > 0.1, "coverage() must include the key frame handed in"
    finally:
        fu.close()


def test_best_within_picks_the_highest_quality_that_fits(sample):
    tex = sample["texture"]
    qualities = (50, 95, 80, 90)  # any order
    sizes = {q: len(encode(tex, "jpeg", q)) for q in qualities}
    budget = sizes[80]
    data, q = best_within(tex, "jpeg", budget, qualities=qualities)
    assert q == max(k for k, n in sizes.items() if n <= budget) and len(data) == sizes[q]
    # Nothing fits: the lowest quality tried, over budget (the caller decides).
    data, q = best_within(tex, "jpeg", 10, qualities=qualities)
    assert q == 50 and len(data) == sizes[50]
    data, q = best_within(tex, "webp", 10**9, qualities=(60, 70))
    assert q == 70 and decode(data).shape == tex.shape
    with pytest.raises(VrmiError):
        best_within(tex, "png", 10**9)
    with pytest.raises(VrmiError):
        best_within(tex, "jpeg", 10**9, qualities=())


def test_write_folder_uses_the_given_jpeg(sample, tmp_path, monkeypatch):
    tex = sample["texture"]
    jpeg = compact_jpeg(tex)
    monkeypatch.setattr(formats, "compact_jpeg", lambda *a, **k: pytest.fail("encoded again"))
    files = formats.write_folder(tmp_path / "t", tex, tex[..., 0], {}, jpeg)
    assert files["texture.jpg"].read_bytes() == jpeg[0]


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


def test_cli_folder_encodes_the_jpeg_once(sample, tmp_path, monkeypatch):
    palm, back = tmp_path / "palm.png", tmp_path / "back.png"
    cv2.imwrite(str(palm), sample["frames"][0])
    cv2.imwrite(str(back), sample["frames"][27])
    calls = []
    real = formats.best_within
    monkeypatch.setattr(formats, "best_within", lambda *a, **k: calls.append(1) or real(*a, **k))
    out = tmp_path / "out"
    assert _cli([str(palm), str(back), "-o", str(out), "--size", "128",
                 "--intrinsics", str(sample["dir"] / "intrinsics.json")]) == 0
    assert len(calls) == 1 and (out / "texture.jpg").exists()


def test_cli_refuses_a_session_of_another_hand_model(sample, tmp_path):
    from vrmi.recording import SessionWriter, open_session
    from vrmi.records import Intrinsics, PoseFrame, SessionHeader

    m = sample["model"]
    out = tmp_path / "mano.mcap"
    header = SessionHeader(hand_model="mano", side="right", betas=np.zeros(10), scale=1.0,
                           scale_source="model-average", joint_names=m.joint_names,
                           parents=m.parents, intrinsics=Intrinsics(560, 560, 320, 240, 640, 480),
                           source_fps=30.0)
    q, t = sample["truth"]["quats"][0], sample["truth"]["translations"][0]
    with SessionWriter(out, header) as w:
        w.write_pose(PoseFrame(0, 0.0, True, 1.0, q, t))
    before = out.read_bytes()
    palm, back = tmp_path / "palm.png", tmp_path / "back.png"
    cv2.imwrite(str(palm), sample["frames"][0])
    cv2.imwrite(str(back), sample["frames"][27])
    with pytest.raises(VrmiError, match="mano") as e:
        _cli([str(palm), str(back), "-o", str(out), "--size", "128",
              "--intrinsics", str(sample["dir"] / "intrinsics.json")])
    assert str(out) in str(e.value)
    assert out.read_bytes() == before and not open_session(out).blobs(TEXTURE)


def test_pose_refinement_pulls_the_fitted_hand_onto_the_photo(sample):
    """The pose pipeline's own fit (MediaPipe, keypoint fit) on the sample's frames: refined on
    the silhouette, the mesh comes nearer where the true pose puts it (a truth it never sees)."""
    from vrmi.hand import lbs
    from vrmi.pose import TrackOptions, track
    from vrmi.pose.refine import refine_pose
    from vrmi.records import Intrinsics

    s, tr = sample, sample["truth"]
    fitted = track(open_source(s["dir"] / "video.mp4"), TrackOptions(
        hand_length_mm=182.0, intrinsics=Intrinsics(560.0, 560.0, 320.0, 240.0, 640, 480)))
    model, rest = fitted.model, fitted.model.rest(fitted.shape)
    moving = fitted.articulation.moving_joints
    fixed = np.setdiff1d(np.arange(model.num_joints), moving)
    before, after = [], []
    for f in fitted.frames[::3]:
        if not f.tracked:
            continue
        true_v, _ = s["model"].pose(s["rest"], tr["quats"][f.index], tr["translations"][f.index])
        r = refine_pose(model, rest, f.quats, f.translation, K, s["frames"][f.index], moving)
        # The refined pose is the one the vertices come from, corrected at moving joints only.
        assert np.allclose(model.pose(rest, r.quats, r.translation)[0], r.vertices)
        assert np.allclose(np.abs((r.quats[fixed] * f.quats[fixed]).sum(1)), 1.0)
        for v, out in ((model.pose(rest, f.quats, f.translation)[0], before), (r.vertices, after)):
            out.append(np.linalg.norm(lbs.project(v, K) - lbs.project(true_v, K), axis=1).mean())
    assert len(before) >= 8
    assert np.median(after) < 0.85 * np.median(before), (before, after)
    assert max(a - b for a, b in zip(after, before)) < 2.0, "no frame made much worse"


def test_segmentation_learning_its_colours_on_a_shrunk_crop_agrees_with_grabcut_at_full_size(sample):
    """segment's colour models learnt on every other pixel (LEARN_PX) give the hand's mask that
    GrabCut learning on the whole crop gives, on the sample's true poses."""
    from vrmi.pose.refine import LEARN_PX, MAX_CROP_PX, segment
    from vrmi.render.depth import silhouette

    s, tr = sample, sample["truth"]
    assert LEARN_PX < MAX_CROP_PX
    for i in range(0, len(s["frames"]), 10):
        v, _ = s["model"].pose(s["rest"], tr["quats"][i], tr["translations"][i])
        # The prior a few pixels off, as a fitted pose's is.
        prior = np.roll(silhouette(v, s["model"].faces, K, 640, 480), (3, -4), axis=(0, 1))
        quick, full = segment(s["frames"][i], prior), segment(s["frames"][i], prior, learn_px=10_000)
        assert quick is not None and full is not None
        a, b = quick > 0, full > 0
        assert (a & b).sum() / (a | b).sum() > 0.97
        truth = silhouette(v, s["model"].faces, K, 640, 480) > 0
        assert (a & truth).sum() / (a | truth).sum() > 0.9


def test_track_refinement_carries_corrections_to_the_frames_between(sample):
    """A whole recording fitted 5 mm off: refining every 3rd frame corrects the others too."""
    from vrmi.hand import lbs
    from vrmi.pose.refine import refine_track
    from vrmi.records import PoseFrame

    s, tr = sample, sample["truth"]
    model, rest = s["model"], s["rest"]
    n = len(s["frames"])
    off = np.array([0.004, -0.003, 0.0])
    frames = [PoseFrame(i, float(tr["times"][i]), True, 1.0, tr["quats"][i], tr["translations"][i] + off)
              for i in range(n)]
    frames[5] = PoseFrame(5, float(tr["times"][5]), False, 0.0)  # a lost frame stays lost
    from vrmi.hand.articulation import build_articulation

    refined, count = refine_track(model, rest, K, s["frames"], frames,
                                  build_articulation(model).moving_joints, every=3)
    assert count >= n // 3 - 3 and len(refined) == n and not refined[5].tracked

    def error(f):
        v, _ = model.pose(rest, f.quats, f.translation)
        g, _ = model.pose(rest, tr["quats"][f.index], tr["translations"][f.index])
        return np.linalg.norm(lbs.project(v, K) - lbs.project(g, K), axis=1).mean()

    between = [i for i in range(n) if i % 3 and i != 5]
    before = np.median([error(frames[i]) for i in between])
    after = np.median([error(refined[i]) for i in between])
    assert before > 3.0 and after < 0.6 * before, (before, after)


def test_pose_refinement_pulls_back_a_hand_fitted_farther_off_than_the_tight_clip(sample):
    """The true poses 8 mm off (10 px, beyond TIGHT_RESIDUAL_PX): the first round's wide clip
    still pulls the hand most of the way back (clipped at TIGHT_RESIDUAL_PX from the start, the
    error falls only to 0.75 of where it was)."""
    from vrmi.hand import lbs
    from vrmi.hand.articulation import build_articulation
    from vrmi.pose.refine import TIGHT_RESIDUAL_PX, refine_pose

    s, tr = sample, sample["truth"]
    model, rest = s["model"], s["rest"]
    moving = build_articulation(model).moving_joints
    off = np.array([0.0064, -0.0048, 0.0])
    before, after = [], []
    for i in range(0, len(s["frames"]), 3):
        true_px = lbs.project(model.pose(rest, tr["quats"][i], tr["translations"][i])[0], K)
        r = refine_pose(model, rest, tr["quats"][i], tr["translations"][i] + off, K, s["frames"][i], moving)
        start = model.pose(rest, tr["quats"][i], tr["translations"][i] + off)[0]
        before.append(np.linalg.norm(lbs.project(start, K) - true_px, axis=1).mean())
        after.append(np.linalg.norm(lbs.project(r.vertices, K) - true_px, axis=1).mean())
    assert np.median(before) > 1.5 * TIGHT_RESIDUAL_PX
    assert np.median(after) < 0.65 * np.median(before), (before, after)


def test_track_refinement_in_worker_processes_gives_the_same_poses(sample):
    """Frames refined side by side by a pool of spawned processes come out exactly as refined
    one after another here: GrabCut is seeded per frame, so no refinement depends on which
    process ran it, nor on what ran before."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from vrmi.hand.articulation import build_articulation
    from vrmi.pose.refine import refine_track
    from vrmi.records import PoseFrame

    s, tr = sample, sample["truth"]
    n = 12
    off = np.array([0.004, -0.003, 0.0])
    frames = [PoseFrame(i, float(tr["times"][i]), True, 1.0, tr["quats"][i], tr["translations"][i] + off)
              for i in range(n)]
    joints = build_articulation(s["model"]).moving_joints
    here, count = refine_track(s["model"], s["rest"], K, s["frames"][:n], frames, joints, every=2)
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        pooled, count_pooled = refine_track(s["model"], s["rest"], K, s["frames"][:n], frames,
                                            joints, every=2, pool=pool)
    assert count == count_pooled >= 4
    for a, b in zip(here, pooled):
        assert np.array_equal(a.quats, b.quats) and np.array_equal(a.translation, b.translation)
    assert not np.array_equal(here[4].translation, frames[4].translation), "refined at all"


def test_refining_processes_run_one_blas_thread_and_leave_this_environment_alone(monkeypatch):
    """vrmi process's refining processes start with one BLAS and OpenMP thread each (the
    processes are the parallelism), and the job's own environment is as it was."""
    from vrmi.pipeline.offline import _refiners

    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    with _refiners(2) as pool:
        assert pool is not None
        seen = {pool.submit(os.getenv, name).result() for name in
                ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS") for _ in range(4)}
    assert seen == {"1"}
    assert os.environ["OMP_NUM_THREADS"] == "3" and "OPENBLAS_NUM_THREADS" not in os.environ


def test_key_frame_partial_keeps_its_confidence_and_colour():
    """A partial's WebP (formats.keyframe_blob) keeps the alpha (its confidence) exactly and
    the colour within a few grey levels where seen."""
    rng = np.random.default_rng(5)
    image = np.zeros((256, 256, 4), np.uint8)
    skin = cv2.GaussianBlur(rng.integers(90, 200, (120, 140, 3), dtype=np.uint8), (9, 9), 3)
    image[60:180, 50:190, :3] = skin
    image[60:180, 50:190, 3] = rng.integers(1, 256, (120, 140), dtype=np.uint8)
    time_s, data, meta = formats.keyframe_blob(1.5, image, {"index": 3})
    back = decode(data)
    assert (time_s, meta) == (1.5, {"format": "webp", "size": 256, "index": 3}) and data[8:12] == b"WEBP"
    assert np.array_equal(back[..., 3], image[..., 3])
    seen = image[..., 3] > 0
    assert np.abs(back[..., :3].astype(int) - image[..., :3])[seen].mean() < 3


def test_track_refinement_also_refines_the_frames_it_is_asked_to(sample):
    """The texture's key frames are refined themselves, not only given carried corrections:
    `also` is asked of every tracked frame in order, and the frames it picks are refined."""
    from vrmi.hand import lbs
    from vrmi.hand.articulation import build_articulation
    from vrmi.pose.refine import refine_track
    from vrmi.records import PoseFrame

    s, tr = sample, sample["truth"]
    model, rest = s["model"], s["rest"]
    n = 30
    off = np.array([0.004, -0.003, 0.0])
    frames = [PoseFrame(i, float(tr["times"][i]), True, 1.0, tr["quats"][i], tr["translations"][i] + off)
              for i in range(n)]
    frames[3] = PoseFrame(3, float(tr["times"][3]), False, 0.0)
    asked = []

    def pick(f, image):
        asked.append(f.index)
        assert image is s["frames"][f.index]
        return f.index in (13, 26)

    refined, count = refine_track(model, rest, K, s["frames"][:n], frames,
                                  build_articulation(model).moving_joints, every=1000, also=pick)
    assert asked == [i for i in range(n) if i != 3], "asked of every tracked frame, in order"
    assert count == 3  # frame 0 (a multiple of every) and the two picked

    def error(f):
        v, _ = model.pose(rest, f.quats, f.translation)
        g, _ = model.pose(rest, tr["quats"][f.index], tr["translations"][f.index])
        return np.linalg.norm(lbs.project(v, K) - lbs.project(g, K), axis=1).mean()

    for i in (13, 26):
        assert error(refined[i]) < 0.6 * error(frames[i]), i
