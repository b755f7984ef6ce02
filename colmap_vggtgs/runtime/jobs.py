"""One submap's bundle adjustment as a job: what it needs, what it sends back, and the
function that runs it (in this process, in a local worker process or in a Ray worker).

A job seeds the random generators from ``(Settings.seed, window index)``, runs
:func:`~colmap_vggtgs.mapping.run_submap_ba` with the out-of-memory retry, writes
``OUT/submaps/NNN`` itself (``save_submap``, atomic) and returns a small :class:`BAOutcome`
(status, poses, calibration: no Gaussians, no depth). With a multi-machine cluster, OUT must
therefore be on a filesystem every node sees.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import socket
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional

import numpy as np
import torch

from ..config import BASettings
from ..errors import OptimizationError
from ..mapping import run_submap_ba, save_submap
from ..types import SubmapResult, WindowPrior
from .oom import retry_on_oom, shrink_ba

log = logging.getLogger(__name__)


@dataclass
class BAJob:
    """Everything one submap's bundle adjustment needs, picklable for a Ray worker."""

    index: int  # window / submap number
    prior: WindowPrior
    settings: BASettings
    seed: int  # Settings.seed; the job seeds its generators from (seed, index)
    folder: str  # OUT/submaps/NNN, written by the job
    device: str  # "cpu", "cuda" (a Ray GPU task: the GPU Ray assigned) or "cuda:K"
    threads: Optional[int] = None  # torch CPU threads for the job (None: leave as they are)
    capture_logs: bool = False  # return the job's log records (a Ray worker has no run.log)


@dataclass
class BAOutcome:
    """What a job sends back: small, whatever the size of the submap."""

    index: int
    kind: str  # "ok" | "degenerate" (saved, usable) | "ba_failure" (nothing saved)
    message: str
    folder: str
    header: Optional[SubmapResult]  # the result with gaussians and depth set to None (they are in folder)
    worker: str  # host:pid that ran the job
    seconds: float  # wall time of the job in the worker
    logs: list[tuple[int, str, str]] = field(default_factory=list)  # (level, logger, message)
    gpu_peak_mib: float = 0.0  # a worker process's peak CUDA memory in the job (MiB)


def job_seed(seed: int, index: int) -> int:
    """The 32-bit seed of window ``index``'s BA: the same on every worker and in process."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


@contextmanager
def seeded(seed: int, device: str) -> Iterator[None]:
    """Seed torch's and numpy's global generators for one job and restore them afterwards,
    so an in-process run's later stages see the same generator state as a Ray run's driver."""
    np_state = np.random.get_state()
    devices = [torch.device(device)] if device.startswith("cuda") else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        np.random.seed(seed)
        try:
            yield
        finally:
            np.random.set_state(np_state)


class LogRecorder(logging.Handler):
    """Keeps ``(level, logger name, message)`` of every record it receives."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[tuple[int, str, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append((record.levelno, record.name, record.getMessage()))


@contextmanager
def captured_logs(enabled: bool) -> Iterator[list[tuple[int, str, str]]]:
    """The records of the ``colmap_vggtgs`` loggers while the block runs (empty when not ``enabled``)."""
    handler = LogRecorder()
    root = logging.getLogger("colmap_vggtgs")
    old_level = root.level
    if enabled:
        root.addHandler(handler)
        root.setLevel(logging.DEBUG)
    try:
        yield handler.records
    finally:
        if enabled:
            root.removeHandler(handler)
            root.setLevel(old_level)


def run_ba_job(job: BAJob, progress: Optional[Callable[[int], object]] = None) -> BAOutcome:
    """Bundle-adjust one window and write ``job.folder``; runs in process or in a worker.

    Out-of-memory errors are retried with smaller chunks (:func:`~.oom.retry_on_oom`); an
    :class:`OptimizationError` becomes ``kind="ba_failure"`` (nothing is written), exactly the
    event the in-process pipeline has always recorded. Other exceptions propagate.
    """
    t0 = time.perf_counter()
    if job.threads:
        torch.set_num_threads(int(job.threads))
    wi = job.index
    worker = f"{socket.gethostname()}:{os.getpid()}"
    with captured_logs(job.capture_logs) as records, seeded(job_seed(job.seed, wi), job.device):
        holder = [job.settings]
        try:
            res = retry_on_oom(lambda: run_submap_ba(job.prior, holder[0], torch.device(job.device), index=wi,
                                                     progress=progress),
                               shrink_ba(holder), f"window {wi}: bundle adjustment")
        except OptimizationError as e:
            return BAOutcome(wi, "ba_failure", str(e), job.folder, None, worker, time.perf_counter() - t0,
                             list(records))
        save_submap(res, job.folder)
    header = dataclasses.replace(res, gaussians=None, depth=None)
    return BAOutcome(wi, res.status, res.message, job.folder, header, worker, time.perf_counter() - t0,
                     list(records))
