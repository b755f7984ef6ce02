"""The pipeline: :func:`reconstruct` runs the stages of VGGT-GS SLAM one after the other.

==============  ============================================  =====================================
stage           call                                          artefact
==============  ============================================  =====================================
1. frames       :func:`~colmap_vggtgs.io.read_frames`          ``FrameSource``: frames, loaders
2. windows      :func:`select_windows`                         ``WindowFeed``: keyframes, S+O windows
3. submaps      :class:`~colmap_vggtgs.runtime.SubmapScheduler`  submaps: prior + joint BA per window
4. alignment    :func:`align_submaps`                          ``world_from_submap``: GNA, loops, pose graph
4b. global BA   :func:`adjust_globally` (``global_ba.enabled``)  re-anchored submaps, adjusted keyframes
5. tracking     :func:`track_all_frames`                       ``cam_from_world`` of every frame
6. export       :func:`~colmap_vggtgs.export.export_run`       the run folder and its summary
==============  ============================================  =====================================

Each call takes the artefacts before it and returns its own. What runs alongside what (BA
worker processes, Ray, the alignment prefetch, tracking ahead on a GPU, the GPU warm-up) lives
in the objects these calls use and in :mod:`colmap_vggtgs.runtime` (docs/design.md). The run
folder (``OUT/run.json`` stage by stage, resume from ``OUT/keyframes.json`` and
``OUT/submaps/NNN``) is :mod:`colmap_vggtgs.runfolder`.
"""

from __future__ import annotations

import logging
import time
from contextlib import ExitStack, closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch

from . import runfolder
from .align.global_ba import refine_submap_transforms
from .align.sequence import AlignmentPrefetch, align_sequence
from .config import Settings, settings_for_device
from .errors import InputError, OptimizationError
from .export import export_run, shared_camera, start_export
from .frontend import Frontend, make_frontend
from .geometry import Sim3
from .io import FrameSource, read_frames
from .keyframes import iter_keyframes
from .runtime.executors import Executor, LocalProcessExecutor, local_processes, make_executor
from .runtime.progress import Progress, Timer, WarmUp, run_log
from .runtime.scheduler import SubmapScheduler
from .submaps import WindowFeed, make_windows
from .tracking import InteriorTracker, follow_keyframes, keyframe_poses_from_submaps, track_frames
from .types import Frame, SubmapResult

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What :func:`reconstruct` returns: the run folder and the run summary (the content of
    ``OUT/summary.json``; the CLI prints it with ``exporters.report.format_summary_table``)."""

    out_dir: Path
    summary: dict[str, Any]


def resolve_device(name: str) -> torch.device:
    """``"auto"`` -> CUDA when available, else the CPU; InputError for CUDA without a GPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda was requested but no CUDA device is available; use --device cpu or auto")
    return torch.device(name)


def reconstruct(input_path: Path, out_dir: Path, settings: Settings, *, overwrite: bool = False,
                resume: bool = False, progress: bool = True, user_keys: Optional[set] = None,
                workers: int = 1, ray_address: Optional[str] = None,
                frontend: Optional[Frontend] = None) -> RunResult:
    """Run the whole pipeline on ``input_path`` and write the run folder ``out_dir``.

    ``user_keys``: the ``(section, key)`` settings the user set (a CLI run; the CPU settings
    leave them alone); ``workers`` / ``ray_address``: bundle adjustment as Ray tasks;
    ``frontend``: a :class:`~colmap_vggtgs.frontend.Frontend` to use instead of the one
    ``settings.frontend`` selects (library use and tests).
    """
    input_path, out_dir = Path(input_path), Path(out_dir)
    if not input_path.exists():
        raise InputError(f"input {input_path} does not exist")
    if frontend is not None and not isinstance(frontend, Frontend):
        raise TypeError(f"frontend must subclass colmap_vggtgs.frontend.Frontend, got {type(frontend).__name__}")
    t_start = time.perf_counter()
    with runfolder.EarlyLog() as early:  # the request is checked before OUT is created or touched
        runfolder.check_output_path(out_dir)
        device = resolve_device(settings.device)
        settings = settings_for_device(settings, device.type, user_keys)
        runfolder.check_run_options(settings, workers=workers, ray_address=ray_address,
                                    frontend_given=frontend is not None)
        source = read_frames(input_path, settings.input)  # 1. frames
    with runfolder.open_run(out_dir, input_path, overwrite=overwrite, resume=resume, fingerprint=source.fingerprint(),
                            settings_dict=settings.to_dict()) as state, \
            run_log(out_dir) as log_file, ExitStack() as running:  # closes what the run started, whatever happens
        early.replay(log_file)
        timer = Timer(cuda=device.type == "cuda")
        timer.add("read_frames", early.seconds)
        if state.get("settings_hash") and resume:
            log.info("resuming the run in %s", out_dir)
        torch.manual_seed(settings.seed)
        np.random.seed(settings.seed)
        runfolder.write_config(out_dir, settings.to_yaml())
        runfolder.update_state(out_dir, input=str(input_path.resolve()), complete=False, stage="frames",
                               device=str(device))

        frames = source.frames
        executor = running.enter_context(closing(start_executor(settings, device, source, out_dir, resume,
                                                                workers, ray_address)))
        warm = start_warm_up(settings, device, source, executor)
        log.info("%d frames from %s at working resolution %dx%d", len(frames), input_path, *source.size)

        # 2. keyframes and windows
        feed = running.enter_context(closing(select_windows(frames, source, settings, out_dir, resume, progress,
                                                            timer)))
        runfolder.update_state(out_dir, stage="submaps", num_frames=len(frames))
        if warm is not None and not isinstance(executor, LocalProcessExecutor):
            warm.join(timer)  # what is left of it after frames and keyframes

        # 3. priors + submap BA, with retrieval features and sequential GNA started alongside
        tracker = running.enter_context(closing(track_ahead(frames, source, settings, device)))
        with closing(AlignmentPrefetch(settings)) as prefetch:
            stage = SubmapScheduler(frames, source, feed, settings, device, out_dir, executor=executor, timer=timer,
                                    frontend=frontend, resume=resume, progress=progress, prefetch=prefetch,
                                    tracker=tracker.tracker,
                                    on_first_wait=warm.start if warm is not None else None).run()
            submaps, events = stage.submaps, stage.events
            frontend_name = stage.frontend_name or state.get("frontend", "")
            feed.join()
            if feed.busy_seconds:
                timer.timings["keyframes_task_total"] = feed.busy_seconds
            runfolder.update_state(out_dir, num_keyframes=len(feed.keyframes), num_windows=feed.total)
            if not submaps:
                raise OptimizationError("no window could be reconstructed (see run.log): "
                                        "the frontend failed on every window")
            # On a GPU the export's pose-free first part (OUT/images, the undistorted images warped
            # on COLMAP's threads) runs on the CPU cores that alignment and tracking leave idle.
            started = None
            if device.type == "cuda":
                with timer.stage("export_start"):
                    started = running.enter_context(closing(start_export(
                        out_dir, frames, submaps, settings, tuple(source.original_size), source.load_original,
                        events)))

            # 4. alignment, loops, pose graph
            if warm is not None:
                warm.join(timer)
            runfolder.update_state(out_dir, stage="alignment")
            with timer.stage("alignment"):
                world_from_submap, align_report = align_submaps(submaps, source, settings, device, frontend_name,
                                                                frontend, prefetch)
        timer.timings["alignment_prefetch_task_total"] = prefetch.busy_seconds
        adjusted: dict[int, np.ndarray] = {}
        if settings.global_ba.enabled:
            runfolder.update_state(out_dir, stage="global_ba")
            with timer.stage("global_ba"):
                world_from_submap, adjusted = adjust_globally(submaps, world_from_submap, source, settings,
                                                              align_report, feed.keyframes)

        # 5. every frame's pose
        runfolder.update_state(out_dir, stage="tracking")
        with timer.stage("tracking"):
            interior = tracker.finish(timer)
            cam_from_world, kf_cam_from_world, kf_indices = track_all_frames(
                frames, source, submaps, world_from_submap, settings, device, progress, interior, adjusted)

        # 6. export
        runfolder.update_state(out_dir, stage="export")
        with timer.stage("export"):
            summary = export_run(out_dir=out_dir, input_path=input_path, frames=frames,
                                 load_image=source.load_original, submaps=submaps,
                                 world_from_submap=world_from_submap, cam_from_world=cam_from_world,
                                 keyframe_indices=kf_indices, settings=settings, events=events,
                                 align_report=align_report, timings=timer.timings,
                                 elapsed=time.perf_counter() - t_start, device=str(device),
                                 original_size=tuple(source.original_size), frontend=frontend_name or "",
                                 started=started)
        if timer.cuda:
            runfolder.update_state(out_dir, gpu_peak_mib=timer.gpu_peak_mib)
        runfolder.mark_complete(out_dir)
        return RunResult(out_dir, summary)


# ---------------------------------------------------------------------------------------------
# The stages, in the order reconstruct() calls them
# ---------------------------------------------------------------------------------------------
def start_executor(settings: Settings, device: torch.device, source: FrameSource, out_dir: Path, resume: bool,
                   workers: int = 1, ray_address: Optional[str] = None) -> Executor:
    """Where the submap bundle adjustments will run (``ba.processes``, ``workers``,
    ``ray_address``); local worker processes start now and warm up while keyframes are selected."""
    local = workers == 1 and not ray_address
    processes = local_processes(settings.ba.processes, device) if local else 1
    if processes > 1 and resume and runfolder.every_submap_saved(out_dir, len(source.frames)):
        processes = 1  # a re-export: no bundle adjustment left to run
    return make_executor(workers, ray_address, device, processes=processes, warm_up=(settings.ba, *source.size))


def start_warm_up(settings: Settings, device: torch.device, source: FrameSource,
                  executor: Executor) -> Optional[WarmUp]:
    """This process's GPU warm-up (None on the CPU). With the BA in this process (or on Ray)
    it starts at once, beside the keyframe selection; with local BA workers this process needs
    the GPU only from the alignment on, and its warm-up (much Python, holding the interpreter
    lock) waits until the driver only waits for priors (docs/design.md)."""
    if device.type != "cuda":
        return None
    warm = WarmUp(device, settings, source.size)
    if not isinstance(executor, LocalProcessExecutor):
        warm.start()
    return warm


def select_windows(frames: list[Frame], source: FrameSource, settings: Settings, out_dir: Path, resume: bool,
                   progress: bool, timer: Timer) -> WindowFeed:
    """The keyframes and their S+O windows as a :class:`~colmap_vggtgs.submaps.WindowFeed`:
    from ``OUT/keyframes.json`` when resuming, else selected on a thread when the frames can be
    read in any order (``frontend.overlap``: the first windows' priors start while the rest of
    the sequence is read), else here, in full. ``OUT/keyframes.json`` is written once every
    frame is read; the ``keyframes`` stage lasts until the first window is known."""
    kf_state = runfolder.load_keyframes(out_dir, len(frames)) if resume else None
    if kf_state:
        feed = WindowFeed(kf_state["windows"])
        feed.keyframes = kf_state["keyframes"]
        log.info("resume: %d keyframes and %d windows from %s", len(feed.keyframes), feed.total,
                 out_dir / "keyframes.json")
        return feed
    with timer.stage("keyframes"):  # streamed: until the first window is known
        feed = select_keyframes(frames, source, settings, out_dir, progress,
                                stream=source.random_access and settings.frontend.overlap)
        feed.get(0)
    return feed


def select_keyframes(frames: list[Frame], source: FrameSource, settings: Settings, out_dir: Path, progress: bool,
                     stream: bool) -> WindowFeed:
    """Keyframe selection as a :class:`~colmap_vggtgs.submaps.WindowFeed`, on a thread when
    ``stream``, else here, in full; writes ``OUT/keyframes.json`` when every frame is read."""

    def keyframes():
        loader = source.sequential_loader(frames)  # decodes the next frames meanwhile
        try:
            with Progress(progress, len(frames), "keyframes") as bar:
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


class TrackAhead:
    """The interior non-keyframes of each finished submap tracked during the submap stage
    (``tracker``: an :class:`~colmap_vggtgs.tracking.InteriorTracker`, or None: not here)."""

    def __init__(self, tracker: Optional[InteriorTracker]) -> None:
        self.tracker = tracker

    def finish(self, timer: Timer) -> Optional[dict]:
        """What was tracked (``InteriorTracker.results``), None without a tracker."""
        if self.tracker is None:
            return None
        interior = self.tracker.results()
        self.tracker.close()
        timer.timings["tracking_ahead_task_total"] = self.tracker.busy_seconds
        return interior

    def close(self) -> None:
        if self.tracker is not None:
            self.tracker.close()


def track_ahead(frames: list[Frame], source: FrameSource, settings: Settings, device: torch.device) -> TrackAhead:
    """On a GPU this process mostly waits for its BA workers: each finished submap's interior
    non-keyframes (which depend on that submap alone) are tracked meanwhile. Not for a video,
    whose decoder reads in order, and not on the CPU, where tracking would take the BA's cores."""
    if device.type == "cuda" and settings.tracking.enabled and source.random_access:
        return TrackAhead(InteriorTracker(frames, source.load, settings.tracking, device))
    return TrackAhead(None)


def align_submaps(submaps: list[SubmapResult], source: FrameSource, settings: Settings, device,
                  frontend_name: str, frontend: Optional[Frontend] = None,
                  prefetch: Optional[AlignmentPrefetch] = None) -> tuple[list[Sim3], dict]:
    """world_from_submap for every submap: sequential GNA edges + verified loops + pose graph.

    ``frontend``: the prior provider the caller passed to :func:`reconstruct`, if any; a VGGT
    loop bridge reuses it (it may hold weights ``settings.frontend`` cannot resolve).
    """
    cache: dict[str, Frontend] = {} if frontend is None else {"f": frontend}

    def factory() -> Optional[Frontend]:
        if frontend_name != "vggt":
            return None
        if "f" not in cache:
            cache["f"] = make_frontend(settings.frontend, device)
        return cache["f"]

    return align_sequence(submaps, source, settings, device, frontend_factory=factory, prefetch=prefetch)


def adjust_globally(submaps: list[SubmapResult], world_from_submap: list[Sim3], source: FrameSource,
                    settings: Settings, align_report: dict,
                    keyframes: Sequence[int] = ()) -> tuple[list[Sim3], dict[int, np.ndarray]]:
    """world_from_submap re-anchored on a global keyframe bundle adjustment (align.global_ba)
    and the adjusted keyframe poses (cam_from_world [4, 4] by frame index; empty with
    ``global_ba.rigid_submaps``); its report goes into ``align_report["global_ba"]``. With
    ``global_ba.register_unheld_keyframes`` the ``keyframes`` that no submap holds (a failed
    window's) are registered into it too."""
    log.info("global keyframe bundle adjustment (global_ba.enabled; SIFT tracks over the keyframes)")
    unheld = []
    if settings.global_ba.register_unheld_keyframes:
        held = {int(fi) for sm in submaps for fi in sm.frame_indices}
        unheld = [int(k) for k in keyframes if int(k) not in held]
    world, report, adjusted = refine_submap_transforms(submaps, world_from_submap, source, shared_camera(submaps),
                                                       settings.global_ba, extra_frames=unheld)
    align_report["global_ba"] = report
    return world, ({} if settings.global_ba.rigid_submaps else adjusted)


def track_all_frames(frames: list[Frame], source: FrameSource, submaps: list[SubmapResult],
                     world_from_submap: list[Sim3], settings: Settings, device, progress: bool,
                     interior: Optional[dict] = None, adjusted: Optional[dict[int, np.ndarray]] = None
                     ) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """cam_from_world [N, 4, 4] (world frame) for every frame, the keyframes' [K, 4, 4] and their
    frame indices [K] (each keyframe once; the overlap keyframe keeps its earlier submap's pose).

    ``interior``: the submaps' interior frames tracked earlier (``InteriorTracker.results``);
    ``adjusted``: the global BA's keyframe poses, which the keyframes take and the other frames
    follow (``tracking.follow_keyframes``)."""
    kf_pose = keyframe_poses_from_submaps(submaps, world_from_submap, earlier=True)
    kf_indices = sorted(kf_pose)
    with Progress(progress, len(frames) - len(kf_indices), "tracking") as bar:
        cam_from_world = track_frames(frames, source.load, kf_pose, submaps, world_from_submap,
                                      settings.tracking, device, progress=bar.update, interior=interior)
    if adjusted:
        cam_from_world = follow_keyframes(frames, cam_from_world, submaps, world_from_submap, adjusted)
        kf_pose = {i: adjusted.get(i, T) for i, T in kf_pose.items()}
    kf_cam_from_world = np.stack([kf_pose[i] for i in kf_indices])
    return cam_from_world, kf_cam_from_world, kf_indices
