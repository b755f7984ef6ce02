"""The submap stage's scheduler: priors on the driver, bundle adjustment through an executor.

Windows come from a :class:`~colmap_vggtgs.submaps.WindowFeed` (possibly while keyframes are
still being selected). For each window the scheduler loads its images, asks the frontend for
its prior, and hands the BA to an :class:`~.executors.Executor` (in process, local worker
processes, or Ray tasks: the frontend of window i+1 then runs while the BA of window i does).
A concurrent frontend (``Frontend.concurrent``, the COLMAP frontend) computes the priors of the
next windows on its own threads meanwhile; ``ahead`` bounds the windows (images and priors)
held in memory, and each BA starts in the order its prior is ready (a window whose SfM retries
its mapping holds up only itself). Every result is the same in any order: each BA is seeded by
its window, and the frontend keeps window order.

Finished submaps come back as :class:`~colmap_vggtgs.mapping.store.StoredSubmap`\\ s: their
Gaussians and depth stay in ``OUT/submaps/NNN`` until a later stage reads them.
"""

from __future__ import annotations

import logging
from collections import deque
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple, Optional

import numpy as np

from .. import runfolder
from ..align.sequence import AlignmentPrefetch
from ..config import Settings
from ..errors import ColmapVggtgsError, FrontendError, InputError
from ..frontend import Frontend, make_frontend
from ..mapping.store import SubmapCache, load_submap
from ..submaps import WindowFeed
from ..tracking import InteriorTracker
from ..types import Frame, SubmapResult, WindowPrior
from . import jobs
from .executors import Executor
from .oom import retry_on_oom
from .progress import Progress, Timer

log = logging.getLogger(__name__)


class Pending(NamedTuple):
    """A window taken from the feed whose prior is asked for (``prior``: None when the frontend
    computes it only when the window's turn comes)."""

    window: int
    frames: list[Frame]
    images: np.ndarray  # [S, H, W, 3] float32, working resolution
    prior: Optional["Future[WindowPrior]"]


@dataclass
class SubmapStageResult:
    """The submap stage's artefact: the finished submaps in window order, the windows that
    failed or are degenerate (``{"window", "kind", "message"}``, in window order) and the name
    of the frontend that ran (None: every submap was resumed)."""

    submaps: list[SubmapResult]
    events: list[dict]
    frontend_name: Optional[str]


class SubmapScheduler:
    """Runs the submap stage of one run; :meth:`run` returns its :class:`SubmapStageResult`.

    ``frontend``: the prior provider (None: ``make_frontend(settings.frontend)``, built when the
    first window needs it); ``executor``: where the BAs run (closed when :meth:`run` ends);
    ``prefetch`` is told every window's images and outcome, ``tracker`` is given every
    finished submap; ``on_first_wait`` is called once, when the driver first waits for a prior
    after the keyframe selection ended; ``resume``: windows whose ``OUT/submaps/NNN`` loads are
    not recomputed.
    """

    def __init__(self, frames: list[Frame], source, feed: WindowFeed, settings: Settings, device, out_dir: Path,
                 *, executor: Executor, timer: Timer, frontend: Optional[Frontend] = None, resume: bool = False,
                 progress: bool = True, prefetch: Optional[AlignmentPrefetch] = None,
                 tracker: Optional[InteriorTracker] = None,
                 on_first_wait: Optional[Callable[[], None]] = None) -> None:
        self.frames, self.source, self.feed = frames, source, feed
        self.settings, self.device, self.out_dir = settings, device, Path(out_dir)
        self.executor, self.timer, self.frontend = executor, timer, frontend
        self.resume, self.progress = resume, progress
        self.prefetch, self.tracker, self.on_first_wait = prefetch, tracker, on_first_wait
        self.sub_root = self.out_dir / "submaps"
        self.cache = SubmapCache()
        self.done: dict[int, SubmapResult] = {}  # window -> its finished (or resumed) submap
        self.events: list[dict] = []
        self.next_window = 0  # the first window not yet taken from the feed
        self.queue: deque[Pending] = deque()  # windows whose prior is asked for, in window order
        self.ahead = 1  # windows held in the queue at most (concurrent frontends: their capacity + 1)
        self.frontend_started = False
        self.total_known = False  # the prefetch and the overall bar know how many windows there are
        self.worker_peaks: dict[str, float] = {}  # BA worker -> its peak GPU memory (MiB)
        self.overall: Optional[Progress] = None

    # -- the loop ---------------------------------------------------------------------------------
    def run(self) -> SubmapStageResult:
        executor, timer = self.executor, self.timer
        self.sub_root.mkdir(exist_ok=True)
        if not executor.in_process:
            log.info("bundle adjustment on %s", executor.describe())
        self.overall = Progress(self.progress and not executor.in_process, self.feed.total, "BA tasks")
        try:
            while True:
                self._fill()
                if not self.queue:
                    break
                if self.on_first_wait is not None and self.feed.done:  # not beside the keyframe selection
                    self.on_first_wait()
                    self.on_first_wait = None
                with timer.stage("frontend"):  # with a concurrent frontend: the wait for the first prior ready
                    entry = self._next_ready()
                if entry is not None:
                    self._adjust(entry)
            with timer.stage("ba"):
                while executor.pending():
                    self._collect(executor.next_done())
        except ColmapVggtgsError:
            executor.drain()  # tasks still running save their submaps, for --resume
            raise
        except BaseException:  # Ctrl-C or a bug: stop the BA workers now (finished submaps are kept)
            executor.abort()
            raise
        finally:
            self.queue.clear()
            if self.frontend is not None:
                self.frontend.close()
                if self.ahead > 1:
                    timer.timings["frontend_task_total"] = float(self.frontend.busy_seconds)
            executor.close()
            self.overall.close()
        self.events.sort(key=lambda e: e["window"])  # the in-process order, whatever the completion order
        return SubmapStageResult([self.done[wi] for wi in sorted(self.done)], self.events,
                                 self.frontend.name if self.frontend is not None else None)

    def _adjust(self, entry: Pending) -> None:
        """Window ``entry``: its prior (waiting for it), then its BA handed to the executor."""
        executor, timer, settings = self.executor, self.timer, self.settings
        wi, wframes = entry.window, entry.frames
        window = self.feed.get(wi)
        log.info("window %d/%s: %d keyframes (frames %d..%d)", wi + 1, self.feed.total or "?", len(window),
                 window[0], window[-1])
        try:
            with timer.stage("frontend"):
                prior = self._prior(entry)
        except FrontendError as e:
            log.warning("window %d: frontend failed (%s); its frames become non-keyframes", wi, e)
            self.events.append({"window": wi, "kind": "frontend_failure", "message": str(e)})
            if self.prefetch is not None:
                self.prefetch.resolve(wi, None)
            self.overall.update(1)
            return
        if self.prefetch is not None:
            self.prefetch.prior(wi, prior.frame_indices)
        if self.ahead > 1:
            self._fill()  # the next windows start before this one's BA
        with timer.stage("ba"):  # in process: the BA itself; Ray: waiting for a free slot
            while executor.pending() >= executor.capacity:
                self._collect(executor.next_done())
        job = jobs.BAJob(index=wi, prior=prior, settings=settings.ba, seed=int(settings.seed),
                         folder=str(self.sub_root / f"{wi:03d}"), device=str(self.device))
        with timer.stage("ba"):
            with Progress(self.progress and executor.in_process, settings.ba.iterations,
                          f"BA {wi + 1}/{self.feed.total or '?'}") as bar:
                executor.submit(jobs.run_ba_job, job, progress=bar.update)
        del prior, job
        while executor.in_process and executor.pending():
            self._collect(executor.next_done())

    def _prior(self, entry: Pending) -> WindowPrior:
        if entry.prior is not None:
            return entry.prior.result()
        frontend = self.frontend
        return retry_on_oom(lambda: frontend.infer(entry.frames, entry.images), frontend.shrink,
                            f"window {entry.window}: frontend")

    # -- windows in -------------------------------------------------------------------------------
    def _fill(self) -> None:
        """Take windows from the feed (waiting for one only when none is queued), load their
        images and submit them to the frontend, up to ``ahead`` at a time."""
        while len(self.queue) < self.ahead:
            wi = self._take(block=not self.queue)
            if wi is None:
                return
            if not self.frontend_started:
                self._start_frontend()
                self.frontend_started = True
            wframes = [self.frames[i] for i in self.feed.get(wi)]
            with self.timer.stage("load_images"):
                images = self.source.load_many(wframes)
            if self.prefetch is not None:
                self.prefetch.add_images([f.index for f in wframes], images)
            fut = self.frontend.submit(wframes, images) if self.ahead > 1 else None
            self.queue.append(Pending(wi, wframes, images, fut))

    def _take(self, block: bool) -> Optional[int]:
        """The next window to compute; None when there is none left, or (``block`` false)
        when the next one is not known yet."""
        while True:
            if not block and not self.feed.ready(self.next_window):
                return None
            window = self.feed.get(self.next_window)
            self._note_total()
            if window is None:
                return None
            wi, self.next_window = self.next_window, self.next_window + 1
            if not self._resumed(wi):
                return wi

    def _next_ready(self) -> Optional[Pending]:
        """The queued window to compute next: the first one with a frontend that computes
        priors only on demand; otherwise the one whose prior is ready first, or None when,
        while the queue has room, the feed announced another window first."""
        if self.ahead == 1:
            return self.queue.popleft()
        feed = self.feed
        wake = feed.changed(self.next_window) if len(self.queue) < self.ahead and not feed.done else None
        return first_ready(self.queue, wake)

    def _start_frontend(self) -> None:
        if self.frontend is None:
            with self.timer.stage("frontend_init"):
                self.frontend = make_frontend(self.settings.frontend, self.device)
            log.info("frontend: %s", self.frontend.name)
            runfolder.update_state(self.out_dir, frontend=self.frontend.name)
        frontend = self.frontend
        if self.settings.frontend.overlap and frontend.concurrent:
            if not self.executor.in_process:
                frontend.reserved_cores = self.executor.slots  # BA workers, one busy core each
            workers = max(1, int(frontend.capacity))
            self.ahead = workers + 1
            log.info("frontend: up to %d window(s) at a time, ahead of the bundle adjustment", workers)

    def _note_total(self) -> None:
        if not self.total_known and self.feed.total is not None:
            self.total_known = True
            self.overall.update(self.overall.bar.n, self.feed.total)
            if self.prefetch is not None:
                self.prefetch.expect(self.feed.total)

    def _resumed(self, wi: int) -> bool:
        """Whether window ``wi``'s submap was loaded from an earlier run (``resume``)."""
        folder = self.sub_root / f"{wi:03d}"
        if not (self.resume and folder.is_dir()):
            return False
        try:
            self.done[wi] = self.cache.stored(load_submap(folder), folder)
        except Exception as e:  # a damaged folder is recomputed, not fatal
            log.warning("submap %d in %s could not be loaded (%s); recomputing it", wi, folder, e)
            return False
        self._finished(wi)
        log.info("resume: submap %d loaded from %s", wi, folder)
        self.overall.update(1)
        return True

    # -- submaps out ------------------------------------------------------------------------------
    def _collect(self, out: jobs.BAOutcome) -> None:
        wi = out.index
        for level, name, message in out.logs:  # a worker's log lines, into run.log
            logging.getLogger(name).log(level, "%s", message)
        if not self.executor.in_process:
            log.info("window %d: bundle adjustment finished on %s in %.1f s", wi, out.worker, out.seconds)
            self.timer.add("ba_task_total", out.seconds)
            if out.gpu_peak_mib:  # each worker process's peak, summed: what they can hold at once
                self.worker_peaks[out.worker] = max(self.worker_peaks.get(out.worker, 0.0), out.gpu_peak_mib)
                self.timer.gpu_peak_mib["ba_workers"] = sum(self.worker_peaks.values())
            self.overall.update(1)
        if out.kind == "ba_failure":
            log.warning("window %d: bundle adjustment failed (%s); skipped", wi, out.message)
            self.events.append({"window": wi, "kind": "ba_failure", "message": out.message})
            if self.prefetch is not None:
                self.prefetch.resolve(wi, None)
            return
        if out.kind != "ok":
            log.warning("window %d is degenerate: %s", wi, out.message)
            self.events.append({"window": wi, "kind": out.kind, "message": out.message})
        folder = Path(out.folder)
        if not folder.is_dir():
            raise InputError(f"window {wi}: the worker {out.worker} wrote its submap to {folder}, which this "
                             "machine cannot see: with a multi-machine Ray cluster the output folder must be "
                             "on a filesystem shared by every node")
        self.done[wi] = self.cache.stored(out.header, folder)
        self._finished(wi)
        runfolder.update_state(self.out_dir, submaps_done=len(self.done), last_window=wi)

    def _finished(self, wi: int) -> None:
        """Window ``wi``'s submap is in ``done``: the stages that work ahead get it."""
        if self.prefetch is not None:
            self.prefetch.resolve(wi, self.done[wi])
        if self.tracker is not None:
            self.tracker.add(self.done[wi])


def first_ready(queue: deque[Pending], wake: Optional[Future] = None) -> Optional[Pending]:
    """Remove and return the entry of ``queue`` whose prior finished first, waiting for one;
    the earliest window among those already done. None when the future ``wake`` completed
    first (nothing is removed)."""
    if not any(e.prior.done() for e in queue):
        wait([e.prior for e in queue] + ([wake] if wake is not None else []), return_when=FIRST_COMPLETED)
    entry = next((e for e in queue if e.prior.done()), None)
    if entry is not None:
        queue.remove(entry)
    return entry
