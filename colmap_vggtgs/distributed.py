"""Where submap bundle adjustment runs: in this process, in worker processes of this machine,
or as Ray tasks on GPUs and machines.

Once a window's prior exists, its bundle adjustment is independent of every other window's
(paper: submaps are optimised separately and aligned afterwards). The pipeline's driver keeps
the frontend (it may hold a GPU model), the run folder and the pose graph; it hands each BA to
an executor:

- ``workers=1``, no ``ray_address`` and one BA process (``ba.processes``; automatic: one on
  the CPU): :class:`InProcessExecutor` runs the BA on the spot, with its per-iteration
  progress bar. Ray is not imported.
- ``workers=1``, no ``ray_address`` and several BA processes (automatic on CUDA:
  ``AUTO_GPU_PROCESSES``): :class:`LocalProcessExecutor`, worker processes of this machine
  sharing its GPU, started (and warmed up) by the pipeline before the keyframes are selected.
  A submap BA iteration at the working size is bound by the host's kernel launches, so one
  process leaves the GPU mostly idle.
- ``workers>1`` or a ``ray_address``: :class:`RayExecutor` submits each BA as a Ray task
  (``num_gpus=1`` when the run's device is CUDA, one CPU otherwise), so the frontend of window
  i+1 runs on the driver while the BA of window i runs on a worker. A task whose worker dies
  (process crash, node lost, killed for memory) is retried by Ray up to ``MAX_RETRIES`` times.

Either way one job is :func:`run_ba_job`: it seeds the random generators from
``(Settings.seed, window index)``, runs :func:`~colmap_vggtgs.mapping.run_submap_ba` with the
pipeline's out-of-memory retry, writes ``OUT/submaps/NNN`` itself (``save_submap``, atomic)
and returns a small :class:`BAOutcome` (status, poses, calibration: no Gaussians, no depth).
With a multi-machine cluster, OUT must therefore be on a filesystem every node sees.

The driver then holds each finished submap as a :class:`StoredSubmap`: a ``SubmapResult`` whose
Gaussians and rendered depth stay on disk and are read back on access through a small LRU
(:class:`SubmapCache`), so a long input does not keep every submap's map resident.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import socket
import time
from collections import OrderedDict, deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

from .config import BASettings
from .errors import ColmapVggtgsError, InputError, OptimizationError
from .types import SubmapResult, WindowPrior

log = logging.getLogger(__name__)

# ba.processes = 0 on CUDA: worker processes sharing the GPU. Full fr1/rpy on one H100 (16
# cores): 4 processes 71.6 s, 3 processes 79.8 s (first run on the machine, cold kernel caches),
# in process 96.2 s; the first jobs of 3 processes were CPU-starved by the 12 COLMAP windows
AUTO_GPU_PROCESSES = 4
MAX_RETRIES = 3  # Ray retries of a BA task whose worker died (not of exceptions it raised)
CACHE_SIZE = 4  # submaps whose Gaussians and depth the driver keeps in memory at once
INSTALL_HINT = "pip install colmap-vggtgs[distributed]"
_HEAVY = ("gaussians", "depth")  # SubmapResult fields that stay on disk


# ---------------------------------------------------------------------------------------------
# One job
# ---------------------------------------------------------------------------------------------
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
    import numpy as np

    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


@contextmanager
def _seeded(seed: int, device: str):
    """Seed torch's and numpy's global generators for one job and restore them afterwards,
    so an in-process run's later stages see the same generator state as a Ray run's driver."""
    import numpy as np
    import torch

    np_state = np.random.get_state()
    devices = [torch.device(device)] if device.startswith("cuda") else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        np.random.seed(seed)
        try:
            yield
        finally:
            np.random.set_state(np_state)


class _ListHandler(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[tuple[int, str, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append((record.levelno, record.name, record.getMessage()))


@contextmanager
def _captured_logs(enabled: bool):
    handler = _ListHandler()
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
    """Bundle-adjust one window and write ``job.folder``; runs in process or in a Ray worker.

    Out-of-memory errors are retried with smaller chunks (``pipeline._retry_on_oom``); an
    :class:`OptimizationError` becomes ``kind="ba_failure"`` (nothing is written), exactly the
    event the in-process pipeline has always recorded. Other exceptions propagate.
    """
    import torch

    from .mapping import run_submap_ba
    from .mapping.store import save_submap
    from .pipeline import _retry_on_oom, _shrink_ba

    t0 = time.perf_counter()
    if job.threads:
        torch.set_num_threads(int(job.threads))
    wi = job.index
    worker = f"{socket.gethostname()}:{os.getpid()}"
    with _captured_logs(job.capture_logs) as records, _seeded(job_seed(job.seed, wi), job.device):
        holder = [job.settings]
        try:
            res = _retry_on_oom(lambda: run_submap_ba(job.prior, holder[0], torch.device(job.device), index=wi,
                                                      progress=progress),
                                _shrink_ba(holder), f"window {wi}: bundle adjustment")
        except OptimizationError as e:
            return BAOutcome(wi, "ba_failure", str(e), job.folder, None, worker, time.perf_counter() - t0,
                             list(records))
        save_submap(res, job.folder)
    header = dataclasses.replace(res, gaussians=None, depth=None)
    return BAOutcome(wi, res.status, res.message, job.folder, header, worker, time.perf_counter() - t0,
                     list(records))


# ---------------------------------------------------------------------------------------------
# Executors
# ---------------------------------------------------------------------------------------------
class InProcessExecutor:
    """``workers=1``: each job runs when it is submitted, in this process (no Ray)."""

    in_process = True
    capacity = 1  # jobs in flight before the driver must collect one

    def __init__(self) -> None:
        self._done: deque[BAOutcome] = deque()

    def describe(self) -> str:
        return "in process"

    def submit(self, fn: Callable[..., BAOutcome], job: BAJob,
               progress: Optional[Callable[[int], object]] = None) -> None:
        self._done.append(fn(job, progress=progress))

    def pending(self) -> int:
        return len(self._done)

    def next_done(self) -> BAOutcome:
        return self._done.popleft()

    def drain(self) -> None:
        self._done.clear()

    def close(self) -> None:
        pass


def _init_worker(device: str, threads: int, warm_up: Optional[tuple[BASettings, int, int]]) -> None:
    """Initialiser of a :class:`LocalProcessExecutor` worker: threads, logging, GPU warm-up."""
    import torch

    torch.set_num_threads(max(1, int(threads)))
    # log records travel back with each outcome (capture_logs); none goes to this stderr
    logging.getLogger("colmap_vggtgs").addHandler(logging.NullHandler())
    logging.getLogger("colmap_vggtgs").propagate = False
    if warm_up is not None and device.startswith("cuda"):
        from .mapping.ba import warm_up as run_warm_up

        settings, width, height = warm_up
        try:  # the CUDA context, gsplat's extension, the Triton kernels (from the on-disk cache)
            run_warm_up(device, settings, width, height)
        except Exception:  # noqa: BLE001 - best effort: the first job pays for it (or reports the error)
            pass


def _nothing() -> None:
    """A job that only makes the pool start a worker process."""


def _process_job(fn: Callable[..., BAOutcome], job: BAJob) -> BAOutcome:
    """One job in a worker process: its outcome carries the job's peak GPU memory, and the
    worker hands its cached GPU memory back afterwards (the processes share one GPU)."""
    import torch

    cuda = job.device.startswith("cuda")
    if cuda:
        torch.cuda.reset_peak_memory_stats(torch.device(job.device))
    out = fn(job)
    if cuda:
        out.gpu_peak_mib = torch.cuda.max_memory_allocated(torch.device(job.device)) / 2**20
        torch.cuda.empty_cache()
    return out


class LocalProcessExecutor:
    """BA jobs in ``processes`` worker processes of this machine (no Ray), all on the run's
    device.

    On a GPU one submap BA iteration is bound by the host: some 700 small kernel launches
    (about 3 ms of GPU time in 17 ms on an H100 at 320x240), so several processes keep one GPU
    busy where one cannot. The workers start at once (``spawn``: a CUDA parent cannot fork)
    and warm up (CUDA context, compiled kernels) while the driver selects keyframes; each job
    is seeded by its window as in process, so the results do not depend on which worker ran it
    or in what order. A worker that dies (killed for memory, a crash) ends the run with an
    error saying that the finished submaps are kept for ``--resume``.
    """

    in_process = False

    def __init__(self, processes: int, device, warm_up: Optional[tuple[BASettings, int, int]] = None,
                 threads: Optional[int] = None) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.slots = max(1, int(processes))
        self.capacity = self.slots + 1
        self.device = str(device)
        self.threads = int(threads) if threads else max(1, (os.cpu_count() or 1) // (self.slots + 1))
        self._pool = ProcessPoolExecutor(max_workers=self.slots, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_init_worker, initargs=(self.device, self.threads, warm_up))
        # with "spawn" the pool starts a process per submit while none is idle: all of them now
        for _ in range(self.slots):
            self._pool.submit(_nothing)
        self._futures: dict[Any, int] = {}  # Future -> window index

    def describe(self) -> str:
        return (f"{self.slots} worker processes on this machine ({self.device}, {self.threads} torch "
                "threads each)")

    def submit(self, fn: Callable[..., BAOutcome], job: BAJob, progress=None) -> None:
        job = dataclasses.replace(job, device=self.device, threads=self.threads, capture_logs=True)
        self._futures[self._pool.submit(_process_job, fn, job)] = job.index

    def pending(self) -> int:
        return len(self._futures)

    def next_done(self) -> BAOutcome:
        """The next finished job (in completion order); a job that raised re-raises here."""
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        done, _ = wait(list(self._futures), return_when=FIRST_COMPLETED)
        fut = min(done, key=lambda f: self._futures[f])
        wi = self._futures.pop(fut)
        try:
            return fut.result()
        except BrokenProcessPool as e:
            raise ColmapVggtgsError(
                f"window {wi}: a bundle adjustment worker process died ({e}); finished submaps are saved "
                "in OUT/submaps, rerun with --resume to continue (or --set ba.processes=1; a script that "
                "calls reconstruct() needs its `if __name__ == \"__main__\":` guard)") from None

    def drain(self) -> None:
        """Wait for the jobs still in flight (they save their submaps), ignoring their errors."""
        from concurrent.futures import wait

        if self._futures:
            log.info("waiting for %d bundle adjustment job(s) still running so that their submaps are saved",
                     len(self._futures))
            wait(list(self._futures))
            self._futures.clear()

    def abort(self) -> None:
        """Stop at once (Ctrl-C, an unexpected error): the jobs are abandoned and the worker
        processes terminated (a worker turns a Ctrl-C into its job's result and would go on)."""
        for fut in self._futures:
            fut.cancel()
        self._futures.clear()
        procs = list((getattr(self._pool, "_processes", None) or {}).values())  # no public API before 3.14
        for proc in procs:
            proc.terminate()
        self._pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:  # one that ignores SIGTERM (stuck in a driver call) gets SIGKILL
            proc.join(timeout=5)
            if proc.exitcode is None:
                proc.kill()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._futures.clear()


def import_ray():
    """``ray``, or an :class:`InputError` saying how to install it."""
    try:
        import ray
    except ImportError as e:
        raise InputError(f"--workers > 1 and --ray-address need Ray, which is not installed ({e}); "
                         f"install it with: {INSTALL_HINT}") from None
    return ray


def ray_init_kwargs(workers: int, ray_address: Optional[str], gpus: int) -> dict[str, Any]:
    """Arguments of ``ray.init``: connect to ``ray_address``, or start a local cluster with
    ``workers`` CPUs (one per BA task) and the machine's ``gpus``."""
    if ray_address:
        return {"address": ray_address, "logging_level": logging.WARNING}
    kw: dict[str, Any] = {"num_cpus": int(workers), "include_dashboard": False, "logging_level": logging.WARNING}
    if gpus:
        kw["num_gpus"] = int(gpus)
    return kw


class RayExecutor:
    """BA jobs as Ray tasks: one GPU each on a CUDA run, one CPU each otherwise.

    Reuses a Ray session that is already initialised (a notebook, a test fixture), otherwise
    connects to ``ray_address`` or starts a local cluster, and shuts down what it started.
    At most ``capacity`` jobs are in flight (the task slots plus one queued prior, so a worker
    never waits for the frontend and the object store holds few priors).
    """

    in_process = False

    def __init__(self, workers: int, ray_address: Optional[str], device, max_retries: Optional[int] = None) -> None:
        import torch

        max_retries = MAX_RETRIES if max_retries is None else max_retries

        ray = import_ray()
        self._ray = ray
        self.gpu = getattr(device, "type", str(device)).startswith("cuda")
        self._owns = False
        if not ray.is_initialized():
            gpus = torch.cuda.device_count() if self.gpu else 0
            ray.init(**ray_init_kwargs(workers, ray_address, gpus))
            self._owns = True
        res = ray.cluster_resources()
        cluster_gpus, cluster_cpus = int(res.get("GPU", 0)), max(int(res.get("CPU", 1)), 1)
        if self.gpu and cluster_gpus < 1:
            self.close()
            raise InputError("the run's device is CUDA but the Ray cluster has no GPU; "
                             "use --device cpu or a cluster with GPUs")
        if ray_address and workers <= 1:  # an existing cluster: as many tasks as it has slots
            slots = cluster_gpus if self.gpu else cluster_cpus
        else:
            slots = min(workers, cluster_gpus) if self.gpu else workers
        self.slots = max(int(slots), 1)
        self.capacity = self.slots + 1
        cpus = cluster_cpus if ray_address else (os.cpu_count() or 1)
        self.threads = max(1, cpus // self.slots)
        # max_calls stays Ray's default (1 for GPU tasks): each GPU task gets a fresh worker, so
        # the GPU Ray assigned is the one CUDA sees (a reused worker keeps its first GPU).
        self._options = {"num_cpus": 1, "num_gpus": 1 if self.gpu else 0, "max_retries": int(max_retries),
                         "retry_exceptions": False}
        if not self._owns:
            self._where = "the Ray session already running in this process"
        else:
            self._where = f"the Ray cluster at {ray_address}" if ray_address else "a local Ray cluster"
        self._remote: dict[Callable, Any] = {}
        self._refs: dict[Any, int] = {}  # ObjectRef -> window index
        self.max_retries = int(max_retries)

    def describe(self) -> str:
        unit = "GPU" if self.gpu else f"CPU, {self.threads} torch threads"
        return f"{self._where}: {self.slots} BA task(s) at a time (one {unit} each), {self.max_retries} retries"

    def submit(self, fn: Callable[..., BAOutcome], job: BAJob, progress=None) -> None:
        remote = self._remote.get(fn)
        if remote is None:
            remote = self._remote[fn] = self._ray.remote(fn)
        job = dataclasses.replace(job, device="cuda" if self.gpu else "cpu", threads=self.threads,
                                  capture_logs=True)
        ref = remote.options(name=f"submap-{job.index:03d}", **self._options).remote(job)
        self._refs[ref] = job.index

    def pending(self) -> int:
        return len(self._refs)

    def next_done(self) -> BAOutcome:
        """The next finished job (in completion order). A task that raised re-raises its own
        exception here; one whose worker died more than ``max_retries`` times raises
        :class:`ColmapVggtgsError` (finished submaps are on disk: ``--resume`` continues)."""
        ray = self._ray
        ready, _ = ray.wait(list(self._refs), num_returns=1)
        ref = ready[0]
        wi = self._refs.pop(ref)
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as e:
            cause = getattr(e, "cause", None)
            if isinstance(cause, Exception):
                raise cause from None
            raise
        except ray.exceptions.RayError as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            raise ColmapVggtgsError(
                f"window {wi}: the Ray worker running its bundle adjustment failed {self.max_retries + 1} times "
                f"({type(e).__name__}: {first}); finished submaps are saved in OUT/submaps, "
                "rerun with --resume to continue") from None

    def drain(self) -> None:
        """Wait for the jobs still in flight (they save their submaps), ignoring their errors."""
        if self._refs:
            log.info("waiting for %d bundle adjustment task(s) still running so that their submaps are saved",
                     len(self._refs))
            self._ray.wait(list(self._refs), num_returns=len(self._refs))
            self._refs.clear()

    def close(self) -> None:
        for ref in list(self._refs):
            try:
                self._ray.cancel(ref, force=True)
            except Exception:  # already finished or gone: nothing to cancel
                pass
        self._refs.clear()
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
            self._owns = False


def local_processes(setting: int, device) -> int:
    """BA processes for ``ba.processes`` = ``setting`` on ``device`` (0: automatic)."""
    if int(setting) > 0:
        return int(setting)
    return AUTO_GPU_PROCESSES if getattr(device, "type", str(device)).startswith("cuda") else 1


def make_executor(workers: int = 1, ray_address: Optional[str] = None, device="cpu",
                  max_retries: Optional[int] = None, processes: int = 1,
                  warm_up: Optional[tuple[BASettings, int, int]] = None):
    """Ray for ``workers > 1`` or a ``ray_address`` (``max_retries``: Ray retries of a task
    whose worker died, default ``MAX_RETRIES``); otherwise ``processes`` local worker processes
    (:class:`LocalProcessExecutor`, ``warm_up``: (settings, width, height) of their GPU
    warm-up), or in process for one."""
    if int(workers) < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    if int(workers) == 1 and not ray_address:
        if int(processes) > 1:
            return LocalProcessExecutor(int(processes), device, warm_up=warm_up)
        return InProcessExecutor()
    return RayExecutor(int(workers), ray_address, device, max_retries=max_retries)


# ---------------------------------------------------------------------------------------------
# Finished submaps that stay on disk
# ---------------------------------------------------------------------------------------------
class SubmapCache:
    """The last ``capacity`` submaps read back from their folders (least recently used out)."""

    def __init__(self, capacity: int = CACHE_SIZE) -> None:
        import threading

        self.capacity = max(int(capacity), 1)
        self._items: OrderedDict[Path, SubmapResult] = OrderedDict()
        self._lock = threading.RLock()  # the alignment prefetch thread reads submaps too
        self.loads = 0  # folders read so far (tests and logs)

    def get(self, folder: Path) -> SubmapResult:
        folder = Path(folder)
        with self._lock:
            res = self._items.get(folder)
            if res is not None:
                self._items.move_to_end(folder)
                return res
            from .mapping.store import load_submap

            res = load_submap(folder)
            self.loads += 1
            self.put(folder, res)
            return res

    def put(self, folder: Path, res: SubmapResult) -> None:
        with self._lock:
            self._items[Path(folder)] = res
            self._items.move_to_end(Path(folder))
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def stored(self, res: SubmapResult, folder: Path) -> "StoredSubmap":
        """A :class:`StoredSubmap` for ``res`` (full or header) saved in ``folder``."""
        return StoredSubmap(res, folder, self)


class StoredSubmap(SubmapResult):
    """A :class:`~colmap_vggtgs.types.SubmapResult` whose ``gaussians`` and ``depth`` are read
    from ``folder`` (``OUT/submaps/NNN``) when accessed, through a shared :class:`SubmapCache`.

    Every other field is held in memory. The heavy fields are read-only: consumers (alignment,
    tracking, export) only read them, and a change would be lost when the entry is evicted.
    """

    def __init__(self, header: SubmapResult, folder: Path, cache: SubmapCache) -> None:
        for f in dataclasses.fields(SubmapResult):
            if f.name not in _HEAVY:
                object.__setattr__(self, f.name, getattr(header, f.name))
        object.__setattr__(self, "folder", Path(folder))
        object.__setattr__(self, "_cache", cache)

    @property
    def gaussians(self):  # type: ignore[override]
        return self._cache.get(self.folder).gaussians

    @property
    def depth(self):  # type: ignore[override]
        return self._cache.get(self.folder).depth

    def load(self) -> SubmapResult:
        """The full result as saved."""
        return self._cache.get(self.folder)

    def __repr__(self) -> str:
        return f"StoredSubmap(index={self.index}, frames={len(self.frame_indices)}, folder={str(self.folder)!r})"

    __eq__ = object.__eq__  # the dataclass equality would read both maps from disk
    __hash__ = object.__hash__
