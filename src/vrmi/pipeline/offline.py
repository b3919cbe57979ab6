"""The offline job: a recording in, a session out. The pose pass (vrmi.pose.track), the
poses refined on the hand's silhouette, the skin texture fused from the video's key
frames, the session written with a report of the run.

The refinement is Python and per frame: `workers` processes (started with the job, so that
their imports overlap the pose pass) refine the frames side by side. The key frames'
partial textures are encoded on threads (OpenCV lets go of the interpreter's lock) while
the fused texture is computed."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vrmi.capture import load_intrinsics, open_source
from vrmi.errors import VrmiError
from vrmi.files import write_atomic
from vrmi.hand import check_hand_length_mm
from vrmi.hand.mano import load_mano
from vrmi.measure.angles import angle_frames
from vrmi.pipeline.threads import one_thread_each
from vrmi.pose import Track, TrackOptions, track
from vrmi.pose.refine import refine_track
from vrmi.pose.smoothing import OneEuroSettings
from vrmi.pose.temporal import TemporalWeights
from vrmi.recording import SessionWriter, check_writable, partial_path
from vrmi.records import AngleFrame, PoseFrame
from vrmi.streaming.wire import encode_pose, wire_pose
from vrmi.texture import FusionOptions, KeyFrameChooser, TextureFuser
from vrmi.texture.formats import compact_jpeg, keyframe_blob, write_session_blobs

ProgressCallback = Callable[[str, int, int | None], None]  # (stage, done, total or None)

# The session's texture channels: texture, confidence, meta, and the key frames'
# partials as session blobs (formats.keyframe_blob).
Texture = tuple[np.ndarray, np.ndarray, dict, list[tuple[float, bytes, dict]]]


@dataclass(frozen=True)
class ProcessOptions:
    output: str | Path  # the session file to write (.mcap)
    intrinsics: str | None = None  # camera intrinsics JSON; else a 60 degree field of view
    hand_length_mm: float | None = None  # wrist to middle fingertip; else the model's average
    mano_path: str | None = None  # the user's own MANO model instead of Anny
    mirrored: bool = False  # selfie-mirrored input
    keep_video: bool = False  # store the frames (JPEG) in the session
    smoothing: OneEuroSettings | None = field(default_factory=OneEuroSettings)  # None: off
    texture: bool = True  # fuse the skin texture from the video
    texture_size: int = 1024  # texels, square
    refine: bool = True  # refine the poses on the silhouette (for the texture: off without it)
    temporal: bool = True  # fit the poses jointly over the whole recording (False: per frame)
    report: str | Path | None = None  # also write the report here as JSON
    workers: int = 2  # processes refining frames side by side; 0: all in this process
    hands: int = 2  # the most hands tracked (1 or 2); a second is stored, neither refined nor textured


@dataclass(frozen=True)
class ProcessResult:
    output: Path  # the session written
    track: Track  # the poses as stored (refined)
    report: dict  # the run's figures, as stored in the session's summary


def _silent(stage: str, done: int, total: int | None = None) -> None:
    """A progress callback that shows nothing."""


def process_recording(source: str, options: ProcessOptions,
                      progress: ProgressCallback = _silent) -> ProcessResult:
    """Track a video file, image folder, single image or webcam index (source) and write
    its session to options.output: the session whole, or nothing. Raises VrmiError for
    bad input (checked before the tracking where it can be)."""
    check_writable(options.output)
    if options.mano_path:
        # A bad model file should fail now, not after the whole video is tracked.
        load_mano(options.mano_path, "left" if "LEFT" in str(options.mano_path).upper() else "right")
    check_hand_length_mm(options.hand_length_mm)
    if options.workers < 0:
        raise VrmiError(f"workers: {options.workers} (0 or more processes)")
    start = time.perf_counter()
    frames = open_source(source)
    intr = (load_intrinsics(options.intrinsics, frames.width, frames.height)
            if options.intrinsics else None)
    refining = options.refine and options.texture and not str(source).isdigit()
    with _refiners(options.workers if refining else 0) as pool:
        t = track(frames, TrackOptions(
            hand_length_mm=options.hand_length_mm, intrinsics=intr, mano_path=options.mano_path,
            mirrored=options.mirrored, keep_video=options.keep_video, smoothing=options.smoothing,
            temporal=TemporalWeights() if options.temporal else None, hands=options.hands,
        ), progress)
        started = time.perf_counter()
        refined, keys = 0, None
        if refining:  # it is there for the texture to agree with
            poses, refined, keys = refine_frames(t, source, progress, pool)
            t = dataclasses.replace(t, frames=poses)
    seconds_refine = time.perf_counter() - started
    started = time.perf_counter()
    texture = fuse_texture(t, source, options.texture_size, progress, keys) if options.texture else None
    seconds_texture = time.perf_counter() - started
    report = {
        **track_report(t),
        # The refinement and texture passes run after the pose pass: their costs on their own.
        "frames_refined": refined,  # refinements kept (they raised the silhouette overlap)
        "refine_seconds": seconds_refine,
        "refine_workers": options.workers if refining else 0,
        "texture_seconds": seconds_texture if texture else None,  # partials encoded included
        "texture_coverage": texture[2]["coverage"] if texture else None,
    }
    angles = angle_frames(t.model, t.articulation, t.shape, t.frames)
    started = time.perf_counter()
    # The figures of the writing itself are known only after it: the report file has them.
    write_session(options.output, t, texture, report, angles)
    report = {**report, "write_seconds": time.perf_counter() - started,
              "seconds": time.perf_counter() - start}
    if options.report:
        write_atomic(options.report, (json.dumps(report, indent=2) + "\n").encode())
    return ProcessResult(Path(options.output), t, report)


@contextlib.contextmanager
def _refiners(workers: int) -> Iterator[Executor | None]:
    """A pool of `workers` refining processes (None for 0), started now: a spawned process
    takes a second or two to import what it needs, which then overlaps the pose pass."""
    if workers == 0:
        yield None
        return
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_refiner_ready)
    try:
        with one_thread_each():
            for _ in range(workers):
                pool.submit(_refiner_ready)  # each starts a worker, which imports the refinement
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _refiner_ready() -> None:
    """A refining process's start: the refinement imported, OpenCV on one thread (the
    processes are the parallelism)."""
    import cv2

    import vrmi.pose.refine  # noqa: F401

    cv2.setNumThreads(1)


def track_report(t: Track) -> dict:
    """The pose pass's figures for the report."""
    return {
        "frames": len(t.frames),
        "frames_tracked": sum(f.tracked for f in t.frames),
        "fps": t.fps,
        "pose_seconds": t.seconds,
        "detect_seconds": t.seconds_detect,
        "fps_detector_only": len(t.frames) / t.seconds_detect,
        "pose_bytes_per_frame": pose_bytes_per_frame(t),
        "reprojection_px_mean": float(np.nanmean(t.reprojection_px)),
        "hand": t.header.side,
        "scale_source": t.header.scale_source,
        "hand_length_mm": 1000 * t.model.hand_length(t.shape),
        "intrinsics_source": t.header.intrinsics.source,
        # The other hand, when two were seen (pose/hands.py), else None.
        "second_hand": None if t.second is None else {
            "hand": t.second.header.side,
            "frames_tracked": sum(f.tracked for f in t.second.frames),
            "reprojection_px_mean": float(np.nanmean(t.second.reprojection_px)),
            "hand_length_mm": 1000 * t.second.model.hand_length(t.second.shape)},
    }


def write_session(path: str | Path, t: Track, texture: Texture | None, report: dict,
                  angles: Sequence[AngleFrame] = ()) -> None:
    """The track's poses (each with its angles, docs/measures.md), video frames (when kept),
    texture channels and report as a session at path; on any failure it raises, nothing is
    left there, not even the .partial (killed, the process leaves the .partial, readable as
    far as it got: docs/session.md)."""
    try:
        with SessionWriter(path, t.header, second=t.second.header if t.second else None) as w:
            _write_hand(w, t.frames, angles)
            if t.second is not None:  # the other hand: its poses (not refined) and angles
                o = t.second
                _write_hand(w, o.frames, angle_frames(o.model, o.articulation, o.shape, o.frames), 1)
            for f, jpeg in zip(t.frames, t.video_jpegs):
                w.write_blob("/vrmi/video", f.time_s, jpeg, {"index": f.index, "format": "jpeg"})
            if texture:
                write_session_blobs(w, *texture, t.frames[-1].time_s)
            w.write_summary({"report": report, "created_unix": time.time()})
    except BaseException:
        # Even a writer that failed to start may have made its .partial; an error removing
        # it (its folder is a file, say) must not hide the one that stopped the writer.
        with contextlib.suppress(OSError):
            partial_path(path).unlink(missing_ok=True)
        raise


def _write_hand(w: SessionWriter, frames: Sequence[PoseFrame], angles: Sequence[AngleFrame],
                hand: int = 0) -> None:
    """One hand's poses, each followed by its angles where it has them."""
    by_index = {a.index: a for a in angles}
    for f in frames:
        w.write_pose(f, hand)
        if f.index in by_index:
            w.write_angles(by_index[f.index], hand)


def pose_bytes_per_frame(t: Track) -> int:
    """Size of one encoded pose frame as the live stream sends it."""
    frame = next(f for f in t.frames if f.tracked)
    return len(encode_pose(wire_pose(frame, t.articulation.moving_joints, frame.index,
                                     int(frame.time_s * 1e6))))


def refine_frames(t: Track, source: str, progress: ProgressCallback = _silent,
                  pool: Executor | None = None
                  ) -> tuple[list[PoseFrame], int, dict[int, float] | None]:
    """The track's poses refined on the hand's silhouette (the video re-read), how many
    frames were refined, and the texture's key frames ({frame index: relative sharpness},
    for fuse_texture); as they are, 0 and None for a live source that cannot be re-read.
    Besides every 6th frame, the key frames are refined; by pool's processes when given
    (refine_track), with the same result."""
    # The skin is registered on the key frames (on the sample: +0.6 dB of texture PSNR).
    if str(source).isdigit():
        return t.frames, 0, None
    images = (frame.image for frame in open_source(source))
    intr = t.header.intrinsics
    rest = t.model.rest(t.shape)
    chooser = KeyFrameChooser(t.model, rest, intr.K, intr.width, intr.height, FusionOptions())
    try:
        frames, refined = refine_track(
            t.model, rest, intr.K, images, t.frames, t.articulation.moving_joints,
            progress=lambda done, total: progress("refine", done, total), also=chooser.pick,
            pool=pool)
        return frames, refined, chooser.chosen
    except VrmiError as e:
        raise VrmiError(f"{source}: {e}") from None


def fuse_texture(t: Track, source: str, size: int, progress: ProgressCallback = _silent,
                 keys: dict[int, float] | None = None) -> Texture | None:
    """The skin texture fused over the tracked frames of a recording (re-read from its
    file: the pose pass keeps no decoded frames), as the session's texture channels hold
    it, or None for a live source that cannot be re-read. keys: the key frames chosen
    while refining (refine_frames), fused as they are; else the fuser chooses its own."""
    if str(source).isdigit():
        return None
    intr = t.header.intrinsics
    fuser = TextureFuser(t.model, t.model.rest(t.shape), intr.K, intr.width, intr.height,
                         options=FusionOptions(size=size))
    for frame, f in zip(open_source(source), t.frames):
        if f.quats is not None and f.translation is not None:  # tracked
            if keys is None:
                fuser.add(frame.image, f.quats, f.translation, f.time_s)
            elif f.index in keys:
                fuser.add_key(frame.image, f.quats, f.translation, f.time_s, keys[f.index])
        progress("texture", frame.index + 1, len(t.frames))
    fuser.close()
    # The partials (each T x T image made in its task: 4 MiB at 1024^2, two at a time) are
    # encoded on two threads while the fused texture is computed here; the encoder lets go of
    # the interpreter's lock, and the light they are delit with is the same (Lighting.refit).
    with ThreadPoolExecutor(2, thread_name_prefix="vrmi-partials") as pool:
        partials = [pool.submit(lambda i, k: keyframe_blob(k.time_s, k.image(fuser.atlas), {
            "index": i, "source": "video", "sharpness": k.sharpness}), i, k)
            for i, k in enumerate(fuser.keyframes())]
        tex = fuser.texture()
        meta = {"method": "video", "coverage": fuser.coverage(),
                "jpeg_bytes": len(compact_jpeg(tex)[0])}
        return tex, fuser.confidence(), meta, [p.result() for p in partials]
