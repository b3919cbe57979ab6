"""The live job: a webcam or a video (played in real time) tracked frame by frame and
published to a sink as it comes: the stream's hello and hand model whenever the shape
changes, a pose per frame, and the skin texture as it improves.

One asyncio task drives it, the way aiortc drives a track; the blocking work runs in
named executors: reading, detecting and fitting a frame on the one "vrmi-track" thread
(MediaPipe and the fit block, and MediaPipe wants the thread that made its detector),
the texture on LiveTexture's "vrmi-texture" thread and its fuser's worker process.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncGenerator, Callable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import aclosing
from dataclasses import dataclass
from pathlib import Path

from vrmi.capture import Frame, default_intrinsics, load_intrinsics, open_source
from vrmi.errors import VrmiError
from vrmi.hand import check_hand_length_mm
from vrmi.pipeline.handmodel import model_glb, stream_info
from vrmi.pipeline.live_texture import FusionFailed, LiveTexture
from vrmi.pipeline.sink import PoseSink
from vrmi.pipeline.tracker import LiveTracker
from vrmi.pipeline.transmission import texture_from_file, transmission_texture
from vrmi.records import PoseFrame
from vrmi.streaming.wire import wire_pose

FINISH_S = 10.0  # at the end, for the last texture update to be built and stored


@dataclass(frozen=True)
class LiveOptions:
    source: str  # webcam index ("0") or a video file
    intrinsics: str | None = None  # camera intrinsics JSON; else a 60 degree field of view
    hand_length_mm: float | None = None  # wrist to middle fingertip
    side: str | None = None  # "right" or "left"; else from the first detections
    mano_path: str | None = None  # the user's own MANO model instead of Anny
    mirrored: bool = False  # selfie-mirrored input
    texture_file: str | None = None  # a skin texture image to send instead of fusing one
    fuse_texture: bool = True  # fuse the texture from the tracked frames (no texture_file)
    loop: bool = False  # play a video file over and over
    duration_s: float | None = None  # stop after this long (and a last texture update)


class LiveJob:
    """The live job over one source: made (the input opened and checked, so bad input fails
    before any connection), then run(sink) once."""

    def __init__(self, options: LiveOptions,
                 on_texture_stopped: Callable[[VrmiError], None] | None = None) -> None:
        """on_texture_stopped(error): the texture fusion failed; its updates stop, the poses
        go on. Raises VrmiError for a bad source, intrinsics, texture file or hand length."""
        check_hand_length_mm(options.hand_length_mm)
        self.options, self.on_texture_stopped = options, on_texture_stopped
        self.texture_blob = _texture_file(options.texture_file) if options.texture_file else None
        self.source = open_source(options.source)
        w, h = self.source.width, self.source.height
        self.intrinsics = (load_intrinsics(options.intrinsics, w, h) if options.intrinsics
                           else default_intrinsics(w, h))
        self.poses_published = 0

    async def run(self, sink: PoseSink, link: asyncio.Future | None = None) -> None:
        """Track and publish until the source ends, duration_s has passed or link (the
        sink's connection, when it has one) has ended; then send the last texture update
        (at most FINISH_S s). Raises link's error, else a one-line VrmiError for a failed
        tracking."""
        loop = asyncio.get_running_loop()
        end = loop.time() + self.options.duration_s if self.options.duration_s else math.inf
        if self.texture_blob is not None:
            sink.publish_blob("texture", self.texture_blob)
        try:
            await self._stream(sink, link, lambda: loop.time() >= end)
        except Exception as e:
            if link is not None and link.done():
                link.result()  # a failed connection is the error to tell, as the stream ended with it
            if isinstance(e, VrmiError):
                raise
            raise tracking_error(e) from e
        if link is not None and link.done():
            link.result()

    async def _stream(self, sink: PoseSink, link: asyncio.Future | None,
                      timed_out: Callable[[], bool]) -> None:
        loop = asyncio.get_running_loop()
        tracking = ThreadPoolExecutor(1, thread_name_prefix="vrmi-track")
        tracker: LiveTracker | None = None
        texture: LiveTexture | None = None
        try:
            async with aclosing(self._frames(tracking)) as frames:
                async for frame in frames:
                    captured = sink.clock_us()
                    if tracker is None:
                        tracker = await loop.run_in_executor(tracking, self._tracker)
                    pose, new_shape = await loop.run_in_executor(tracking, tracker.step, frame.image,
                                                                 time.monotonic())
                    if new_shape:
                        texture = await self._new_shape(sink, link, tracker, texture, tracking)
                    if tracker.art is not None:  # the side is known
                        # A lost hand is sent too, so the doctor sees it is lost.
                        sink.publish_pose(wire_pose(pose, tracker.art.moving_joints,
                                                    self.poses_published, captured))
                        self.poses_published += 1
                    if texture is not None and pose.tracked:  # after the pose: a key frame is posed here
                        texture = self._texture_went_on(
                            texture, await loop.run_in_executor(tracking, _offer, texture, frame, pose))
                    if timed_out() or _ended(link):
                        break
            if texture is not None and not _ended(link):  # else its delivery could not come
                texture = self._texture_went_on(
                    texture, await loop.run_in_executor(tracking, _finish, texture))
        finally:
            await loop.run_in_executor(tracking, _close, tracker, texture)
            tracking.shutdown(wait=False)

    def _tracker(self) -> LiveTracker:
        o = self.options
        return LiveTracker(self.intrinsics, o.hand_length_mm, o.side, o.mano_path, o.mirrored)

    async def _new_shape(self, sink: PoseSink, link: asyncio.Future | None, tracker: LiveTracker,
                         texture: LiveTexture | None, tracking: ThreadPoolExecutor) -> LiveTexture | None:
        """The new shape's hello and model published; the texture fusion started once the
        shape is fitted (the mean shape's mesh would take the skin from the wrong pixels)."""
        loop = asyncio.get_running_loop()
        fitter = tracker.fitter  # a new shape comes with the side known, so with a fitter
        sink.set_stream(stream_info(fitter.model, fitter.art, self.source.fps))
        sink.publish_blob("model", await loop.run_in_executor(tracking, model_glb, fitter.model,
                                                              fitter.shape))
        fuse = self.options.fuse_texture and self.options.texture_file is None
        if texture is None and fuse and tracker.shape_fitted:
            intr = self.intrinsics
            texture = LiveTexture(fitter.model, fitter.shape, intr.K, intr.width, intr.height,
                                  _sender(loop, sink, link))
        return texture

    def _texture_went_on(self, texture: LiveTexture,
                         failed: FusionFailed | None) -> LiveTexture | None:
        """texture, or None once its fusion failed (closed by then), told to on_texture_stopped."""
        if failed is None:
            return texture
        if self.on_texture_stopped is not None:
            self.on_texture_stopped(tracking_error(failed))
        return None

    async def _frames(self, reading: ThreadPoolExecutor) -> AsyncGenerator[Frame, None]:
        """The source's frames in real time, read on reading: a video is paced to its
        frame rate and frames that are late are skipped, as a camera would drop them."""
        loop = asyncio.get_running_loop()
        live, source = self.options.source.isdigit(), self.source
        while True:
            frames = iter(source)
            start = time.monotonic()
            while (frame := await loop.run_in_executor(reading, next, frames, None)) is not None:
                if not live:
                    due = start + frame.time_s
                    if source.fps and time.monotonic() > due + 1 / source.fps:
                        continue
                    await asyncio.sleep(max(0.0, due - time.monotonic()))
                yield frame
            if live or not self.options.loop:
                return
            source = await loop.run_in_executor(reading, open_source, self.options.source)


def _ended(link: asyncio.Future | None) -> bool:
    """Whether the sink's connection has ended (a sink without one never does)."""
    return link is not None and link.done()


def _texture_file(path: str) -> bytes:
    """A skin texture image (alpha = confidence) as it travels (WebP)."""
    if not Path(path).is_file():
        raise VrmiError(f"--texture {path}: no such file")
    try:
        return transmission_texture(*texture_from_file(Path(path).read_bytes()))[0]
    except VrmiError as e:
        raise VrmiError(f"--texture {path}: {e}") from None


def _sender(loop: asyncio.AbstractEventLoop, sink: PoseSink,
            link: asyncio.Future | None) -> Callable[[bytes], Future]:
    """send(data) for LiveTexture's thread: the texture published on the loop -> a
    concurrent Future, done once it is stored (failed with the sink's VrmiError when
    refused) or link has ended (so nothing waits on a delivery that cannot come)."""
    async def publish(data: bytes) -> None:
        stored = sink.publish_blob("texture", data)
        await asyncio.wait({stored} if link is None else {stored, link},
                           return_when=asyncio.FIRST_COMPLETED)
        if stored.done() and not stored.cancelled():
            stored.result()

    return lambda data: asyncio.run_coroutine_threadsafe(publish(data), loop)


def _offer(texture: LiveTexture, frame: Frame, pose: PoseFrame) -> FusionFailed | None:
    """On the tracking thread: a tracked frame offered to the texture; its failure, the
    texture closed, or None."""
    if pose.quats is None or pose.translation is None:  # lost: nothing to fuse
        return None
    try:
        texture.add(frame.image, pose.quats, pose.translation, time.monotonic())
    except FusionFailed as e:
        texture.close()
        return e
    return None


def _finish(texture: LiveTexture) -> FusionFailed | None:
    """On the tracking thread: the last texture update; its failure, the texture closed, or None."""
    try:
        texture.finish(FINISH_S)
    except FusionFailed as e:
        texture.close()
        return e
    return None


def _close(tracker: LiveTracker | None, texture: LiveTexture | None) -> None:
    """On the tracking thread, where the detector was made: the texture and tracker closed."""
    try:
        if texture is not None:
            texture.close()  # never raises
    finally:
        if tracker is not None:
            tracker.close()


def tracking_error(e: BaseException) -> VrmiError:
    """A VrmiError with a one-line message, for an exception of the tracking or the fusion."""
    what = "tracking"
    if isinstance(e, FusionFailed) and e.__cause__ is not None:
        what, e = "texture fusion", e.__cause__
    if isinstance(e, VrmiError):
        return e
    first = (str(e).strip().splitlines() or [""])[0]
    return VrmiError(f"{what} failed: {type(e).__name__}" + (f": {first}" if first else ""))
