"""The pipeline: :func:`reconstruct` runs the stages of VGGT-GS SLAM one after the other.

==============  ================================================  =================================
stage           call                                              artefact
==============  ================================================  =================================
1. frames       :func:`~colmap_vggtgs.io.read_frames`              ``FrameSource``: frames, loaders
   input kind   :func:`input_kind`                                 photos or video
2. windows      video: :func:`select_windows`                      ``WindowFeed``: keyframes, S+O windows
                photos: :func:`map_photo_set`, :func:`photo_windows`  one SfM model; covisible windows
3. submaps      :class:`~colmap_vggtgs.runtime.SubmapScheduler`      submaps: prior + joint BA per window
4. alignment    video: :func:`align_submaps`                       ``world_from_submap``: GNA, loops, pose graph
                photos: the model's frame                          (exact)
4b. global BA   :func:`adjust_globally` (``global_ba.enabled``)      re-anchored submaps, adjusted keyframes
5. tracking     video: :func:`track_all_frames`                    ``cam_from_world`` of every frame
5b. tracks      video: :func:`measure_tracks`                      the exported model: measured tracks
6. export       :func:`~colmap_vggtgs.export.export_run`           the run folder and its summary
==============  ================================================  =================================

A photo collection (``input.kind``; :mod:`colmap_vggtgs.input_kind`) is registered by one global
SfM (:mod:`colmap_vggtgs.sfm`): its camera, poses and tracks are what is exported, and its
submaps' Gaussians are fitted with those poses and that camera held. A video's submaps are
chained in time and aligned; its exported model takes the final poses and camera, with points3D
triangulated from SIFT matches over every frame.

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
from .camera import Camera
from .export import export_camera, export_run, shared_camera, start_export
from .frontend import Frontend, make_frontend
from .geometry import Sim3
from .input_kind import InputKind, detect_input_kind
from .io import FrameSource, read_frames
from .keyframes import iter_keyframes
from .runtime.executors import Executor, LocalProcessExecutor, local_processes, make_executor
from .runtime.progress import Progress, Timer, WarmUp, run_log
from .runtime.scheduler import SubmapScheduler
from .sfm import SparseModel, map_photos
from .sfm.priors import ModelPriors, covisible_windows
from .sfm.sequence import SequenceAdjustSettings, triangulate_sequence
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
        kind = input_kind(source, settings, frontend)
        runfolder.update_state(out_dir, input_kind=kind)
        executor = running.enter_context(closing(start_executor(settings, device, source, out_dir, resume,
                                                                workers, ray_address)))
        warm = start_warm_up(settings, device, source, executor)
        log.info("%d frames from %s at working resolution %dx%d", len(frames), input_path, *source.size)

        # 2. windows: keyframes in time (a video), or one SfM of every photo and windows of
        # photos that see the same points (photos: the submaps need no alignment then)
        sparse: Optional[SparseModel] = None
        if kind == "photos":
            runfolder.update_state(out_dir, stage="sfm")
            with timer.stage("sfm"):
                sparse = map_photo_set(frames, source, settings, out_dir, resume, progress)
            feed = photo_windows(sparse, settings)
            frontend = ModelPriors(sparse, source.size)
            settings = settings_for_photos(settings)
        else:
            feed = running.enter_context(closing(select_windows(frames, source, settings, out_dir, resume,
                                                                progress, timer)))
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
            export_frames = frames if sparse is None else [frames[i] for i in sparse.registered]
            started = None
            # (not when a global BA will refine the camera the undistortion depends on)
            camera_final = sparse is not None or not (settings.global_ba.enabled
                                                      and settings.global_ba.refine_calibration)
            if device.type == "cuda" and camera_final:
                with timer.stage("export_start"):
                    started = running.enter_context(closing(start_export(
                        out_dir, export_frames, submaps, settings, tuple(source.original_size),
                        source.load_original, events, sparse)))

            # 4. alignment, loops, pose graph (photos: the model's frame, exactly)
            if warm is not None:
                warm.join(timer)
            runfolder.update_state(out_dir, stage="alignment")
            with timer.stage("alignment"):
                if sparse is None:
                    world_from_submap, align_report = align_submaps(submaps, source, settings, device,
                                                                    frontend_name, frontend, prefetch)
                else:
                    world_from_submap = [frontend.world_from_submap(sm.frame_indices) for sm in submaps]
                    align_report = {"photos": sparse.report}
        timer.timings["alignment_prefetch_task_total"] = prefetch.busy_seconds
        adjusted: dict[int, np.ndarray] = {}
        if settings.global_ba.enabled and sparse is None:
            runfolder.update_state(out_dir, stage="global_ba")
            with timer.stage("global_ba"):
                world_from_submap, adjusted = adjust_globally(submaps, world_from_submap, source, settings,
                                                              align_report, feed.keyframes)

        # 5. every frame's pose (photos: the model's, every photo registered)
        runfolder.update_state(out_dir, stage="tracking")
        with timer.stage("tracking"):
            interior = tracker.finish(timer)
            if sparse is None:
                cam_from_world, kf_cam_from_world, kf_indices = track_all_frames(
                    frames, source, submaps, world_from_submap, settings, device, progress, interior, adjusted)
                export_frames = frames
            else:
                poses = sparse.cam_from_world()
                cam_from_world = np.stack([poses[f.index] for f in export_frames])
                kf_indices = list(range(len(export_frames)))

        # 5b. a video's points3D: measured tracks over every frame, with its final poses and camera
        if sparse is None and settings.export.measured_tracks:
            runfolder.update_state(out_dir, stage="tracks")
            with timer.stage("tracks"):
                sparse = measure_tracks(frames, source, submaps, world_from_submap, cam_from_world, kf_indices,
                                        settings, align_report, events)

        # 6. export
        runfolder.update_state(out_dir, stage="export")
        with timer.stage("export"):
            summary = export_run(out_dir=out_dir, input_path=input_path, frames=export_frames,
                                 load_image=source.load_original, submaps=submaps,
                                 world_from_submap=world_from_submap, cam_from_world=cam_from_world,
                                 keyframe_indices=kf_indices, settings=settings, events=events,
                                 align_report=align_report, timings=timer.timings,
                                 elapsed=time.perf_counter() - t_start, device=str(device),
                                 original_size=tuple(source.original_size), frontend=frontend_name or "",
                                 started=started, sparse=sparse, input_kind=kind)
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


def input_kind(source: FrameSource, settings: Settings, frontend: Optional[Frontend] = None) -> InputKind:
    """``input.kind``, or for ``auto`` what :func:`~colmap_vggtgs.input_kind.detect_input_kind`
    finds; a frontend passed in makes window priors, so ``auto`` is then a video."""
    kind, why = settings.input.kind, "input.kind"
    if kind == "auto":
        kind, why = ("video", "a frontend was passed in") if frontend is not None else \
            detect_input_kind(source, settings.keyframes)
    log.info("input: %s (%s)", kind, why)
    return kind


def map_photo_set(frames: list[Frame], source: FrameSource, settings: Settings, out_dir: Path, resume: bool,
                  progress: bool) -> SparseModel:
    """One SfM of every photo (``OUT/sfm``; reused when resuming a run that saved it)."""
    folder = out_dir / "sfm"
    if resume and (folder / "model.json").is_file():
        try:
            model = SparseModel.load(folder)
            if set(model.frame_of_image.values()) <= {f.index for f in frames}:
                log.info("resume: the photo SfM from %s (%d photos registered)", folder, len(model.registered))
                return model
        except Exception as e:  # a damaged model is recomputed, not fatal
            log.warning("the photo SfM in %s could not be loaded (%s); recomputing it", folder, e)
    import tempfile

    with tempfile.TemporaryDirectory(prefix=".sfm-", dir=out_dir) as work, \
            Progress(progress, 5, "photo SfM") as bar:
        model = map_photos(frames, source, settings.sfm, Path(work), progress=bar.update, seed=settings.seed)
    model.save(folder)
    return model


def photo_windows(model: SparseModel, settings: Settings) -> WindowFeed:
    """The registered photos in windows of at most ``windows.size`` that see the same points."""
    windows = covisible_windows(model, settings.windows.size, min_size=2)
    feed = WindowFeed(windows)
    feed.keyframes = sorted(model.registered)
    log.info("%d photos registered in %d window(s) of sizes %s", len(model.registered), len(windows),
             [len(w) for w in windows])
    return feed


def settings_for_photos(settings: Settings) -> Settings:
    """The Gaussian BA of a photo collection holds the poses and the camera of the SfM model
    (the exported ones): the splats are fitted to the model that is written."""
    return settings.merged({"ba": {"refine_poses": "off", "optimize_calibration": False,
                                   "optimize_distortion": False},
                            "gna": {"enabled": False}, "loops": {"enabled": False}})


def video_camera(submaps: list[SubmapResult], settings: Settings, align_report: dict) -> Camera:
    """The camera a video exports, at the input resolution: the global BA's when it refined one
    (the camera its keyframe poses were adjusted with), else the submaps' consensus refit to
    ``export.camera_model``."""
    gba = align_report.get("global_ba") or {}
    cam = gba.get("camera") if gba.get("ran") and settings.global_ba.refine_calibration else None
    if cam:
        return Camera.from_colmap(cam["model"], int(cam["width"]), int(cam["height"]), cam["params"])
    camera, _ = export_camera(submaps, settings.export.camera_model)
    return camera


def measure_tracks(frames: list[Frame], source: FrameSource, submaps: list[SubmapResult],
                   world_from_submap: list[Sim3], cam_from_world: np.ndarray, keyframe_indices: list[int],
                   settings: Settings, align_report: dict, events: list[dict]) -> Optional[SparseModel]:
    """The exported model of a video: every frame's final pose and the exported camera, with
    points3D triangulated from SIFT matches (:func:`~colmap_vggtgs.sfm.sequence.triangulate_sequence`).
    None, with a warning, when nothing triangulates (the points3D are then Gaussian centres)."""
    import tempfile

    ex = settings.export
    camera = video_camera(submaps, settings, align_report).scaled(*source.original_size)
    poses = {int(f.index): cam_from_world[k] for k, f in enumerate(frames)}
    kf = {int(i): poses[int(i)] for i in keyframe_indices}
    from .align.global_ba import keyframe_pairs

    pairs = keyframe_pairs(kf, ex.track_neighbours, 0, 1.0, camera, {})
    st = SequenceAdjustSettings(max_features=ex.track_features, frame_partners=ex.track_partners,
                                seed=settings.seed)
    try:
        with tempfile.TemporaryDirectory(prefix="colmap_vggtgs_tracks_") as work:
            model = triangulate_sequence(frames, source, poses, camera, sorted(kf), pairs, st, Path(work))
    except Exception as e:  # noqa: BLE001 - the Gaussian-centre points remain as a fallback
        log.warning("measured tracks failed (%s: %s); points3D are Gaussian centres", type(e).__name__, e)
        events.append({"kind": "tracks_failed", "message": str(e)})
        return None
    align_report["tracks"] = model.report
    return model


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
