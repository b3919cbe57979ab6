"""Inputs of the reconstruction: validation errors, stereo matching, monocular ONNX, cameras."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from vrmi.capture import load_intrinsics
from vrmi.errors import VrmiError
from vrmi.reconstruct import EmptyFrameError, ReconstructParams, make_frame, open_recording, reconstruct_frame
from vrmi.reconstruct.pointcloud import CloudParams
from vrmi.reconstruct.rgbd import depth_unit
from vrmi.records import Intrinsics

K = Intrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)


def _plane(z_m: float = 0.5) -> np.ndarray:
    return np.full((480, 640), int(z_m * 1000), dtype=np.uint16)


def test_depth_and_colour_of_different_sizes():
    with pytest.raises(VrmiError, match=r"d\.png: depth is 640x480 but colour is 320x240"):
        make_frame(0, 0.0, _plane(), 0.001, K, np.zeros((240, 320, 3), np.uint8), "d.png")


def test_missing_intrinsics():
    with pytest.raises(VrmiError, match="d.png: missing camera intrinsics"):
        make_frame(0, 0.0, _plane(), 0.001, None, None, "d.png")


def test_intrinsics_of_another_size():
    with pytest.raises(VrmiError, match="intrinsics are for 320x240 but depth is 640x480"):
        make_frame(0, 0.0, _plane(), 0.001, Intrinsics(300, 300, 160, 120, 320, 240), None, "d.png")


def test_unknown_depth_unit():
    with pytest.raises(VrmiError, match="d.png: depth unit 'furlong' is unknown"):
        depth_unit("furlong", "d.png")
    with pytest.raises(VrmiError, match="d.png: depth unit unknown"):
        make_frame(0, 0.0, _plane(), None, K, None, "d.png")
    # mm counts read as metres: a 500 m hand is not a hand.
    with pytest.raises(VrmiError, match="d.png: depth in an unknown unit: median 500 m"):
        make_frame(0, 0.0, _plane(), 1.0, K, None, "d.png")
    assert depth_unit("sr305", "x") == pytest.approx(1.25e-4)
    assert depth_unit("0.002", "x") == pytest.approx(0.002)


def test_empty_and_all_background_frames():
    empty = make_frame(0, 0.0, np.zeros((480, 640), np.uint16), 0.001, K, None, "empty.png")
    with pytest.raises(EmptyFrameError, match="empty.png: empty frame"):
        reconstruct_frame(empty)
    far = make_frame(1, 0.0, _plane(2.0), 0.001, K, None, "far.png")
    params = ReconstructParams(cloud=CloudParams(depth_range=(0.2, 0.8)))
    for method in ("realtime", "poisson", "ball-pivoting"):
        with pytest.raises(EmptyFrameError, match="far.png: all background"):
            reconstruct_frame(far, ReconstructParams(method=method, cloud=params.cloud))


def test_hand_mask_wins_over_depth_range():
    depth = _plane(0.5)
    mask = np.zeros((480, 640), bool)
    mask[100:200, 300:400] = True
    frame = make_frame(0, 0.0, depth, 0.001, K, None, "m.png", mask)
    mesh = reconstruct_frame(frame).mesh
    u = mesh.vertices[:, 0] / mesh.vertices[:, 2] * K.fx + K.cx
    assert u.min() >= 299 and u.max() <= 400 and mesh.num_faces > 1000


def test_plain_folder_with_camera_file(tmp_path):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}_depth.png"), _plane(0.4 + 0.01 * i))
        cv2.imwrite(str(tmp_path / f"{i}_rgb.png"), np.full((480, 640, 3), 90, np.uint8))
    (tmp_path / "intrinsics.json").write_text(json.dumps(
        {"fx": 600, "fy": 600, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480, "depth_unit": "mm"}))
    seq = open_recording(tmp_path)
    frames = list(seq)
    assert seq.layout == "folder" and len(frames) == 3
    assert frames[2].depth[0, 0] == pytest.approx(0.42) and frames[2].color is not None


def test_tum_layout_pairs_by_timestamp(tmp_path):
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    d_lines, c_lines = [], []
    for i in range(2):
        t = 100.0 + i / 30
        cv2.imwrite(str(tmp_path / f"depth/{t:.6f}.png"), np.full((480, 640), 2500, np.uint16))  # 0.5 m
        cv2.imwrite(str(tmp_path / f"rgb/{t + 0.005:.6f}.png"), np.full((480, 640, 3), 50 + i, np.uint8))
        d_lines.append(f"{t:.6f} depth/{t:.6f}.png")
        c_lines.append(f"{t + 0.005:.6f} rgb/{t + 0.005:.6f}.png")
    (tmp_path / "depth.txt").write_text("# depth maps\n" + "\n".join(d_lines))
    (tmp_path / "rgb.txt").write_text("# colour\n" + "\n".join(c_lines))
    seq = open_recording(tmp_path, intrinsics=K)
    frames = list(seq)
    assert seq.layout == "tum"
    assert frames[0].depth[0, 0] == pytest.approx(0.5)
    assert frames[1].color[0, 0, 0] == 51 and frames[1].time_s == pytest.approx(1 / 30, abs=1e-5)


def test_bad_intrinsics_file(tmp_path):
    (tmp_path / "cam.json").write_text('{"fx": 1}')
    with pytest.raises(VrmiError, match="cam.json: bad intrinsics"):
        load_intrinsics(tmp_path / "cam.json")


def test_stereo_sgbm_recovers_a_plane(tmp_path):
    from vrmi.reconstruct.stereo import StereoCalibration, StereoSource

    f, baseline, disparity = 500.0, 0.075, 40  # -> z = f b / d = 0.9375 m
    rng = np.random.default_rng(0)
    texture = cv2.resize(rng.integers(0, 255, (120, 170), dtype=np.uint8), (680, 480),
                         interpolation=cv2.INTER_NEAREST)
    left = np.ascontiguousarray(texture[:, :640])
    right = np.ascontiguousarray(texture[:, disparity:disparity + 640])  # left x -> right x - d
    cv2.imwrite(str(tmp_path / "left.png"), left)
    cv2.imwrite(str(tmp_path / "right.png"), right)
    Km = [[f, 0, 319.5], [0, f, 239.5], [0, 0, 1]]
    (tmp_path / "calib.json").write_text(json.dumps({"width": 640, "height": 480, "K1": Km, "K2": Km,
                                                     "R": np.eye(3).tolist(), "T": [-baseline, 0, 0]}))
    src = StereoSource(tmp_path / "left.png", tmp_path / "right.png",
                       StereoCalibration.load(tmp_path / "calib.json"))
    frame = next(iter(src))
    z = frame.depth[60:420, 180:600]  # away from the borders SGBM cannot match
    assert (z > 0).mean() > 0.9
    assert np.median(z[z > 0]) == pytest.approx(f * baseline / disparity, rel=0.01)


def _tiny_depth_model(path, fixed: bool) -> None:
    """depth = 0.3 + 0.2 * mean over channels of the normalised image (with mean 0, std 1)."""
    import onnx
    from onnx import TensorProto, helper

    shape = [1, 3, 48, 64] if fixed else [1, 3, "H", "W"]
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["m"], axes=[1], keepdims=1),
        helper.make_node("Mul", ["m", "gain"], ["g"]),
        helper.make_node("Add", ["g", "offset"], ["depth"]),
    ]
    graph = helper.make_graph(
        nodes, "tiny_depth", [helper.make_tensor_value_info("image", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, shape[2], shape[3]])],
        [helper.make_tensor("gain", TensorProto.FLOAT, [], [0.2]),
         helper.make_tensor("offset", TensorProto.FLOAT, [], [0.3])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


@pytest.mark.parametrize("fixed", [False, True])
def test_monocular_onnx_depth(tmp_path, fixed):
    pytest.importorskip("onnxruntime")
    from vrmi.reconstruct.monocular import MonocularDepth, MonocularParams, MonocularSource

    _tiny_depth_model(tmp_path / "tiny.onnx", fixed)
    img = np.zeros((480, 640, 3), np.uint8)
    img[:, 320:] = 255  # left half: depth 0.3 m, right half: 0.5 m
    cv2.imwrite(str(tmp_path / "frame.png"), img)
    model = MonocularDepth(tmp_path / "tiny.onnx", MonocularParams(mean=(0, 0, 0), std=(1, 1, 1)))
    src = MonocularSource(tmp_path / "frame.png", model, K)
    frame = next(iter(src))
    assert frame.depth.shape == (480, 640)
    assert frame.depth[240, 100] == pytest.approx(0.3, abs=1e-3)
    assert frame.depth[240, 540] == pytest.approx(0.5, abs=1e-3)
    mesh = reconstruct_frame(frame, ReconstructParams(cloud=CloudParams(depth_range=(0.25, 0.35)))).mesh
    assert mesh.vertices[:, 2].max() < 0.31  # only the near half survives the depth range


def test_monocular_needs_intrinsics(tmp_path):
    pytest.importorskip("onnxruntime")
    from vrmi.reconstruct.monocular import MonocularDepth, MonocularSource

    _tiny_depth_model(tmp_path / "tiny.onnx", False)
    cv2.imwrite(str(tmp_path / "frame.png"), np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(VrmiError, match="missing camera intrinsics"):
        next(iter(MonocularSource(tmp_path / "frame.png", MonocularDepth(tmp_path / "tiny.onnx"), None)))
    with pytest.raises(VrmiError, match="nope.onnx: ONNX model file not found"):
        MonocularDepth(tmp_path / "nope.onnx")


@pytest.mark.parametrize("kind, package", [("oakd", "depthai"), ("realsense", "pyrealsense2")])
def test_camera_missing_is_a_clear_error(kind, package):
    from vrmi.reconstruct.cameras import open_camera

    try:
        __import__(package)
    except ImportError:
        with pytest.raises(VrmiError, match=f"{kind}: the {package} package is not installed"):
            open_camera(kind)
    else:  # package present: without hardware attached the camera is "not connected"
        with pytest.raises(VrmiError, match=f"{kind}: (no camera connected|cannot start)"):
            next(iter(open_camera(kind, max_frames=1)))


def test_impossible_intrinsics_are_refused(tmp_path):
    import json

    from vrmi.reconstruct import load_intrinsics

    p = tmp_path / "camera.json"
    p.write_text(json.dumps({"fx": -500, "fy": 500, "cx": 320, "cy": 240, "width": 640, "height": 480}))
    with pytest.raises(VrmiError, match="camera.json: bad intrinsics"):
        load_intrinsics(p)
