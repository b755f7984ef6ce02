"""What a run reports while it runs: stage timers, progress bars, the run log, and the GPU
warm-up that happens beside the first stages."""

from __future__ import annotations

import logging
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import torch
from tqdm import tqdm

from ..config import Settings
from ..mapping.ba import warm_up

log = logging.getLogger(__name__)


@dataclass
class Timer:
    """Wall time per stage (seconds, summed over calls) and, when CUDA is in use, the peak
    GPU memory allocated while each stage ran (MiB, max over calls)."""

    timings: dict[str, float] = field(default_factory=dict)
    gpu_peak_mib: dict[str, float] = field(default_factory=dict)
    cuda: bool = False

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        if self.cuda:
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0
            if self.cuda:
                peak = torch.cuda.max_memory_allocated() / 2**20
                self.gpu_peak_mib[name] = max(self.gpu_peak_mib.get(name, 0.0), peak)

    def add(self, name: str, seconds: float) -> None:
        """Add work done elsewhere (other threads, workers) under ``name``."""
        self.timings[name] = self.timings.get(name, 0.0) + float(seconds)


class Progress:
    """A tqdm bar that stages call as ``update(n)`` (increment) or ``update(done, total)``."""

    def __init__(self, enabled: bool, total: Optional[int], desc: str):
        # Bars only on an interactive terminal; logs and CI output get the INFO lines instead.
        interactive = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
        self.bar = tqdm(total=total, desc=desc, unit="it", disable=not (enabled and interactive), leave=False,
                        dynamic_ncols=True, mininterval=0.5)

    def update(self, done: int = 1, total: Optional[int] = None) -> None:
        if total is None:
            self.bar.update(done)
            return
        if total != self.bar.total:
            self.bar.total = total
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        self.bar.close()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()


@contextmanager
def run_log(out_dir: Path) -> Iterator[logging.Handler]:
    """``OUT/run.log``: every record of the ``colmap_vggtgs`` loggers (DEBUG and up) while the block runs."""
    h = logging.FileHandler(Path(out_dir) / "run.log", mode="a", encoding="utf-8")
    h.setLevel(logging.DEBUG)
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("colmap_vggtgs")
    root.addHandler(h)
    if root.level == logging.NOTSET or root.level > logging.DEBUG:
        root.setLevel(logging.DEBUG)
    try:
        yield h
    finally:
        root.removeHandler(h)
        h.close()


class WarmUp:
    """This process's GPU warm-up (CUDA context, kernel compilation: a tiny BA at the working
    size ``(W, H)``) on a background thread; best effort (a failure is logged, the first GPU
    stage then pays the cost itself). :meth:`start` runs it once, :meth:`join` waits for what
    is left of it as the ``warm_up`` stage."""

    def __init__(self, device, settings: Settings, size: tuple[int, int]) -> None:
        self._args = (device, settings.ba, *size)
        self._thread: Optional[threading.Thread] = None
        self._joined = False

    def _run(self) -> None:
        try:
            log.debug("GPU warm-up took %.1f s", warm_up(*self._args))
        except Exception as e:  # noqa: BLE001 - never fatal
            log.debug("GPU warm-up failed (%s)", e)

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="colmap-vggtgs-warm-up", daemon=True)
            self._thread.start()

    def join(self, timer: Timer) -> None:
        if self._thread is not None and not self._joined:
            with timer.stage("warm_up"):
                self._thread.join()
            self._joined = True
