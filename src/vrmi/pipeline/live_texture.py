"""The skin texture fused live beside the pose stream, sent as it improves."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import TYPE_CHECKING

import numpy as np

from vrmi.hand import HandModel, HandShape
from vrmi.pipeline.transmission import transmission_texture
from vrmi.texture import FusionOptions

if TYPE_CHECKING:
    from vrmi.texture import BackgroundFuser

MIN_GAIN = 0.05  # share of the hand's surface an update must add to the last one sent
MIN_INTERVAL_S = 2.0  # between two updates: each is up to 300 KB on the patient's uplink
CHECK_S = 1.0  # how often the coverage is looked at
REFUSED_RETRY_S = 30.0  # after the relay refused an update (its memory was full)
# At most two key frames a second: the texture grows over seconds, and the worker must leave
# the pose pipeline (and, on one machine, the relay and the viewer) their share of the CPU.
KEY_FRAME_GAP_S = 0.5


class FusionFailed(Exception):
    """Texture fusion (the fuser's worker, or building an update) failed; the cause is
    __cause__. The live job then stops the texture updates and says so; the poses go on."""


class LiveTexture:
    """Texture fusion over a live stream's tracked frames, sending updates as it improves.

    add() runs on the frame loop and never waits: the fuser picks key frames and
    extracts them in its own worker; building it (its atlas and worker: ~0.5 s or
    more), checking the coverage and building and encoding an update (~0.5-1.7 s for
    1024² with 16 views per texel, on two busy cores, measured before each view's level was
    matched, which adds ~0.7 s with 30 key frames) run on one thread of their own. An
    update is sent when the coverage has grown by min_gain since the last one and
    min_interval_s have passed: send(data) returns a concurrent Future done once the
    server has stored it, or failed if the relay refused it (its memory was full; the
    update is then due again REFUSED_RETRY_S after the refusal, or at finish()). One update
    is in flight at a time and the next is built from the then newest state, so a slow
    uplink gets fewer updates rather than half-sent ones abandoned for newer ones. While a result is
    being read from the fuser's worker, the key frames offered to it are dropped
    (BackgroundFuser.add never waits); the poses go on.
    """

    def __init__(self, model: HandModel, shape: HandShape, K: np.ndarray, width: int,
                 height: int, send: Callable[[bytes], Future], min_gain: float = MIN_GAIN,
                 min_interval_s: float = MIN_INTERVAL_S,
                 options: FusionOptions | None = None) -> None:
        # The fuser is looked up when built, so a test can put a fake one in vrmi.texture.
        from vrmi.texture import BackgroundFuser

        options = options or FusionOptions(keep_keyframes=False, min_gap_s=KEY_FRAME_GAP_S)
        self.send, self.min_gain, self.min_interval_s = send, min_gain, min_interval_s
        # Once built (off the frame loop); frames before that are skipped.
        self.fuser: BackgroundFuser | None = None
        self.coverage_sent = 0.0  # coverage()['total'] of the last update sent
        self._coverage_stored = 0.0  # ... of the last one the server took
        self.updates = 0
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="vrmi-texture")
        self._job: Future[BackgroundFuser | None] = self._pool.submit(
            lambda: BackgroundFuser(model, model.rest(shape), K, width, height, options=options))
        self._sent: Future | None = None  # the last update's delivery
        self._sent_done_at = 0.0  # time.monotonic() when it was stored or refused
        self._due = 0.0  # time.monotonic() from which the next check may run

    def add(self, image: np.ndarray, quats: np.ndarray, translation: np.ndarray,
            time_s: float) -> None:
        """Offer a tracked frame: (H, W, 3) uint8 BGR, (J, 4) joint quaternions (x, y, z, w),
        (3,) metres, time_s monotonic seconds. Raises FusionFailed for a failed fusion."""
        free = self._collect()
        if self.fuser is None:
            return
        try:
            self.fuser.add(image, quats, translation, time_s)
        except Exception as e:
            raise FusionFailed() from e
        now = time.monotonic()
        if free and now >= self._due and (self._sent is None or self._sent.done()):
            self._due = now + CHECK_S
            self._job = self._pool.submit(self._update, self.fuser, self.min_gain)

    def finish(self, timeout: float = 10.0) -> None:
        """At the end of the stream: one last update if the coverage grew at all since the
        one before, and its delivery (at most timeout s of waiting in all). Raises FusionFailed."""
        end = time.monotonic() + timeout
        self.settle(timeout)
        if not self._collect() or self.fuser is None:
            return
        if self._sent is not None:
            wait([self._sent], max(0.0, end - time.monotonic()))
        self._job = self._pool.submit(self._update, self.fuser, 1e-6, True)
        wait([self._job], max(0.0, end - time.monotonic()))
        if self._collect() and self._sent is not None:
            wait([self._sent], max(0.0, end - time.monotonic()))

    def settle(self, timeout: float) -> None:
        """Wait, at most timeout s, for the update thread's current job (building the fuser,
        or a coverage check and the update it sends)."""
        wait([self._job], timeout)

    def close(self) -> None:
        """Stop the update thread and the fuser's worker. Never raises: a failure met
        now is one the caller has seen already, or happened after the stream ended."""
        self._pool.shutdown(wait=True, cancel_futures=True)
        try:
            fuser = self.fuser or self._job.result(0)
            if fuser is not None:
                fuser.close()
        except Exception:  # noqa: BLE001 - see the docstring
            pass

    def _collect(self) -> bool:
        """Whether the update thread is free; its last job's failure is raised (as
        FusionFailed), and the fuser taken once built."""
        if not self._job.done():
            return False
        try:
            result = self._job.result()
        except Exception as e:
            raise FusionFailed() from e
        if self.fuser is None:
            self.fuser = result
        return True

    def _update(self, fuser: BackgroundFuser, min_gain: float, last: bool = False) -> None:
        """On the update thread: send an update if the coverage grew by min_gain (last: the
        stream's end, when a refused one goes again at once)."""
        if self._sent is not None and self._sent.done():
            if self._sent.cancelled() or self._sent.exception() is None:
                self._coverage_stored = self.coverage_sent
            elif self.coverage_sent != self._coverage_stored:  # refused: not delivered
                self.coverage_sent = self._coverage_stored
                self._due = max(self._due, self._sent_done_at + REFUSED_RETRY_S)
                if not last:
                    return
        coverage = fuser.coverage()["total"]
        if coverage < self.coverage_sent + min_gain:
            return
        # One request, so the texture and its confidence are of the same key frames.
        bgr, confidence = fuser.results("texture", "confidence")
        data, _ = transmission_texture(bgr, confidence)
        self.coverage_sent, self.updates = coverage, self.updates + 1
        self._sent = self.send(data)
        self._sent.add_done_callback(lambda _: setattr(self, "_sent_done_at", time.monotonic()))
        self._due = max(self._due, time.monotonic() + self.min_interval_s)
