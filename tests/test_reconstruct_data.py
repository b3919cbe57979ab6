"""The pipeline on real RGB-D recordings, into a session and out again (CLI end to end)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vrmi.errors import VrmiError
from vrmi.reconstruct import (
    ReconstructParams,
    export_meshes,
    load_intrinsics,
    open_recording,
    read_meshes,
    reconstruct,
    reconstruct_frame,
)
from vrmi.reconstruct.codec import encode_mesh
from vrmi.reconstruct.geometry import Mesh
from vrmi.reconstruct.pipeline import FrameResult
from vrmi.reconstruct.storage import MESH_CHANNEL, MeshSessionWriter
from vrmi.records import Intrinsics, MeshSessionHeader, SessionHeader

TESTDATA = Path(__file__).resolve().parents[1].parent / "shared" / "testdata"
RGBD = TESTDATA / "rgbd"
needs_data = pytest.mark.skipif(not RGBD.is_dir(), reason=f"shared RGB-D test data not found at {RGBD}")
SR305 = Intrinsics(476.007, 476.007, 313.683, 242.755, 640, 480)


def _cli(argv: list[str]) -> int:
    from vrmi.cli import main

    return main(argv)


@needs_data
def test_real_hand_depth_gives_a_hand_sized_mesh():
    seq = open_recording(RGBD / "sr305_hand_depth_ondris" / "20210326-231615", intrinsics=SR305, unit="sr305")
    assert len(seq) == 11
    frame = seq.frame(0)
    for method in ("realtime", "poisson", "ball-pivoting"):
        r = reconstruct_frame(frame, ReconstructParams(method=method))
        ext = r.mesh.vertices.max(0) - r.mesh.vertices.min(0)
        # The nearest 15 cm slab is the raised hand and forearm: tens of cm, not the room.
        assert 0.05 < ext[0] < 0.4 and 0.1 < ext[1] < 0.5 and ext[2] < 0.2, (method, ext)
        assert 0.5 < np.median(r.mesh.vertices[:, 2]) < 0.7
        assert len(r.data) <= 150_000


@needs_data
def test_redwood_layout_reads_the_open3d_frames():
    seq = open_recording(RGBD / "open3d_testdata" / "RGBD",
                         intrinsics=load_intrinsics(RGBD / "open3d_testdata" / "camera_primesense.json"))
    assert seq.layout == "redwood" and len(seq) == 5 and seq.unit_m == 0.001
    f = seq.frame(0)
    assert f.color is not None and f.color.shape == (480, 640, 3)
    assert 0.9 < np.median(f.depth[f.depth > 0]) < 2.8  # mm read as metres: a room a few metres deep
    r = reconstruct_frame(f)
    assert r.mesh.colors is not None and r.seconds < 0.2


@needs_data
def test_pcl_folder_finds_pairs_and_its_camera_file():
    seq = open_recording(RGBD / "pcl_grabber_sequences")
    assert seq.layout == "folder" and len(seq) == 3  # .png and .tiff copies count once
    assert seq.intrinsics.fx == 525 and seq.unit_m == pytest.approx(0.001)
    assert all(item.color is not None for item in seq.items)


@needs_data
def test_cli_writes_a_session_and_export_reads_it(tmp_path, capsys):
    out = tmp_path / "hand.vrmi"
    cam = tmp_path / "sr305.json"
    cam.write_text('{"fx": 476.007, "fy": 476.007, "cx": 313.683, "cy": 242.755, '
                   '"width": 640, "height": 480}')
    rc = _cli(["reconstruct", str(RGBD / "sr305_hand_depth_ondris" / "20210326-230536"), "-o", str(out),
               "--intrinsics", str(cam), "--depth-unit", "sr305", "--frames", "4"])
    assert rc == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "4 meshes" in text and "frames/s" in text
    meshes = read_meshes(out)
    assert len(meshes) == 4 and meshes[0][1]["format"] == "draco"
    assert [m[1]["frame"] for m in meshes] == [0, 1, 2, 3]
    plys = export_meshes(out, tmp_path / "ply")
    assert [p.name for p in plys] == [f"frame_0000{i}.ply" for i in range(4)]
    import trimesh

    first = trimesh.load(plys[0], process=False)
    assert len(first.faces) == meshes[0][2].num_faces
    glb = export_meshes(out, tmp_path / "hand.glb")[0]
    assert len(trimesh.load(glb).geometry) == 4


@needs_data
def test_cli_bad_input_leaves_nothing(tmp_path, capsys):
    out = tmp_path / "none.vrmi"
    rc = _cli(["reconstruct", str(RGBD / "sr305_hand_depth_ondris" / "20210326-230536"), "-o", str(out),
               "--depth-unit", "sr305"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("vrmi reconstruct: error:") and "missing camera intrinsics" in err
    # Every frame all background (depth range in front of the hand): error, no file, no .partial.
    rc = _cli(["reconstruct", str(RGBD / "pcl_grabber_sequences"), "-o", str(out),
               "--depth-range", "0.1", "0.2"])
    assert rc == 2 and "no frame gave a surface" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_session_round_trip_without_data(tmp_path):
    """Storage alone, on a synthetic frame, so it is covered where the shared data is absent."""
    from vrmi.reconstruct.synthetic import posed_hand, render_depth

    frames = [render_depth(posed_hand(curl=c), index=i).frame for i, c in enumerate((0.0, 0.5))]

    class Frames(list):
        name = "synthetic"
        fps = 30.0

    report = reconstruct(Frames(frames), tmp_path / "s.vrmi")
    assert report.meshed == 2 and report.summary()["bytes_per_frame_mean"] > 1000
    meshes = read_meshes(tmp_path / "s.vrmi")
    assert [round(t, 4) for t, _, _ in meshes] == [0.0, round(1 / 30, 4)]
    assert meshes[1][2].num_faces == report.faces[1]
    with pytest.raises(VrmiError, match="not empty"):
        (tmp_path / "full").mkdir()
        (tmp_path / "full" / "x").write_text("x")
        export_meshes(tmp_path / "s.vrmi", tmp_path / "full")


def _ball() -> tuple[Mesh, bytes]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.04)
    mesh = Mesh((sphere.vertices + [0, 0, 0.4]).astype(np.float32), sphere.faces.astype(np.int32), None)
    return mesh, encode_mesh(mesh)


def test_mesh_only_session_refuses_hand_exports(tmp_path, capsys):
    """A reconstruction session has a mesh-only header: no hand model is loaded to write it, and
    the commands that need a hand say so in one line (exit status 2)."""
    from vrmi.recording import open_session

    mesh, data = _ball()
    scan = str(tmp_path / "scan.mcap")
    writer = MeshSessionWriter(scan, SR305, 10.0, method="realtime")
    writer.write(FrameResult(0, 0.0, mesh, data, 0.01, mesh.num_vertices))
    writer.close()
    assert open_session(scan).header == MeshSessionHeader(SR305, 10.0)
    for fmt in ("glb", "json"):
        rc = _cli(["export", scan, "--format", fmt, "-o", str(tmp_path / f"x.{fmt}")])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1, err
        assert err.startswith("vrmi export: error: ") and "a mesh-only session" in err
    assert _cli(["export", scan, "--format", "meshes", "-o", str(tmp_path / "m.glb")]) == 0


def test_mesh_session_of_format_1_0_still_reads(tmp_path):
    """Before format 1.1, vrmi reconstruct wrote a hand header (zero shape, no poses) beside its
    meshes: such a file reads as it did, as a hand header with no frames, and its meshes export."""
    import json

    from mcap.writer import Writer

    from vrmi.recording import codec, open_session

    mesh, data = _ball()
    hand = SessionHeader("anny", "right", np.zeros(10), 1.0, "model-average", ("root", "wrist"),
                         np.array([-1, 0]), SR305, 10.0)
    header = codec.header_to_json(hand) | {"format": "vrmi.session/1"}
    del header["kind"]
    meta = {"format": "draco", "frame": 0, "vertices": mesh.num_vertices, "faces": mesh.num_faces,
            "method": "realtime", "seconds": 0.01}
    path = tmp_path / "old.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        channels = {}
        for topic, schema in ((codec.HEADER_TOPIC, codec.HEADER_SCHEMA),
                              (codec.POSE_TOPIC, codec.POSE_SCHEMA),
                              (codec.SUMMARY_TOPIC, codec.SUMMARY_SCHEMA),
                              (MESH_CHANNEL, codec.blob_schema("vrmi.Blob"))):
            schema_id = w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            channels[topic] = w.register_channel(topic, "json", schema_id)
        for topic, message in ((codec.HEADER_TOPIC, header),
                               (MESH_CHANNEL, codec.blob_to_json(0.0, data, meta)),
                               (codec.SUMMARY_TOPIC, {"meshed": 1})):
            w.add_message(channels[topic], log_time=0, publish_time=0, data=codec.dumps(message))
        w.finish()
    s = open_session(path)
    assert len(s) == 0 and s.hand_header().side == "right" and s.summary == {"meshed": 1}
    (t, got_meta, got), = read_meshes(path)
    assert (t, got_meta) == (0.0, meta) and got.num_faces == mesh.num_faces
    assert len(export_meshes(path, tmp_path / "ply")) == 1
