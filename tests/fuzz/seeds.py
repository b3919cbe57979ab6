"""The first inputs of every target's corpus, made with the project's own encoders.

    PYTHONPATH=tests:src python -m fuzz.seeds     # writes corpus/<target>/seed-*

Run once to start a corpus; the long run's --update-corpus then merges what atheris found into
corpus/<target>/ (minimized). Seeds are valid inputs of every kind a decoder reads, small, so
that mutations start from deep inside each format rather than at its magic bytes.
"""

from __future__ import annotations

import hashlib
import json
import struct
import tempfile
from pathlib import Path

import cv2
import numpy as np

from fuzz.harness import CORPUS
from fuzz.targets import _COMPRESSION, _TOPICS, TARGETS
from vrmi.hand import load_hand_model
from vrmi.hand.articulation import build_articulation
from vrmi.pipeline.handmodel import stream_info
from vrmi.recording import SessionWriter, codec
from vrmi.records import Intrinsics, MeshSessionHeader, PoseFrame, SessionHeader
from vrmi.streaming import wire

STREAM = {"hand_model": "anny", "side": "right", "joint_names": ["wrist", "thumb1", "index1"],
          "moving": [1, 2], "fps": 30.0}
K = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480, "file")


def _image(fmt: str, channels: int = 3, dtype: type = np.uint8) -> bytes:
    img = (np.arange(8 * 8 * channels) % 251).astype(dtype).reshape(8, 8, channels).squeeze()
    ok, buf = cv2.imencode(fmt, img)
    assert ok, fmt
    return buf.tobytes()


IMAGES = {"png": _image(".png"), "png-alpha": _image(".png", 4), "png-grey": _image(".png", 1),
          "png-16bit": _image(".png", 3, np.uint16), "jpeg": _image(".jpg"),
          "webp": _image(".webp", 4), "bmp": _image(".bmp"), "pgm": _image(".pgm", 1)}


def _hand_header(joints: int | None = None) -> SessionHeader:
    """A header of the default right hand (what an upload needs), or of a small made-up one."""
    if joints is None:
        model = load_hand_model("right")
        names, parents, betas = tuple(model.joint_names), np.asarray(model.parents), model.shapedirs.shape[2]
    else:
        names, parents, betas = tuple(f"j{i}" for i in range(joints)), np.arange(joints) - 1, 3
    return SessionHeader("anny", "right", np.zeros(betas), 1.0, "model-average", names, parents, K, 30.0)


def _frames(n_joints: int, n: int = 3) -> list[PoseFrame]:
    rng = np.random.default_rng(0)
    out = [PoseFrame(0, 0.0, False, 0.0)]
    for i in range(1, n):
        q = rng.normal(size=(n_joints, 4))
        out.append(PoseFrame(i, i / 30, True, 0.9, q / np.linalg.norm(q, axis=1, keepdims=True),
                             rng.normal(size=3), rng.uniform(0, 480, (21, 2))))
    return out


def _records(flags: int, records: list[tuple[str, int, int, bytes]]) -> bytes:
    """The structured session input that targets._session reads: flags, then per message its
    topic's index, kind bits, time in ms and payload."""
    out = bytearray([flags])
    for topic, kind, time_ms, payload in records:
        out += struct.pack("<BBHH", _TOPICS.index(topic), kind, time_ms, len(payload)) + payload
    return bytes(out)


def _session_records(header: SessionHeader | MeshSessionHeader, frames: list[PoseFrame],
                     blobs: list[tuple[str, int, bytes]], flags: int = 0) -> bytes:
    records = [(codec.HEADER_TOPIC, 0, 0, codec.dumps(codec.header_to_json(header)))]
    n_joints = codec.n_joints(header)
    records += [(codec.POSE_TOPIC, 0, int(f.time_s * 1000), codec.dumps(codec.frame_to_json(f, n_joints)))
                for f in frames]
    records += [(topic, kind, 100, data) for topic, kind, data in blobs]
    records.append((codec.SUMMARY_TOPIC, 0, 100, b'{"frames": 3}'))
    return _records(flags, records)


def _session_files(folder: Path) -> dict[str, bytes]:
    """Session files as the writer makes them: zstd, lz4, mesh-only, cut off."""
    out = {}
    for name, header, compression in (("hand-zstd", _hand_header(3), "zstd"),
                                      ("hand-lz4", _hand_header(3), "lz4"),
                                      ("mesh", MeshSessionHeader(K, 10.0), "zstd")):
        path = folder / f"{name}.mcap"
        with SessionWriter(path, header, compression=compression, flush_every=2) as w:  # type: ignore[arg-type]
            for f in _frames(3) if isinstance(header, SessionHeader) else []:
                w.write_pose(f)
            w.write_blob("/vrmi/texture", 0.1, IMAGES["png"], {"format": "png"})
            w.write_summary({"frames": 3})
        out[name] = path.read_bytes()
    out["cut-off"] = out["hand-zstd"][: len(out["hand-zstd"]) * 2 // 3]
    return out


def _room_program() -> bytes:
    """A patient's session through the room target's ops (targets.room)."""
    def raw(op: int, message: bytes) -> bytes:
        return bytes([op]) + struct.pack("<H", len(message)) + message

    hello = wire.encode_control({"kind": "hello", "stream": STREAM})
    pose = wire.encode_pose(wire.WirePose(1, 10, True, 0.5, np.zeros(3), np.tile([0, 0, 0, 1.0], (2, 1))))
    upload = bytes([3, 1, 0, 1]) + struct.pack("<H", 5) + b"model"
    return (raw(0, hello) + raw(0, pose) + raw(1, wire.encode_control({"kind": "ping", "t": 1}))
            + upload + bytes([2, 3, 4, 2, 0, 0, 1, 0]) + bytes([4, 5, 6, 7]))


def seeds() -> dict[str, dict[str, bytes]]:
    hello = {"kind": "hello", "stream": STREAM}
    offer = {"kind": "offer", "blob": "texture", "size": 100,
             "sha256": hashlib.sha256(bytes(100)).hexdigest()}
    controls = [hello, offer, {"kind": "ping", "t": 12345}, {"kind": "auth", "token": "x" * 43},
                {"kind": "need", "blob": "model", "sha256": "00" * 32, "missing": [0, 1]}]
    control_bytes = {c["kind"]: wire.encode_control(c) for c in controls}
    model = load_hand_model("right")
    upload_stream = stream_info(model, build_articulation(model), 30.0)
    pose = wire.encode_pose(wire.WirePose(7, 123456, True, 0.8, np.array([0.01, -0.02, 0.4]),
                                          np.tile([0, 0, 0, 1.0], (16, 1))))
    lost = wire.encode_pose(wire.WirePose(8, 123490, False, 0.0, np.zeros(3), np.zeros((0, 4))))
    right = _hand_header()
    n = len(right.joint_names)
    blob, video = 2, 2 | 32  # kind bits: a blob's bytes; a blob of the video's key frames
    with tempfile.TemporaryDirectory() as tmp:
        files = _session_files(Path(tmp))
    camera = {"fx": 500.0, "fy": 501.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    xml = (b"<?xml version='1.0'?><depth><focal_length_x>525</focal_length_x><focal_length_y>525"
           b"</focal_length_y><principal_point_x>319.5</principal_point_x><principal_point_y>239.5"
           b"</principal_point_y><z_multiplication_factor>1000</z_multiplication_factor></depth>")
    eye = np.eye(3).tolist()
    stereo = {"width": 640, "height": 480, "K1": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
              "K2": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "R": eye, "T": [-0.06, 0, 0], "D1": [0] * 5}
    return {
        "wire_pose": {"tracked": pose, "lost": lost},
        "wire_chunk": {"one": wire.split_blob("texture", bytes(range(100)))[0],
                       "empty": wire.split_blob("model", b"")[0]},
        "wire_control": control_bytes,
        "wire_stream": {"poses-and-controls": bytes([9]) + b"".join(
            wire.frame_stream(m) for m in (control_bytes["auth"], control_bytes["hello"], pose, lost,
                                           wire.split_blob("keyframes", b"k" * 40)[0]))},
        "room": {"session": _room_program(),
                 "big-hello": bytes([2, 255, 40, 16, 0, 0, 0, 0])},
        "room_control": {k: v[2:] for k, v in control_bytes.items()}
                        | {"upload-hello": json.dumps({"kind": "hello", "stream": upload_stream}).encode()},
        "session_file": files,
        "session_records": {
            "hand": _session_records(_hand_header(3), _frames(3), [("/vrmi/texture", blob, IMAGES["png"])]),
            "mesh-lz4": _session_records(MeshSessionHeader(K, 10.0), [], [("/vrmi/mesh", blob, b"draco")], 1),
            "cut-off": _session_records(_hand_header(3), _frames(3), [], 8 | 4)},
        "upload": {
            "poses": _session_records(right, _frames(n), [
                ("/vrmi/texture", blob, IMAGES["png"]),
                ("/vrmi/texture_confidence", blob, IMAGES["png-grey"]),
                ("/vrmi/texture_keyframe", video, IMAGES["webp"])]),
            "meshes": _session_records(MeshSessionHeader(K, 10.0), [], [("/vrmi/mesh", blob, b"draco" * 4)])},
        "intrinsics": {"fx": b"\x00" + json.dumps(camera).encode(),
                       "K": b"\x02" + json.dumps({"K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]]}).encode(),
                       "open3d": b"\x00" + json.dumps({"width": 640, "height": 480, "intrinsic_matrix":
                                                       [500, 0, 0, 0, 500, 0, 320, 240, 1]}).encode(),
                       "pcl": b"\x01" + xml},
        "stereo_calibration": {"calibration": json.dumps(stereo).encode()},
        "rgbd_camera": {"json": b"\x00" + json.dumps(camera | {"depth_unit": "mm"}).encode(),
                        "xml": b"\x03" + xml},
        "texture_photo": IMAGES,
        "texture_bytes": IMAGES,
    }


def write(folder: Path = CORPUS) -> None:
    made = seeds()
    assert set(made) == set(TARGETS), set(TARGETS) ^ set(made)
    for target, items in made.items():
        (folder / target).mkdir(parents=True, exist_ok=True)
        for name, data in items.items():
            (folder / target / f"seed-{name}").write_bytes(data)


if __name__ == "__main__":
    assert _COMPRESSION  # the flags' compression order is targets._session's
    write()
