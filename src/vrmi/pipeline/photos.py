"""The two-photo job: a photo of the palm and one of the back in, the complete skin
texture out, into a session (a new one, or an existing one with the texture added) or a
folder of image files."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from vrmi.capture import load_intrinsics
from vrmi.errors import VrmiError
from vrmi.hand import check_hand_length_mm
from vrmi.hand.articulation import build_articulation
from vrmi.recording import SessionWriter, check_writable, open_session
from vrmi.records import PoseFrame, SessionHeader
from vrmi.texture import formats
from vrmi.texture.photos import PhotoTexture, load_photo, texture_from_photos


@dataclass(frozen=True)
class PhotoOptions:
    output: str | Path  # a session (.mcap; an existing one gets the texture added) or a folder
    size: int = 1024  # texture resolution, square
    intrinsics: str | None = None  # camera intrinsics JSON for both photos; else 60 degrees
    hand_length_mm: float | None = None  # wrist to middle fingertip
    mano_path: str | None = None  # the user's own MANO model instead of Anny
    refine: bool = True  # refine the fit on the hand's silhouette


@dataclass(frozen=True)
class PhotoResult:
    output: Path  # the session or folder written
    texture: PhotoTexture
    meta: dict  # what the texture channel's metadata (or texture.json) holds
    jpeg: bytes  # the texture as a compact JPEG


def texture_job(palm: str, back: str, options: PhotoOptions) -> PhotoResult:
    """Fit the hand to both photos, fuse their texture and write it to options.output.
    Raises VrmiError for bad input, checked before the fit where it can be."""
    if not 64 <= options.size <= 8192:
        raise VrmiError(f"--size {options.size}: must be 64 to 8192 texels")
    check_hand_length_mm(options.hand_length_mm)
    out = Path(options.output)
    session = out.suffix.lower() == ".mcap"
    if session:
        check_writable(out)
        if out.exists():  # refuse before the fit, not after it (checked again when writing)
            check_model(out, open_session(out).hand_header().hand_model,
                        "mano" if options.mano_path else "anny")
    images = load_photo(palm), load_photo(back)
    intr = None
    if options.intrinsics:
        intr = tuple(load_intrinsics(options.intrinsics, i.shape[1], i.shape[0]) for i in images)
    result = texture_from_photos(*images, (palm, back), intr, options.hand_length_mm,
                                 options.size, options.mano_path, refine=options.refine)
    jpeg, jpeg_quality = formats.compact_jpeg(result.texture)
    meta = {"method": "two-photos", "photos": [palm, back],
            "coverage": result.coverage, "seconds": result.seconds, "side": result.model.side,
            "hand_length_mm": 1000 * result.model.hand_length(result.shape),
            "jpeg_bytes": len(jpeg)}
    if session:
        write_photo_session(out, result, meta)
    else:
        formats.write_folder(out, result.texture, result.confidence, meta, (jpeg, jpeg_quality))
    return PhotoResult(out, result, meta, jpeg)


def check_model(path: Path, session_model: str, model: str) -> None:
    """A texture is in its hand model's UV layout: refuse to add it to another model's session."""
    if session_model != model:
        hint = " (give its --mano pkl)" if session_model == "mano" else \
            " (leave out --mano)" if session_model == "anny" else ""
        raise VrmiError(f"{path}: session made with the {session_model} hand model, the texture "
                        f"would be in {model}'s UV layout{hint}")


def write_photo_session(path: Path, result: PhotoTexture, meta: dict) -> None:
    """A new session holding the two photos' poses and the texture channels, or an existing
    session rewritten with them added (SessionWriter renames into place: never half-done)."""
    keys = [formats.keyframe_blob(float(i), img, {"index": i, "source": name})
            for i, (img, name) in enumerate(zip(result.keyframes, meta["photos"]))]
    if path.exists():
        _add_to_session(path, result, meta, keys)
        return
    art = build_articulation(result.model)
    with SessionWriter(path, _header(result)) as w:
        for i, p in enumerate(result.params):
            w.write_pose(PoseFrame(i, float(i), True, 1.0, art.quats(p), p[3:6].copy()))
        formats.write_session_blobs(w, result.texture, result.confidence, meta, keys, 1.0)
        w.write_summary({"texture": meta, "created_unix": time.time()})


def _add_to_session(path: Path, result: PhotoTexture, meta: dict, keys: list) -> None:
    """The session at path rewritten with the photos' texture channels instead of its own."""
    s = open_session(path)
    h = s.hand_header()
    check_model(path, h.hand_model, result.model.name)
    if h.side != result.model.side:
        raise VrmiError(f"{path}: holds a {h.side} hand, the photos a "
                        f"{result.model.side} one")
    channels = [c for c in s.blob_channels if c not in
                (formats.TEXTURE, formats.CONFIDENCE, formats.KEYFRAME)]
    blobs = {c: s.blobs(c) for c in channels}
    t_end = float(s.times[-1]) if len(s) else 0.0
    with SessionWriter(path, h) as w:
        for f in s.frames:
            w.write_pose(f)
        for c in channels:
            for t, m, data in blobs[c]:
                w.write_blob(c, t, data, m)
        # Photos are not frames of this recording: their partials sit at its end.
        formats.write_session_blobs(w, result.texture, result.confidence, meta,
                                    [(t_end, data, m) for _, data, m in keys], t_end)
        if s.summary is not None:
            w.write_summary({**s.summary, "texture": meta})


def _header(result: PhotoTexture) -> SessionHeader:
    m = result.model
    return SessionHeader(hand_model=m.name, side=m.side, betas=result.shape.betas,
                         scale=result.shape.scale, scale_source="model-average",
                         joint_names=m.joint_names, parents=m.parents,
                         intrinsics=result.intrinsics[0], source_fps=0.0)
