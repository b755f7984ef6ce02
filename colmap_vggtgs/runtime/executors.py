"""Where submap bundle adjustment runs: in this process, in worker processes of this machine,
or as Ray tasks on GPUs and machines.

Once a window's prior exists, its bundle adjustment is independent of every other window's
(paper: submaps are optimised separately and aligned afterwards). The driver keeps the
frontend (it may hold a GPU model), the run folder and the pose graph; it hands each BA to an
:class:`Executor` (:func:`make_executor` picks one):

- ``workers=1``, no ``ray_address`` and one BA process (``ba.processes``; automatic: one on
  the CPU): :class:`InProcessExecutor` runs the BA on the spot, with its per-iteration
  progress bar. Ray is not imported.
- ``workers=1``, no ``ray_address`` and several BA processes (automatic on CUDA:
  ``AUTO_GPU_PROCESSES``): :class:`LocalProcessExecutor`, worker processes of this machine
  sharing its GPU, started (and warmed up) before the keyframes are selected. A submap BA
  iteration at the working size is bound by the host's kernel launches, so one process
  leaves the GPU mostly idle.
- ``workers>1`` or a ``ray_address``: :class:`RayExecutor` submits each BA as a Ray task
  (``num_gpus=1`` when the run's device is CUDA, one CPU otherwise), so the frontend of window
  i+1 runs on the driver while the BA of window i runs on a worker. A task whose worker dies
  (process crash, node lost, killed for memory) is retried by Ray up to ``MAX_RETRIES`` times.

Each job is :func:`~colmap_vggtgs.runtime.jobs.run_ba_job`; it writes its submap folder itself.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import os
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Optional

import torch

from ..config import BASettings
from ..errors import ColmapVggtgsError, InputError
from ..mapping.ba import warm_up as warm_up_ba
from .jobs import BAJob, BAOutcome

log = logging.getLogger(__name__)

AUTO_GPU_PROCESSES = 4  # ba.processes = 0 on CUDA: worker processes sharing the GPU (docs/experiments.md)
MAX_RETRIES = 3  # Ray retries of a BA task whose worker died (not of exceptions it raised)
INSTALL_HINT = "pip install colmap-vggtgs[distributed]"

JobFn = Callable[..., BAOutcome]


class Executor:
    """Runs :class:`BAJob`\ s and hands their :class:`BAOutcome`\ s back.

    The driver submits while ``pending() < capacity``, and collects with :meth:`next_done`
    (completion order). Subclasses implement :meth:`submit`, :meth:`pending` and
    :meth:`next_done`; the other hooks default to doing nothing.
    """

    in_process: bool = False  # jobs run inside submit(), in this process (progress bars per iteration)
    capacity: int = 1  # jobs in flight before the driver must collect one
    slots: int = 1  # jobs that run at the same time (one busy core or GPU each)

    def describe(self) -> str:
        """Where the jobs run, for the log."""
        return type(self).__name__

    def submit(self, fn: JobFn, job: BAJob, progress: Optional[Callable[[int], object]] = None) -> None:
        """Start ``fn(job)`` (``progress``: per-iteration callback, in process only)."""
        raise NotImplementedError

    def pending(self) -> int:
        """Jobs submitted and not yet collected."""
        raise NotImplementedError

    def next_done(self) -> BAOutcome:
        """The next finished job (waits for one); a job that raised re-raises here."""
        raise NotImplementedError

    def drain(self) -> None:
        """Wait for the jobs still in flight (they save their submaps), ignoring their errors."""

    def abort(self) -> None:
        """Stop at once (Ctrl-C, an unexpected error); :meth:`close` follows."""

    def close(self) -> None:
        """Release the workers (idempotent)."""


class InProcessExecutor(Executor):
    """``workers=1``: each job runs when it is submitted, in this process (no Ray)."""

    in_process = True
    capacity = 1

    def __init__(self) -> None:
        self._done: deque[BAOutcome] = deque()

    def describe(self) -> str:
        return "in process"

    def submit(self, fn: JobFn, job: BAJob, progress: Optional[Callable[[int], object]] = None) -> None:
        self._done.append(fn(job, progress=progress))

    def pending(self) -> int:
        return len(self._done)

    def next_done(self) -> BAOutcome:
        return self._done.popleft()

    def drain(self) -> None:
        self._done.clear()


def _init_worker(device: str, threads: int, warm_up: Optional[tuple[BASettings, int, int]]) -> None:
    """Initialiser of a :class:`LocalProcessExecutor` worker: threads, logging, GPU warm-up."""
    torch.set_num_threads(max(1, int(threads)))
    # log records travel back with each outcome (capture_logs); none goes to this stderr
    logging.getLogger("colmap_vggtgs").addHandler(logging.NullHandler())
    logging.getLogger("colmap_vggtgs").propagate = False
    if warm_up is not None and device.startswith("cuda"):
        settings, width, height = warm_up
        try:  # the CUDA context, gsplat's extension, the Triton kernels (from the on-disk cache)
            warm_up_ba(device, settings, width, height)
        except Exception:  # noqa: BLE001 - best effort: the first job pays for it (or reports the error)
            pass


def _nothing() -> None:
    """A job that only makes the pool start a worker process."""


def _process_job(fn: JobFn, job: BAJob) -> BAOutcome:
    """One job in a worker process: its outcome carries the job's peak GPU memory, and the
    worker hands its cached GPU memory back afterwards (the processes share one GPU)."""
    cuda = job.device.startswith("cuda")
    if cuda:
        torch.cuda.reset_peak_memory_stats(torch.device(job.device))
    out = fn(job)
    if cuda:
        out.gpu_peak_mib = torch.cuda.max_memory_allocated(torch.device(job.device)) / 2**20
        torch.cuda.empty_cache()
    return out


class LocalProcessExecutor(Executor):
    """BA jobs in ``processes`` worker processes of this machine (no Ray), all on the run's
    device.

    On a GPU one submap BA iteration is bound by the host's kernel launches, so several
    processes keep one GPU busy where one cannot (docs/design.md). The workers start at once (``spawn``: a CUDA parent cannot fork)
    and warm up (CUDA context, compiled kernels) while the driver selects keyframes; each job
    is seeded by its window as in process, so the results do not depend on which worker ran it
    or in what order. A worker that dies (killed for memory, a crash) ends the run with an
    error saying that the finished submaps are kept for ``--resume``.
    """

    in_process = False

    def __init__(self, processes: int, device, warm_up: Optional[tuple[BASettings, int, int]] = None,
                 threads: Optional[int] = None) -> None:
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

    def submit(self, fn: JobFn, job: BAJob, progress=None) -> None:
        job = dataclasses.replace(job, device=self.device, threads=self.threads, capture_logs=True)
        self._futures[self._pool.submit(_process_job, fn, job)] = job.index

    def pending(self) -> int:
        return len(self._futures)

    def next_done(self) -> BAOutcome:
        """The next finished job (in completion order); a job that raised re-raises here."""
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


class RayExecutor(Executor):
    """BA jobs as Ray tasks: one GPU each on a CUDA run, one CPU each otherwise.

    Reuses a Ray session that is already initialised (a notebook, a test fixture), otherwise
    connects to ``ray_address`` or starts a local cluster, and shuts down what it started.
    At most ``capacity`` jobs are in flight (the task slots plus one queued prior, so a worker
    never waits for the frontend and the object store holds few priors).
    """

    in_process = False

    def __init__(self, workers: int, ray_address: Optional[str], device, max_retries: Optional[int] = None) -> None:
        max_retries = MAX_RETRIES if max_retries is None else max_retries

        ray = import_ray()
        self._ray = ray
        self.gpu = str(device).startswith("cuda")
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
        self._remote: dict[JobFn, Any] = {}
        self._refs: dict[Any, int] = {}  # ObjectRef -> window index
        self.max_retries = int(max_retries)

    def describe(self) -> str:
        unit = "GPU" if self.gpu else f"CPU, {self.threads} torch threads"
        return f"{self._where}: {self.slots} BA task(s) at a time (one {unit} each), {self.max_retries} retries"

    def submit(self, fn: JobFn, job: BAJob, progress=None) -> None:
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
    return AUTO_GPU_PROCESSES if str(device).startswith("cuda") else 1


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
