"""Processes that are the parallelism: their BLAS and OpenMP held to one thread each.

Light on purpose (no numpy): the clinic's server imports it to start its job pool's
processes without loading the pipeline.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator


@contextlib.contextmanager
def one_thread_each() -> Iterator[None]:
    """The processes started meanwhile run their BLAS and OpenMP on one thread: they read it at
    their start, and the processes are the parallelism (two OpenBLAS
    threads each on the refinement's small products took it 1.5 times as long under load)."""
    names = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
    before = {name: os.environ.get(name) for name in names}
    os.environ.update(dict.fromkeys(names, "1"))
    try:
        yield
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value

