"""A session's files for other tools and for people: the animated hand as GLB, per-frame
keypoints as JSON, a reconstruction's meshes, and the fit drawn over the input frames."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from vrmi.capture import open_source
from vrmi.errors import VrmiError
from vrmi.export import write_frames_json, write_glb
from vrmi.files import write_atomic
from vrmi.hand import HandShape, load_hand_model
from vrmi.recording import open_session
from vrmi.render.overlay import contact_sheet, draw_hand, label, write_video
from vrmi.texture.formats import TEXTURE

SHEET_FRAMES = 8  # frames on a contact sheet, evenly spread


def export_session(session: str | Path, output: str | Path, fmt: str = "glb",
                   mano_path: str | None = None) -> tuple[int, int]:
    """The session at path written to output as fmt: "glb" (the skinned, textured hand
    animated over its tracked frames), "json" (per-frame keypoints) or "meshes" (a
    reconstruction's per-frame meshes, as PLY files or one GLB) -> (tracked frames,
    frames); (0, 0) for meshes. Raises VrmiError when a GLB would have no frame to animate."""
    if fmt == "meshes":
        from vrmi.reconstruct import export_meshes  # Open3D: only when asked for

        export_meshes(session, output)
        return 0, 0
    s = open_session(session)
    h = s.hand_header()
    model = load_hand_model(h.side, mano_path)
    shape = HandShape(h.betas, h.scale)
    ok = s.tracked
    if fmt == "json":
        write_frames_json(output, model, shape, h.intrinsics, s.times, ok, s.quats, s.translations)
    else:
        if not ok.any():
            raise VrmiError(f"{session}: no tracked frame to animate")
        textures = s.blobs(TEXTURE)
        write_glb(output, model, shape, s.times[ok], s.quats[ok], s.translations[ok],
                  texture_png=textures[-1][2] if textures else None)
    return int(np.sum(ok)), len(s)


def write_overlay(session: str | Path, source: str, video: str | Path | None = None,
                  sheet: str | Path | None = None, mano_path: str | None = None) -> None:
    """The session's fitted hand drawn over the frames it was fitted to (source: the video
    or images it was made from), as a video and/or a contact sheet of SHEET_FRAMES frames."""
    if not (video or sheet):
        raise VrmiError("overlay: give --video and/or --sheet")
    s = open_session(session)
    h = s.hand_header()
    model = load_hand_model(h.side, mano_path)
    rest = model.rest(HandShape(h.betas, h.scale))
    frames = open_source(source)
    picks = set(np.linspace(0, len(s) - 1, SHEET_FRAMES).astype(int).tolist())
    picked: list[np.ndarray] = []

    def drawn() -> Iterator[np.ndarray]:
        for frame in frames:
            if frame.index >= len(s):
                break
            f = s.frame(frame.index)
            img = (draw_hand(frame.image, model, rest, f.quats, f.translation, h.intrinsics.K)
                   if f.quats is not None and f.translation is not None else frame.image.copy())
            label(img, f"{f.time_s:5.2f} s  " + ("tracked" if f.tracked else "lost"))
            if frame.index in picks:
                picked.append(img)
            yield img

    if video:
        write_video(video, drawn(), frames.fps or 10.0)
    else:
        for _ in drawn():
            pass
    if sheet:
        write_atomic(sheet, cv2.imencode(".png", contact_sheet(picked))[1].tobytes())
