"""Progress of long work on stderr: a live line on a terminal, a few lines in logs."""

from __future__ import annotations

import sys
import time


class Progress:
    """Call with (stage, done, total or None)."""

    def __init__(self) -> None:
        self._tty = sys.stderr.isatty()
        self._last = 0.0
        self._stage: str | None = None
        self._quarter = -1

    def __call__(self, stage: str, done: int, total: int | None = None) -> None:
        finished = total is not None and done >= total
        if stage != self._stage:
            self._stage, self._quarter = stage, -1
        if self._tty:
            now = time.monotonic()
            if now - self._last < 0.1 and not finished:
                return
            self._last = now
            text = f"{stage}: {done}/{total}" if total else f"{stage}: {done}"
            sys.stderr.write(f"\r{text:<40}" + ("\n" if finished else ""))
        elif total:
            quarter = 4 * done // total
            if quarter == self._quarter:
                return
            self._quarter = quarter
            sys.stderr.write(f"{stage}: {done}/{total}\n")
        sys.stderr.flush()
