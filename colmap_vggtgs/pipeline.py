"""Wires the stages together; owns the run folder and resume.

Each stage is one entry function in its own module; this file only passes
results from one to the next (STYLE.md habit 1) and decides what to skip when
resuming from ``OUT/submaps/NNN``.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from . import runfolder
from .camera import Camera
from .config import PRESETS, Settings
from .errors import ColmapVggtgsError, FrontendError, InputError, OptimizationError
from .geometry import Sim3
from .types import Frame, SubmapResult

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    out_dir: Path
    summary: dict[str, Any]
    summary_table: str


@dataclass
class _Timer:
    """Wall time per stage (seconds, summed over calls) and, when CUDA is in use, the peak
    GPU memory allocated while each stage ran (MiB, max over calls)."""

    timings: dict[str, float] = field(default_factory=dict)
    gpu_peak_mib: dict[str, float] = field(default_factory=dict)
    cuda: bool = False

    @contextmanager
    def stage(self, name: str):
        if self.cuda:
            import torch

            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0
            if self.cuda:
                import torch

                peak = torch.cuda.max_memory_allocated() / 2**20
                self.gpu_peak_mib[name] = max(self.gpu_peak_mib.get(name, 0.0), peak)


def resolve_device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda was requested but no CUDA device is available; use --device cpu or auto")
    return torch.device(name)


# CPU-appropriate settings applied when the run is on the CPU (--device cpu, or --device auto
# on a machine without a GPU), for every key the user did not set explicitly (a preset's
# values are not the user's: --preset paper on a CPU still runs CPU-sized). They are the
# default preset's budgets, which were sized for the 2-core CPU first and then measured best
# on the GPU too, with the CPU's tracking batch (the CPU renders frame after frame: a bigger
# batch saves it nothing).
CPU_AUTO = {**PRESETS["default"], "tracking": {**PRESETS["default"]["tracking"], "batch_size": 8}}


def adapt_settings_for_cpu(settings: Settings, user_keys: set[tuple[str, str]]) -> Settings:
    ov: dict[str, dict] = {}
    for section, values in CPU_AUTO.items():
        for k, v in values.items():
            if (section, k) not in user_keys:
                ov.setdefault(section, {})[k] = v
    if not ov:
        return settings
    log.info("running on the CPU: using CPU settings %s (override any with --set or --config)",
             ", ".join(f"{s}.{k}={v}" for s, d in ov.items() for k, v in d.items()))
    return settings.merged(ov)


class _Progress:
    """A tqdm bar that stages call as ``update(n)`` (increment) or ``update(done, total)``."""

    def __init__(self, enabled: bool, total: Optional[int], desc: str):
        import sys

        from tqdm import tqdm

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

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.bar.close()


def _progress(enabled: bool, total: Optional[int], desc: str) -> _Progress:
    return _Progress(enabled, total, desc)


def reconstruct(input_path: Path, out_dir: Path, settings: Settings, *, overwrite: bool = False,
                resume: bool = False, progress: bool = True, user_keys: Optional[set] = None,
                workers: int = 1, ray_address: Optional[str] = None, frontend=None) -> RunResult:
    """Run the whole pipeline on ``input_path`` and write the run folder ``out_dir``.

    ``frontend``: a prior provider object (``infer(frames, images) -> WindowPrior``) to use
    instead of the one ``settings.frontend`` selects (library use and tests).
    """
    import torch

    input_path = Path(input_path)
    out_dir = Path(out_dir)
    if not input_path.exists():
        raise InputError(f"input {input_path} does not exist")
    timer = _Timer()
    t_start = time.perf_counter()
    executor = None  # local BA worker processes (ba.processes), shut down when the run ends
    started = None  # export.ExportStart of a GPU run: the export's first part, begun after the BA
    tracker = None  # tracking.InteriorTracker of a GPU run: tracking during the submap stage
    feed = None  # submaps.WindowFeed: the windows, possibly while keyframes are still selected
    state = runfolder.prepare(out_dir, input_path, overwrite=overwrite, resume=resume)
    file_handler = _attach_run_log(out_dir)
    try:
        device = resolve_device(settings.device)
        timer.cuda = device.type == "cuda"
        # --device auto without a GPU, or a CLI run with --device cpu (library callers who pass
        # explicit settings with device "cpu" and no user_keys get exactly those settings)
        if device.type == "cpu" and (settings.device == "auto" or user_keys is not None):
            settings = adapt_settings_for_cpu(settings, user_keys or set())
        if state.get("settings_hash") and resume:
            log.info("resuming the run in %s", out_dir)
        torch.manual_seed(settings.seed)
        np.random.seed(settings.seed)
        runfolder.write_config(out_dir, settings.to_yaml())
        runfolder.update_state(out_dir, input=str(input_path.resolve()), complete=False, stage="frames",
                               device=str(device))

        # 1. frames --------------------------------------------------------------------------
        from .io import read_frames

        with timer.stage("read_frames"):
            source = read_frames(input_path, settings.input)
        # local BA worker processes start (and warm up) now, while keyframes are selected
        from . import distributed

        local = workers == 1 and not ray_address
        processes = distributed.local_processes(settings.ba.processes, device) if local else 1
        if processes > 1 and not (resume and runfolder.every_submap_saved(out_dir, len(source.frames))):
            executor = distributed.LocalProcessExecutor(processes, device, warm_up=(settings.ba, *source.size))
        # With the BA in this process the GPU warms up here while keyframes are selected
        # (started during the frame listing it slowed that down 5x on an H100 box). With BA
        # workers this process needs the GPU only from the alignment on, and its warm-up (much
        # Python: it holds the interpreter lock) waits until this thread only waits for priors:
        # during the keyframes it held them up 4 -> 11 s on an H200 box, and the loading of the
        # windows' images 2.8 -> 8.9 s on an H100 box.
        warm = _WarmUp(device, settings, source.size) if device.type == "cuda" else None
        if warm is not None and executor is None:
            warm.start()
        frames: list[Frame] = source.frames
        log.info("%d frames from %s at working resolution %dx%d", len(frames), input_path, *source.size)

        # 2. keyframes and windows ---------------------------------------------------------
        from .submaps import WindowFeed

        kf_path = out_dir / "keyframes.json"
        kf_state = runfolder.load_keyframes(out_dir, len(frames)) if resume else None
        if kf_state:
            feed = WindowFeed(kf_state["windows"])
            feed.keyframes = kf_state["keyframes"]
            log.info("resume: %d keyframes and %d windows from %s", len(feed.keyframes), feed.total, kf_path)
        else:
            with timer.stage("keyframes"):  # streamed: until the first window is known
                feed = _select_keyframes(frames, source, settings, out_dir, progress,
                                         stream=source.random_access and settings.frontend.overlap)
                feed.get(0)
        runfolder.update_state(out_dir, stage="submaps", num_frames=len(frames))

        if warm is not None and executor is None:
            warm.join(timer)  # what is left of it after frames and keyframes
        # 3. priors + submap BA (retrieval features and sequential GNA start alongside) ----------
        from .align.sequence import AlignmentPrefetch

        prefetch = AlignmentPrefetch(settings)
        # On a GPU this process only waits for its BA workers: each finished submap's interior
        # non-keyframes are tracked meanwhile (they depend on that submap alone). Not for a
        # video, whose decoder reads in order (the windows' frames are read meanwhile).
        if device.type == "cuda" and settings.tracking.enabled and source.random_access:
            from .tracking import InteriorTracker

            tracker = InteriorTracker(frames, source.load, settings.tracking, device)
        try:
            submaps, events, frontend_name = _run_submaps(frames, source, feed, settings, device, out_dir,
                                                          resume, progress, timer, workers=workers,
                                                          ray_address=ray_address, frontend=frontend,
                                                          prefetch=prefetch, executor=executor,
                                                          on_first_wait=warm.start if warm is not None else None,
                                                          tracker=tracker)
            frontend_name = frontend_name or state.get("frontend", "")
            feed.join()
            if feed.busy_seconds:
                timer.timings["keyframes_task_total"] = feed.busy_seconds
            runfolder.update_state(out_dir, num_keyframes=len(feed.keyframes), num_windows=feed.total)
            if not submaps:
                raise OptimizationError("no window could be reconstructed (see run.log): "
                                        "the frontend failed on every window")

            # On a GPU run the export's pose-free first part (OUT/images, the undistorted images
            # warped on COLMAP's threads) starts now, on the CPU cores that the alignment and the
            # tracking leave idle. Not on the CPU: there the tracking uses every core.
            if device.type == "cuda":
                from .export import start_export

                with timer.stage("export_start"):
                    started = start_export(out_dir, frames, submaps, settings, tuple(source.original_size),
                                           source.load_original, events)

            # 4. alignment, loops, pose graph -------------------------------------------------
            if warm is not None:
                warm.join(timer)
            runfolder.update_state(out_dir, stage="alignment")
            with timer.stage("alignment"):
                world_from_submap, align_report = _align_submaps(submaps, source, settings, device,
                                                                 frontend_name, frontend, prefetch)
        finally:
            prefetch.close()
            timer.timings["alignment_prefetch_task_total"] = prefetch.busy_seconds
        if settings.global_ba.enabled:
            runfolder.update_state(out_dir, stage="global_ba")
            with timer.stage("global_ba"):
                world_from_submap, adjusted = _global_ba(submaps, world_from_submap, source, settings, align_report,
                                                         feed.keyframes)
        else:
            adjusted = {}

        # 5. every-frame poses ------------------------------------------------------------------
        runfolder.update_state(out_dir, stage="tracking")
        with timer.stage("tracking"):
            interior = None
            if tracker is not None:
                interior = tracker.results()
                tracker.close()
                timer.timings["tracking_ahead_task_total"] = tracker.busy_seconds
            cam_from_world, kf_cam_from_world, kf_indices = _all_frame_poses(
                frames, source, submaps, world_from_submap, settings, device, progress, interior, adjusted)

        # 6. export --------------------------------------------------------------------------
        runfolder.update_state(out_dir, stage="export")
        with timer.stage("export"):
            summary = _export(out_dir, input_path, frames, source, submaps, world_from_submap, cam_from_world,
                              kf_indices, kf_cam_from_world, settings, events, align_report, timer,
                              time.perf_counter() - t_start, device, frontend_name, started)
        if timer.cuda:
            runfolder.update_state(out_dir, gpu_peak_mib=timer.gpu_peak_mib)
        runfolder.mark_complete(out_dir)
        from .exporters.report import format_summary_table

        return RunResult(out_dir, summary, format_summary_table(summary))
    finally:
        if feed is not None:
            feed.close()
        if tracker is not None:
            tracker.close()
        if started is not None:
            started.close()  # a run that stopped before its export leaves no undistortion running
        if executor is not None:
            executor.close()
        logging.getLogger("colmap_vggtgs").removeHandler(file_handler)
        file_handler.close()


# ---------------------------------------------------------------------------------------------
def _select_keyframes(frames, source, settings: Settings, out_dir: Path, progress: bool, stream: bool):
    """Keyframe selection as a ``submaps.WindowFeed``: on a thread when ``stream`` (the first
    windows' priors start while the rest of the sequence is read), else here, in full.
    ``OUT/keyframes.json`` is written once every frame is read."""
    from .keyframes import iter_keyframes
    from .submaps import WindowFeed, make_windows

    def keyframes():
        loader = source.sequential_loader(frames)  # decodes the next frames meanwhile
        try:
            with _progress(progress, len(frames), "keyframes") as bar:
                yield from iter_keyframes(frames, loader, settings.keyframes, progress=bar.update)
        finally:
            loader.close()

    def on_done(keyframes: list[int], windows: list[list[int]]) -> None:
        if len(keyframes) < 2:
            raise InputError(f"fewer than two usable keyframes ({len(keyframes)}) in {len(frames)} frames: "
                             "the camera must move; give more frames or a video with motion")
        runfolder.write_keyframes(out_dir, len(frames), keyframes, windows)
        log.info("%d keyframes in %d windows", len(keyframes), len(windows))

    if stream:
        return WindowFeed.start(keyframes, settings.windows, on_done)
    kf = list(keyframes())
    windows = make_windows(kf, settings.windows)
    on_done(kf, windows)
    feed = WindowFeed(windows)
    feed.keyframes = kf
    return feed


def _attach_run_log(out_dir: Path) -> logging.Handler:
    h = logging.FileHandler(out_dir / "run.log", mode="a", encoding="utf-8")
    h.setLevel(logging.DEBUG)
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("colmap_vggtgs")
    root.addHandler(h)
    if root.level == logging.NOTSET or root.level > logging.DEBUG:
        root.setLevel(logging.DEBUG)
    return h


class _WarmUp:
    """This process's GPU warm-up (CUDA context, kernel compilation: a tiny BA at the working
    size ``(W, H)``) on a background thread; best effort (a failure is logged, the first GPU
    stage then pays the cost itself). :meth:`start` runs it once, :meth:`join` waits for what
    is left of it as the ``warm_up`` stage."""

    def __init__(self, device, settings: Settings, size: tuple[int, int]) -> None:
        self._args = (device, settings.ba, *size)
        self._thread = None
        self._joined = False

    def _run(self) -> None:
        from .mapping.ba import warm_up

        try:
            log.debug("GPU warm-up took %.1f s", warm_up(*self._args))
        except Exception as e:  # noqa: BLE001 - never fatal
            log.debug("GPU warm-up failed (%s)", e)

    def start(self) -> None:
        import threading

        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="colmap-vggtgs-warm-up", daemon=True)
            self._thread.start()

    def join(self, timer: _Timer) -> None:
        if self._thread is not None and not self._joined:
            with timer.stage("warm_up"):
                self._thread.join()
            self._joined = True


def _run_submaps(frames, source, feed, settings: Settings, device, out_dir: Path, resume: bool,
                 progress: bool, timer: _Timer, workers: int = 1, ray_address=None, frontend=None,
                 prefetch=None, executor=None, on_first_wait: Optional[Callable[[], None]] = None,
                 tracker=None):
    """Priors on the driver, bundle adjustment through an executor (in process; local worker
    processes, ``executor``, a ``distributed.LocalProcessExecutor`` started by the caller; or
    Ray tasks with ``workers > 1`` / ``ray_address``: the frontend of window i+1 runs while the
    BA of window i does). ``feed`` (a ``submaps.WindowFeed``) gives the windows, possibly
    while keyframes are still being selected. Finished submaps come back as ``distributed.StoredSubmap``s: their
    Gaussians and depth stay in ``OUT/submaps/NNN`` until a later stage reads them.
    ``prefetch`` (an ``AlignmentPrefetch``) is told every window's images and outcome, and
    ``tracker`` (a ``tracking.InteriorTracker``) is given every finished submap;
    ``on_first_wait`` is called once, when this thread first waits for a prior after the
    keyframe selection ended."""
    from . import distributed
    from .frontend import make_frontend
    from .mapping.store import load_submap

    cache = distributed.SubmapCache()
    done: dict[int, SubmapResult] = {}
    events: list[dict] = []
    sub_root = out_dir / "submaps"
    sub_root.mkdir(exist_ok=True)
    if executor is None:
        executor = distributed.make_executor(workers, ray_address, device)
    worker_peaks: dict[str, float] = {}
    if not executor.in_process:
        log.info("bundle adjustment on %s", executor.describe())
    overall = _progress(progress and not executor.in_process, feed.total, "BA tasks")
    expected = False  # told prefetch how many windows there are

    def collect(out: "distributed.BAOutcome") -> None:
        wi = out.index
        for level, name, message in out.logs:  # a Ray worker's log lines, into run.log
            logging.getLogger(name).log(level, "%s", message)
        if not executor.in_process:
            log.info("window %d: bundle adjustment finished on %s in %.1f s", wi, out.worker, out.seconds)
            timer.timings["ba_task_total"] = timer.timings.get("ba_task_total", 0.0) + out.seconds
            if out.gpu_peak_mib:  # each worker process's peak, summed: what they can hold at once
                worker_peaks[out.worker] = max(worker_peaks.get(out.worker, 0.0), out.gpu_peak_mib)
                timer.gpu_peak_mib["ba_workers"] = sum(worker_peaks.values())
            overall.update(1)
        if out.kind == "ba_failure":
            log.warning("window %d: bundle adjustment failed (%s); skipped", wi, out.message)
            events.append({"window": wi, "kind": "ba_failure", "message": out.message})
            if prefetch is not None:
                prefetch.resolve(wi, None)
            return
        if out.kind != "ok":
            log.warning("window %d is degenerate: %s", wi, out.message)
            events.append({"window": wi, "kind": out.kind, "message": out.message})
        folder = Path(out.folder)
        if not folder.is_dir():
            raise InputError(f"window {wi}: the worker {out.worker} wrote its submap to {folder}, which this "
                             "machine cannot see: with a multi-machine Ray cluster the output folder must be "
                             "on a filesystem shared by every node")
        done[wi] = cache.stored(out.header, folder)
        if prefetch is not None:
            prefetch.resolve(wi, done[wi])
        if tracker is not None:
            tracker.add(done[wi])
        runfolder.update_state(out_dir, submaps_done=len(done), last_window=wi)

    def note_total() -> None:
        nonlocal expected
        if not expected and feed.total is not None:
            expected = True
            overall.update(overall.bar.n, feed.total)
            if prefetch is not None:
                prefetch.expect(feed.total)

    def resumed(wi: int) -> bool:
        """Whether window ``wi``'s submap was loaded from an earlier run (``resume``)."""
        folder = sub_root / f"{wi:03d}"
        if not (resume and folder.is_dir()):
            return False
        try:
            done[wi] = cache.stored(load_submap(folder), folder)
        except Exception as e:  # a damaged folder is recomputed, not fatal
            log.warning("submap %d in %s could not be loaded (%s); recomputing it", wi, folder, e)
            return False
        if prefetch is not None:
            prefetch.resolve(wi, done[wi])
        if tracker is not None:
            tracker.add(done[wi])
        log.info("resume: submap %d loaded from %s", wi, folder)
        overall.update(1)
        return True

    next_window = 0  # the first window not yet taken from the feed
    NOT_YET = -1

    def take(block: bool) -> Optional[int]:
        """The next window to compute: its index, None when there is none left, or NOT_YET
        when it is not known yet and ``block`` is false."""
        nonlocal next_window
        while True:
            if not block and not feed.ready(next_window):
                return NOT_YET
            window = feed.get(next_window)
            note_total()
            if window is None:
                return None
            wi, next_window = next_window, next_window + 1
            if not resumed(wi):
                return wi

    # Frontends with ``submit`` (the COLMAP frontend: CPU work) compute the priors of the next
    # windows on their own threads while this thread runs the BA; ``ahead`` bounds the
    # windows (images and priors) held in memory. Their BA starts in the order the priors are
    # ready (a window whose SfM retries its mapping holds up only itself); every result is
    # the same in any order (each BA is seeded by its window, the frontend keeps window order).
    queue: deque = deque()
    ahead = 1

    def start_frontend() -> None:
        nonlocal frontend, ahead
        if frontend is None:
            with timer.stage("frontend_init"):
                frontend = make_frontend(settings.frontend, device)
            log.info("frontend: %s", frontend.name)
            runfolder.update_state(out_dir, frontend=frontend.name)
        if settings.frontend.overlap and callable(getattr(frontend, "submit", None)):
            if not executor.in_process and hasattr(frontend, "reserved_cores"):
                frontend.reserved_cores = executor.slots  # BA workers, one busy core each
            workers = max(1, int(getattr(frontend, "workers", 1)))
            ahead = workers + 1
            log.info("frontend: up to %d window(s) at a time, ahead of the bundle adjustment", workers)

    started = False

    def fill() -> None:
        """Take windows from the feed (waiting for one only when none is queued), load their
        images and submit them to the frontend, up to ``ahead`` at a time."""
        nonlocal started
        while len(queue) < ahead:
            wi = take(block=not queue)
            if wi is None or wi == NOT_YET:
                return
            if not started:
                start_frontend()
                started = True
            window = feed.get(wi)
            wframes = [frames[i] for i in window]
            with timer.stage("load_images"):
                images = source.load_many(wframes)
            if prefetch is not None:
                prefetch.add_images([f.index for f in wframes], images)
            fut = frontend.submit(wframes, images) if ahead > 1 else None
            queue.append((wi, wframes, images, fut))

    try:
        while True:
            fill()
            if not queue:
                break
            if on_first_wait is not None and feed.done:  # not beside the keyframe selection
                on_first_wait()
                on_first_wait = None
            with timer.stage("frontend"):  # with submit: the wait for the first prior ready
                if ahead == 1:
                    entry = queue.popleft()
                else:  # a prior, or (while the queue has room) the next window of the feed
                    wake = feed.changed(next_window) if len(queue) < ahead and not feed.done else None
                    entry = _first_ready(queue, wake)
            if entry is None:
                continue
            (wi, wframes, images, fut), entry = entry, None
            window = feed.get(wi)
            folder = sub_root / f"{wi:03d}"
            log.info("window %d/%s: %d keyframes (frames %d..%d)", wi + 1, feed.total or "?", len(window),
                     window[0], window[-1])
            try:
                with timer.stage("frontend"):
                    if fut is not None:
                        prior = fut.result()
                    else:
                        prior = _retry_on_oom(lambda: frontend.infer(wframes, images), _shrink_frontend(frontend),
                                              f"window {wi}: frontend")
            except FrontendError as e:
                log.warning("window %d: frontend failed (%s); its frames become non-keyframes", wi, e)
                events.append({"window": wi, "kind": "frontend_failure", "message": str(e)})
                if prefetch is not None:
                    prefetch.resolve(wi, None)
                overall.update(1)
                continue
            finally:
                del images, fut
            if prefetch is not None:
                prefetch.prior(wi, prior.frame_indices)
            if ahead > 1:
                fill()  # the next windows start before this one's BA
            with timer.stage("ba"):  # in process: the BA itself; Ray: waiting for a free slot
                while executor.pending() >= executor.capacity:
                    collect(executor.next_done())
            job = distributed.BAJob(index=wi, prior=prior, settings=settings.ba, seed=int(settings.seed),
                                    folder=str(folder), device=str(device))
            with timer.stage("ba"):
                with _progress(progress and executor.in_process, settings.ba.iterations,
                               f"BA {wi + 1}/{feed.total or '?'}") as bar:
                    executor.submit(distributed.run_ba_job, job, progress=bar.update)
            del prior, job
            while executor.in_process and executor.pending():
                collect(executor.next_done())
        with timer.stage("ba"):
            while executor.pending():
                collect(executor.next_done())
    except ColmapVggtgsError:
        executor.drain()  # tasks still running save their submaps, for --resume
        raise
    except BaseException:  # Ctrl-C or a bug: stop the BA workers now (finished submaps are kept)
        if callable(getattr(executor, "abort", None)):
            executor.abort()
        raise
    finally:
        queue.clear()
        if callable(getattr(frontend, "close", None)):
            frontend.close()
        if hasattr(frontend, "busy_seconds") and ahead > 1:
            timer.timings["frontend_task_total"] = float(frontend.busy_seconds)
        executor.close()
        overall.bar.close()
    events.sort(key=lambda e: e["window"])  # the in-process order, whatever the completion order
    submaps = [done[wi] for wi in sorted(done)]
    return submaps, events, (frontend.name if frontend is not None else None)


def _first_ready(queue: deque, wake=None):
    """Remove and return the entry of ``queue`` (``(window, frames, images, future)``) whose
    future finished first, waiting for one; the earliest window among those already done.
    None when the future ``wake`` completed first (nothing is removed)."""
    from concurrent.futures import FIRST_COMPLETED, wait

    if not any(e[3].done() for e in queue):
        wait([e[3] for e in queue] + ([wake] if wake is not None else []), return_when=FIRST_COMPLETED)
    entry = next((e for e in queue if e[3].done()), None)
    if entry is not None:
        queue.remove(entry)
    return entry


def _is_oom(e: BaseException) -> bool:
    import torch

    return isinstance(e, torch.cuda.OutOfMemoryError) or "out of memory" in str(e).lower()


def _retry_on_oom(fn: Callable, shrink: Callable[[], bool], what: str, attempts: int = 3):
    """Run ``fn``; on GPU out-of-memory free the cache, call ``shrink()`` (False: nothing
    left to shrink) and try again, logging each retry."""
    import torch

    for attempt in range(attempts + 1):
        try:
            return fn()
        except (RuntimeError, MemoryError) as e:
            if not _is_oom(e) or attempt == attempts:
                raise
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
            if not shrink():
                raise
            log.warning("%s ran out of GPU memory; retrying with smaller chunks (attempt %d)", what, attempt + 2)


def _shrink_frontend(frontend) -> Callable[[], bool]:
    def shrink() -> bool:
        st = getattr(frontend, "settings", None)
        if st is None or not hasattr(st, "vggt_chunk") or st.vggt_chunk <= 1:
            return False
        from dataclasses import replace

        frontend.settings = replace(st, vggt_chunk=max(1, st.vggt_chunk // 2))
        return True

    return shrink


def _shrink_ba(holder: list) -> Callable[[], bool]:
    """Halve the views rendered per iteration, then the Gaussian budget."""
    from dataclasses import replace

    def shrink() -> bool:
        st = holder[0]
        if st.views_per_iter == 0 or st.views_per_iter > 2:
            holder[0] = replace(st, views_per_iter=max(2, (st.views_per_iter or 8) // 2))
        elif st.max_gaussians > 50_000:
            holder[0] = replace(st, max_gaussians=st.max_gaussians // 2)
        else:
            return False
        return True

    return shrink


def _align_submaps(submaps: list[SubmapResult], source, settings: Settings, device, frontend_name: str,
                   frontend=None, prefetch=None):
    """world_from_submap for every submap: sequential GNA edges + verified loops + pose graph.

    ``frontend``: the prior provider the caller passed to :func:`reconstruct`, if any; a VGGT
    loop bridge reuses it (it may hold weights ``settings.frontend`` cannot resolve).
    """
    from .align.sequence import align_sequence

    cache: dict = {} if frontend is None else {"f": frontend}

    def factory():
        if frontend_name != "vggt":
            return None
        if "f" not in cache:
            from .frontend import make_frontend

            cache["f"] = make_frontend(settings.frontend, device)
        return cache["f"]

    return align_sequence(submaps, source, settings, device, frontend_factory=factory, prefetch=prefetch)


def _global_ba(submaps, world_from_submap, source, settings: Settings, align_report: dict, keyframes=()):
    """world_from_submap re-anchored on a global keyframe bundle adjustment (align.global_ba)
    and the adjusted keyframe poses (empty when it did not run or ``global_ba.rigid_submaps``);
    its report goes into ``align_report["global_ba"]``. With ``global_ba.register_unheld_keyframes``
    the ``keyframes`` that no submap holds (a failed window's) are registered into it too."""
    from .align.global_ba import refine_submap_transforms
    from .export import shared_camera

    log.info("global keyframe bundle adjustment (global_ba.enabled; SIFT tracks over the keyframes)")
    unheld = []
    if settings.global_ba.register_unheld_keyframes:
        held = {int(fi) for sm in submaps for fi in sm.frame_indices}
        unheld = [int(k) for k in keyframes if int(k) not in held]
    world, report, adjusted = refine_submap_transforms(submaps, world_from_submap, source, shared_camera(submaps),
                                                       settings.global_ba,
                                                       extra_frames=unheld)
    align_report["global_ba"] = report
    return world, ({} if settings.global_ba.rigid_submaps else adjusted)


def _all_frame_poses(frames, source, submaps, world_from_submap, settings: Settings, device, progress: bool,
                     interior=None, adjusted=None):
    """cam_from_world [N, 4, 4] for every frame, plus keyframe poses (each keyframe once);
    ``interior``: the submaps' interior frames tracked earlier (``InteriorTracker.results``);
    ``adjusted``: the global BA's keyframe poses, which the keyframes take and the other frames
    follow (``tracking.follow_keyframes``)."""
    from .tracking import follow_keyframes, keyframe_poses_from_submaps, track_frames

    # the overlap keyframe keeps its earlier submap's pose
    kf_pose = keyframe_poses_from_submaps(submaps, world_from_submap, earlier=True)
    kf_indices = sorted(kf_pose)

    with _progress(progress, len(frames) - len(kf_indices), "tracking") as bar:
        cam_from_world = track_frames(frames, source.load, kf_pose, submaps, world_from_submap,
                                      settings.tracking, device, progress=bar.update, interior=interior)
    if adjusted:
        cam_from_world = follow_keyframes(frames, cam_from_world, submaps, world_from_submap, adjusted)
        kf_pose = {i: adjusted.get(i, T) for i, T in kf_pose.items()}
    kf_cfw = np.stack([kf_pose[i] for i in kf_indices])
    return cam_from_world, kf_cfw, kf_indices


def _export(out_dir, input_path, frames, source, submaps, world_from_submap, cam_from_world, kf_indices,
            kf_cam_from_world, settings: Settings, events, align_report, timer: _Timer, elapsed: float, device,
            frontend_name: str, started=None):
    from .export import export_run

    return export_run(out_dir=out_dir, input_path=input_path, frames=frames, load_image=source.load_original,
                      submaps=submaps, world_from_submap=world_from_submap, cam_from_world=cam_from_world,
                      keyframe_indices=kf_indices, settings=settings, events=events, align_report=align_report,
                      timings=timer.timings, elapsed=elapsed, device=str(device),
                      original_size=tuple(source.original_size), frontend=frontend_name or "", started=started)
