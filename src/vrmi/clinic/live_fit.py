"""The server's side of a browser's live capture: each room's landmarks (one hand or two)
fitted off the event loop (pipeline.remote_fit), one frame at a time per room; a frame that arrives while the
previous one is being fitted waits, and a newer one replaces it (the newest pose wins, as
on the wire), so a slow server drops frames, never falls behind.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor

from vrmi.pipeline.remote_fit import Fitted, RemoteFit
from vrmi.streaming.landmarks import WireLandmarks
from vrmi.streaming.log import event


class LiveFits:
    """streaming.landmarks.LandmarkFitter for a Registry's rooms."""

    def __init__(self, registry, workers: int | None = None, recorder=None) -> None:
        self.registry = registry
        self.recorder = recorder  # a live.LiveRecorder: each pose's angles go into the take
        self.pool = ThreadPoolExecutor(workers or os.cpu_count() or 1, thread_name_prefix="vrmi-fit")
        self.fits: dict[str, RemoteFit] = {}
        self.waiting: dict[str, WireLandmarks] = {}
        self.busy: set[str] = set()
        self.step_ms: deque[float] = deque(maxlen=1000)  # the fit's time per frame, recent
        self.dropped = 0

    def landmarks(self, room_id: str, m: WireLandmarks) -> None:
        if room_id in self.busy:
            self.dropped += room_id in self.waiting
            self.waiting[room_id] = m
            return
        self._submit(room_id, m)

    def _submit(self, room_id: str, m: WireLandmarks) -> None:
        fit = self.fits.setdefault(room_id, RemoteFit())
        self.busy.add(room_id)
        task = asyncio.get_running_loop().run_in_executor(self.pool, self._step, fit, m)
        task.add_done_callback(lambda t: self._done(room_id, t))

    def _step(self, fit: RemoteFit, m: WireLandmarks) -> Fitted:
        began = time.perf_counter()
        out = fit.step(m)
        self.step_ms.append((time.perf_counter() - began) * 1000)
        return out

    def _done(self, room_id: str, task: asyncio.Future) -> None:
        self.busy.discard(room_id)
        room = self.registry.rooms.get(room_id)
        if task.exception() is not None:
            event("fit_failed", logging.ERROR, room=room_id, error=type(task.exception()).__name__)
        elif room is not None and not room.closed:
            out: Fitted = task.result()
            if out.stream is not None:  # the hello and the models before the pose they explain
                room.server_hello(out.stream)
                if out.model is not None:
                    room.server_blob("model", out.model)
            if out.second_model is not None:
                room.server_blob("second_model", out.second_model)
            if out.pose is not None:
                room.server_pose(out.pose)
            if self.recorder is not None:
                for hand, angles in enumerate((out.angles, out.second_angles)):
                    if angles is not None:
                        self.recorder.angles(room_id, angles, hand)
        if room is None or room.closed:
            self.forget(room_id)
        elif room_id in self.waiting:
            self._submit(room_id, self.waiting.pop(room_id))

    def forget(self, room_id: str) -> None:
        self.waiting.pop(room_id, None)
        fit = self.fits.pop(room_id, None)
        if fit is not None:
            fit.close()

    def close(self) -> None:
        for room_id in list(self.fits):
            self.forget(room_id)
        self.pool.shutdown(wait=False, cancel_futures=True)
