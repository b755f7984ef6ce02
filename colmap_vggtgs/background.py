"""A worker thread for work that overlaps a pipeline stage, with the time it spent.

The pipeline's background jobs (the alignment prefetch, tracking ahead) each run on one
thread of their own and report how long that thread worked (``busy_seconds``: the
benchmark's "overlapped" lines).
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable


class TimedWorker:
    """One thread that runs submitted calls in order; ``busy_seconds`` sums their run time."""

    def __init__(self, name: str) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
        self._lock = threading.Lock()
        self.busy_seconds = 0.0

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        def timed():
            t0 = time.perf_counter()
            try:
                return fn(*args)
            finally:
                with self._lock:
                    self.busy_seconds += time.perf_counter() - t0

        return self._pool.submit(timed)

    def close(self) -> None:
        """Wait for the running call; calls not started yet are cancelled."""
        self._pool.shutdown(wait=True, cancel_futures=True)
