"""One processing job's work: a video file in, a session file out, or the reason it failed.

Plain data in and out and nothing of the clinic's records (no database, no object store), so
the same function runs in a process of the server's own pool and on a Dask worker on another
machine. The offline pipeline (`pipeline.offline.process_recording`) does the work; around
it, the checks it lacks (too short, too long, too dark, the hand seen too rarely, the wrong
hand), each failure a code of REASONS and a sentence for the patient and the clinician alike.
"""

from __future__ import annotations

import logging
import math
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vrmi.errors import VrmiError

MIN_SECONDS = 1.0
MAX_SECONDS = 600.0  # ten minutes: the guided capture takes one or two
DARK_LUMA = 40  # mean grey level (0-255) of the frames; the patient's page warns below it too
MIN_HAND_FRACTION = 0.3  # frames with the hand found, of all
SIDES = ("left", "right")
SESSION = "session.mcap"
VIDEO = "video"  # no suffix: the upload is read as a video whatever it claims to be
TOPIC = "vrmi-job-progress"  # the Dask event topic a worker's progress goes by

log = logging.getLogger("vrmi.jobs")

# Codes and their sentences: shown to the patient (their page) and the clinician (the visit).
REASONS = {
    "not_video": "The file is not a video the clinic's server can read (it reads WebM with "
                 "VP8 or VP9, and MP4 with H.264). Please record again.",
    "too_short": "The recording is too short ({seconds:.1f} s; at least {minimum:.0f} s is "
                 "needed). Please record again and follow all the steps.",
    "too_long": "The recording is too long ({seconds:.0f} s; at most {maximum:.0f} s). "
                "Please record again; the guided steps take a minute or two.",
    "too_dark": "The recording is too dark to see the hand. Please record again in a brighter "
                "place, with the light in front of you.",
    "no_hand": "No hand could be seen in the recording. Please record again with your whole "
               "hand in view of the camera.",
    "hand_rarely_seen": "The hand was seen in only {percent:.0f}% of the recording. Please "
                        "record again and keep your whole hand in view of the camera.",
    "wrong_hand": "The recording shows the {found} hand, but the clinic asked for the {wanted} "
                  "hand. Please record again with your {wanted} hand.",
    "damaged": "The uploaded recording is damaged in the clinic's storage; the clinic's "
               "administrator has been told. Please record again.",
    "visit_closed": "The visit was closed before the recording was processed.",
    "crashed": "Processing stopped unexpectedly {attempts} times. The recording is kept; the "
               "clinic will look at it.",
    "failed": "The clinic's server could not process the recording ({cause}). The recording "
              "is kept; the clinic can have it processed again.",
}


def reason_text(code: str, **values: Any) -> str:
    return REASONS[code].format(**values)


class JobFailed(VrmiError):
    """The job cannot succeed with this video: code is a key of REASONS."""

    def __init__(self, code: str, **values: Any) -> None:
        super().__init__(reason_text(code, **values))
        self.code = code


@dataclass(frozen=True)
class JobOptions:
    """What the run needs besides the video."""

    hand_length_mm: float | None = None  # wrist to middle fingertip; else the model's average
    side: str | None = None  # the hand the clinic asked for; None: either
    mirrored: bool = False  # the video is selfie-mirrored
    texture: bool = True  # fuse the skin texture (and refine the poses for it)
    texture_size: int = 1024

    @classmethod
    def from_dict(cls, values: dict[str, Any] | None) -> JobOptions:
        """Checked, one clear error naming the option; unknown keys refused."""
        values = dict(values or {})
        unknown = sorted(set(values) - set(cls.__dataclass_fields__))
        if unknown:
            raise VrmiError(f"job options: unknown {', '.join(unknown)}")
        o = cls(**values)
        length = o.hand_length_mm
        if length is not None and (isinstance(length, bool) or not isinstance(length, int | float)):
            raise VrmiError(f"job option hand_length_mm {length!r}: a number of millimetres")
        if length is not None:
            from vrmi.hand import check_hand_length_mm

            check_hand_length_mm(float(length))
        if o.side is not None and o.side not in SIDES:
            raise VrmiError(f"job option side {o.side!r}: left, right or none")
        for name in ("mirrored", "texture"):
            if not isinstance(getattr(o, name), bool):
                raise VrmiError(f"job option {name} {getattr(o, name)!r}: true or false")
        if isinstance(o.texture_size, bool) or o.texture_size not in (256, 512, 1024, 2048):
            raise VrmiError(f"job option texture_size {o.texture_size!r}: 256, 512, 1024 or 2048")
        return o

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class VideoFacts:
    frames: int
    fps: float
    duration_s: float
    luma: float  # the median of the frames' mean grey levels


def inspect_video(path: Path) -> VideoFacts:
    """Decode the whole video once (a browser's WebM often declares no frame count):
    frames, duration, brightness. JobFailed not_video, too_short, too_long, too_dark."""
    cap = cv2.VideoCapture(str(path))
    try:
        fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
        fps = fps if 1 <= fps <= 240 else 30.0
        frames, lumas = 0, []
        while frames <= MAX_SECONDS * fps:
            ok, image = cap.read()
            if not ok or image is None:
                break
            if frames % 5 == 0:  # brightness from every 5th frame, at a quarter of its size
                small = cv2.resize(image, (max(1, image.shape[1] // 4), max(1, image.shape[0] // 4)))
                lumas.append(float(cv2.cvtColor(small, cv2.COLOR_BGR2GRAY).mean()))
            frames += 1
    finally:
        cap.release()
    if frames == 0:
        raise JobFailed("not_video")
    seconds = frames / fps
    if seconds > MAX_SECONDS:
        raise JobFailed("too_long", seconds=seconds, maximum=MAX_SECONDS)
    if seconds < MIN_SECONDS:
        raise JobFailed("too_short", seconds=seconds, minimum=MIN_SECONDS)
    luma = float(np.median(lumas))
    if luma < DARK_LUMA:
        raise JobFailed("too_dark")
    return VideoFacts(frames, fps, seconds, luma)


# Each stage's share of a run's time (the 2 s sample on this machine's CPU: the detector
# about 1 s, refinement and texture about 9 s each with the texture on).
_WEIGHTS = {"check": 2.0, "detect": 8.0, "fit": 1.0, "refine": 44.0, "texture": 44.0}
_DONE = 0.99  # what the worker reaches; storing the session is the server's last step


class Progress:
    """The pipeline's (stage, done, total) as one fraction 0-1 of the whole run, rising only,
    handed to sink when it has moved by a percent (and at the end)."""

    def __init__(self, options: JobOptions, sink: Callable[[float], None]) -> None:
        stages = ["check", "detect", "fit"] + (["refine", "texture"] if options.texture else [])
        total = sum(_WEIGHTS[s] for s in stages)
        self._start, at = {}, 0.0
        for s in stages:
            self._start[s] = at / total
            at += _WEIGHTS[s]
        self._share = {s: _WEIGHTS[s] / total for s in stages}
        self.frames: int | None = None  # the video's, for a stage that knows no total
        self.fraction, self._sent = 0.0, -1.0
        self._sink = sink

    def __call__(self, stage: str, done: int, total: int | None = None) -> None:
        if stage not in self._start:
            return
        total = total or self.frames
        part = min(1.0, done / total) if total else 0.0
        self.set(self._start[stage] + self._share[stage] * part)

    def finished(self, stage: str) -> None:
        self.set(self._start[stage] + self._share[stage])

    def set(self, fraction: float) -> None:
        self.fraction = max(self.fraction, min(_DONE, fraction))
        if self.fraction - self._sent >= 0.01 or self.fraction >= _DONE > self._sent:
            self._sent = self.fraction
            self._sink(round(self.fraction, 4))


def _plain(e: VrmiError, video: Path) -> JobFailed:
    """The pipeline's VrmiError as a reason: its messages name the file, here a temporary one."""
    text = str(e)
    if "no hand found" in text:  # pose.sequence.track's, when no frame shows a hand
        return JobFailed("no_hand")
    if "OpenCV can read" in text:
        return JobFailed("not_video")
    return JobFailed("failed", cause=text.replace(str(video), "the recording").strip())


def process_video(video: Path, workdir: Path, options: dict[str, Any],
                  sink: Callable[[float], None]) -> dict[str, Any]:
    """Run one job on the video file; the session goes to workdir/SESSION. -> the outcome:
    {"ok": True, "session": path, "duration_s", "report", "blobs", "stream"} or {"ok": False, "reason": code,
    "error": sentence}. sink: the progress fraction, called as it moves."""
    from vrmi.pipeline.offline import ProcessOptions, process_recording

    started = time.perf_counter()
    try:
        o = JobOptions.from_dict(options)
        progress = Progress(o, sink)
        facts = inspect_video(video)
        progress.frames = facts.frames
        progress.finished("check")
        try:
            result = process_recording(str(video), ProcessOptions(
                output=workdir / SESSION, hand_length_mm=o.hand_length_mm, mirrored=o.mirrored,
                texture=o.texture, texture_size=o.texture_size, refine=o.texture,
                workers=0), progress)  # the job pool is the parallelism: no processes of its own
        except VrmiError as e:
            raise _plain(e, video) from None
        report = result.report
        seen = report["frames_tracked"] / max(1, report["frames"])
        if seen < MIN_HAND_FRACTION:
            raise JobFailed("hand_rarely_seen", percent=100 * seen)
        if o.side is not None and report["hand"] != o.side:
            raise JobFailed("wrong_hand", found=report["hand"], wanted=o.side)
    except JobFailed as e:
        (workdir / SESSION).unlink(missing_ok=True)
        return {"ok": False, "reason": e.code, "error": str(e)}
    except VrmiError as e:  # a bad option: the server's, not the patient's
        return {"ok": False, "reason": "failed", "error": reason_text("failed", cause=str(e))}
    progress.set(_DONE)
    return {"ok": True, "session": str(workdir / SESSION), "duration_s": facts.duration_s,
            "seconds": time.perf_counter() - started, "report": _finite(report),
            **page_blobs(workdir / SESSION)}


def page_blobs(session: Path) -> dict[str, Any]:
    """The session as the doctor's page loads it (pipeline.upload's blobs: the hand model,
    poses, texture, key frames) and the stream's joints they are bound with, made here in the
    job's process so the server loads no hand model for it."""
    from vrmi.pipeline.upload import prepare_upload

    upload = prepare_upload(session)
    return {"blobs": upload.blobs, "stream": upload.stream}


def _finite(report: dict[str, Any]) -> dict[str, Any]:
    """The report as JSON can hold it (a NaN mean where nothing was measured: None)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in report.items()}


# --- where it runs ----------------------------------------------------------------------

_queue: Any = None  # the local pool's progress queue, set in each of its processes


def pool_init(queue: Any) -> None:
    """The local pool's initializer: progress goes back to the server through queue."""
    global _queue
    _queue = queue


def local_job(job_id: str, video: str, workdir: str, options: dict[str, Any]) -> dict[str, Any]:
    """In a process of the server's pool: the video and the session in the server's own
    private folder (workdir)."""
    outcome = process_video(Path(video), Path(workdir), options,
                            lambda f: _queue.put((job_id, f, "local")) if _queue else None)
    return outcome | {"worker": "local"}


def remote_job(job_id: str, video: bytes, options: dict[str, Any]) -> dict[str, Any]:
    """On a Dask worker: the video's bytes in, the session's bytes out (or the reason). The
    video lives only in a private temporary folder (0700) while it runs, removed after."""
    from distributed import get_worker

    worker = get_worker()
    name = str(worker.name)

    def sink(fraction: float) -> None:  # "name": the scheduler sets "worker" to the address
        worker.log_event(TOPIC, {"job": job_id, "progress": fraction, "name": name})

    workdir = Path(tempfile.mkdtemp(prefix="vrmi-job-", dir=worker.local_directory))
    try:
        (workdir / VIDEO).write_bytes(video)
        outcome = process_video(workdir / VIDEO, workdir, options, sink)
        if outcome["ok"]:
            outcome["session"] = Path(outcome["session"]).read_bytes()
        return outcome | {"worker": name}
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


def sweep(folder: Path) -> int:
    """Remove the job folders a killed run left under folder (videos in the clear); how many."""
    removed = 0
    if folder.is_dir():
        for entry in folder.glob("vrmi-job-*"):
            shutil.rmtree(entry, ignore_errors=True)
            removed += 1
    return removed
