"""Texture fusion beside the pose pipeline: key frames merged in a worker process.

The worker runs at the lowest priority and holds the merged views (a
TextureFuser of its own); a thread would share the interpreter's lock with the
pose pipeline and slow it by a quarter on two cores. Key-frame choice stays in
the caller (cheap); a key frame offered while the worker is busy, or while a
result is being asked of it, is dropped, so add() never waits.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np

from vrmi.hand import HandModel, RestHand
from vrmi.render.depth import pixel_box
from vrmi.texture.fuser import FuserBase, TextureFuser
from vrmi.texture.options import FusionOptions

WORKER_NICE = 19  # the worker yields to everything: the texture waits, the poses never do
CROP_PAD_PX = 8  # around the hand's box in the crop a key frame travels to the worker as
WORKER_CLOSE_S = 60.0  # close() waits this long for the worker to finish, then kills it


class BackgroundFuser(FuserBase):
    """TextureFuser's interface, the key frames merged in a worker process.

    add() and add_key() hand a key frame to the worker and return False, dropping it, while
    the worker is still busy with the previous one. A key frame the worker fails on is left
    out and the worker goes on; the exception is raised by the next flush() (so also by the
    results, which all wait for the key frames handed in, and by close(), which ends the worker
    even then). A worker that dies is RuntimeError("texture worker process ended ...").
    fuser: the class of the worker's own fuser (a subclass's add_view runs there).
    """

    def __init__(self, model: HandModel, rest: RestHand, K: np.ndarray, width: int,
                 height: int, size: int = 1024, options: FusionOptions | None = None,
                 fuser: type[TextureFuser] = TextureFuser):
        super().__init__(model, rest, K, width, height, size, options)
        self._worker: _Worker | None = _Worker(fuser, model, rest, self.K, self.width,
                                               self.height, self.options)

    @property
    def process(self) -> BaseProcess | None:
        """The worker process; None once closed."""
        return None if self._worker is None else self._worker.process

    def _merge(self, frame_bgr: np.ndarray, verts: np.ndarray, time_s: float,
               rel_sharp: float) -> bool:
        # Only the hand's box travels to the worker: a fifth of a 640x480 frame's bytes.
        x0, y0, x1, y1 = pixel_box(verts, self.K, self.width, self.height, pad=CROP_PAD_PX)
        return self._open("add").submit((frame_bgr[y0:y1, x0:x1], verts, time_s, rel_sharp, (x0, y0)))

    def _check_open(self, what: str) -> None:
        self._open(what)

    def _open(self, what: str) -> _Worker:
        if self._worker is None:
            raise RuntimeError(f"{what}: the texture fuser's worker is closed")
        return self._worker

    def flush(self) -> None:
        """Wait until the worker has merged every key frame handed to it.

        Raises the first exception the worker met on a key frame since the last request
        (flush or a result; that key frame is left out, the worker goes on with the next).
        """
        self._open("flush").ask(())

    def close(self) -> None:
        """Flush and stop the worker (it is stopped even when flush raises)."""
        if self._worker is not None:
            worker, self._worker = self._worker, None
            worker.close()

    def results(self, *names: str) -> tuple[Any, ...]:
        """Several results of the same merged views, in one request to the worker: names from
        'texture', 'confidence', 'coverage', 'keyframes', 'views'."""
        got = self._open(", ".join(names)).ask(names)
        return tuple(got[name] for name in names)


class _Worker:
    """A TextureFuser in a child process, at WORKER_NICE: jobs in, results on request.

    One pipe, used under a lock: the child answers each job when it is merged
    (so the parent knows it is free) and each request after every job before it.
    The fuser's arguments go over the pipe, not as the process's arguments: a child
    that dies while starting is then a broken pipe, not a parent stuck writing them.
    """

    def __init__(self, *fuser_args: Any) -> None:
        ctx = multiprocessing.get_context("spawn")  # forking a process with threads is unsafe
        self._conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_serve, args=(child,), daemon=True, name="vrmi-texture")
        self.process.start()
        child.close()
        self._lock = threading.Lock()
        self._pending = 0  # jobs sent, not yet answered
        self._send(("init", fuser_args))

    def _ended(self) -> RuntimeError:
        self.process.join(1)
        return RuntimeError(f"texture worker process ended (exit code {self.process.exitcode})")

    def _send(self, msg: Any) -> None:
        try:
            self._conn.send(msg)
        except OSError:
            raise self._ended() from None

    def _recv(self, timeout: float | None = None) -> Any:
        try:
            if timeout is not None and not self._conn.poll(timeout):
                raise TimeoutError(f"texture worker did not answer within {timeout:.0f} s")
            return self._conn.recv()
        except (EOFError, OSError):
            raise self._ended() from None

    def submit(self, job: tuple) -> bool:
        """Hand a key frame over, unless the worker is still busy with the last one or with
        a request for results (never waits for either: the caller is the pose pipeline)."""
        if not self._lock.acquire(blocking=False):
            return False
        try:
            while self._pending and self._conn.poll():
                self._recv()
                self._pending -= 1
            if self._pending:
                return False
            self._send(("job", job))
            self._pending += 1
            return True
        finally:
            self._lock.release()

    def ask(self, names: tuple[str, ...], timeout: float | None = None) -> dict[str, Any]:
        """The named results once every job sent is merged; raises the worker's error."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._lock:
            self._send(("ask", names))
            while True:
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                kind, *rest = self._recv(left)
                if kind == "done":
                    self._pending -= 1
                    continue
                error, results = rest
                if error is not None:
                    raise error
                return results

    def close(self) -> None:
        try:
            self.ask((), timeout=WORKER_CLOSE_S)
        finally:
            with self._lock:
                try:
                    self._conn.send(None)
                except OSError:
                    pass
                self.process.join(10)
                if self.process.is_alive():
                    self.process.kill()
                    self.process.join(5)
                self._conn.close()


def _serve(conn: Connection) -> None:
    """The worker process: build the fuser, merge jobs, answer requests, until None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    try:
        os.nice(WORKER_NICE)
    except OSError:  # not permitted: plain priority
        pass
    try:
        _, (cls, model, rest, K, width, height, options) = conn.recv()
    except EOFError:  # the parent is gone
        return
    fuser = cls(model, rest, K, width, height, options=options)
    error = None
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        kind, payload = msg
        if kind == "job":
            crop, verts, time_s, rel_sharp, origin = payload
            try:
                fuser.add_view(crop, verts, time_s, rel_sharp=rel_sharp, origin=origin)
            except Exception as e:  # noqa: BLE001 - kept for the next request; carry on
                error = error or e
            conn.send(("done",))
            continue
        try:
            results = {} if error else dict(zip(payload, fuser.results(*payload)))
        except Exception as e:  # noqa: BLE001 - sent to the parent, which raises it
            error, results = e, {}
        try:
            conn.send(("result", error, results))
        except Exception as e:  # noqa: BLE001 - an error or results that cannot be pickled
            conn.send(("result", RuntimeError(f"texture worker: cannot send its answer: {e}"), {}))
        error = None
