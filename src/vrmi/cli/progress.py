"""Progress of long work: a live line on stderr when it is a terminal, silence otherwise
(logs and pipes get the result lines, not a stream of counters)."""

from __future__ import annotations

import sys
import time


class Progress:
    """Call with (stage, done, total or None)."""

    def __init__(self) -> None:
        self._tty = sys.stderr.isatty()
        self._last = 0.0

    def __call__(self, stage: str, done: int, total: int | None = None) -> None:
        if not self._tty:
            return
        finished = total is not None and done >= total
        now = time.monotonic()
        if now - self._last < 0.1 and not finished:
            return
        self._last = now
        text = f"{stage}: {done}/{total}" if total else f"{stage}: {done}"
        sys.stderr.write(f"\r{text:<40}" + ("\n" if finished else ""))
        sys.stderr.flush()
