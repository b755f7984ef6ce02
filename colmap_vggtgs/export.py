"""Export stage (``export_run``): everything a finished run folder holds, written atomically.

Each writer writes to a temporary name and renames; ``OUT/COMPLETE`` is written by
the pipeline only after this returns.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np

from .camera import Camera
from .camera_fit import consensus_camera, refit_camera
from .config import Settings
from .geometry import Sim3
from .sfm.model import SparseModel
from .io.atomic import atomic_write_json
from . import runfolder
from .exporters.calibration import write_calibration
from .exporters.colmap_model import colmap_frames_model, write_colmap_model
from .exporters.images import link_images
from .exporters.ply import write_gaussians_ply
from .exporters.sparse_model import write_sparse_model
from .exporters.report import make_summary, report_figures, write_report
from .exporters.trajectory import write_trajectories
from .exporters.undistort import UndistortedWriter
from .tracking import submap_for_frame
from .types import Frame, Gaussians, SubmapResult

log = logging.getLogger(__name__)


def frame_submap_assignment(frames: Sequence[Frame], submaps: Sequence[SubmapResult]) -> np.ndarray:
    """[N] index into ``submaps`` of the local submap of each frame, the one tracking used
    (:func:`~colmap_vggtgs.tracking.submap_for_frame`)."""
    return np.array([submap_for_frame(i, submaps) for i in range(len(frames))], dtype=np.int64)


def shared_camera(submaps: Sequence[SubmapResult]) -> Camera:
    """The sequence's shared camera at the working resolution: the consensus of the submaps'
    refined calibrations (of the successful ones, if any)."""
    good = [s.camera for s in submaps if s.status == "ok"] or [s.camera for s in submaps]
    return consensus_camera(good)


def export_camera(submaps: Sequence[SubmapResult], model: str) -> tuple[Camera, float]:
    """The sequence's shared camera at the working resolution, fit to the COLMAP model."""
    cam = shared_camera(submaps)
    if model == "OPENCV":
        return refit_camera(cam, ("k3",))
    return cam, 0.0


@dataclass
class ExportStart:
    """What the export needs of the submaps alone, done before the poses are final
    (:func:`start_export`): the shared camera, the cameras written (one, or one per submap with
    each frame's index), and the undistorted images under way (None: not written)."""

    camera: Camera
    refit_rms: float
    cameras: Any  # the Camera, or a list of per-submap Cameras
    assignment: Optional[np.ndarray]  # [N] camera index of each frame (per-submap cameras)
    undistort: Any = None  # exporters.undistort.UndistortedWriter, or None

    def close(self) -> None:
        """Cancel the undistortion if it has not finished (a run that stops before its export)."""
        if self.undistort is not None:
            self.undistort.close()


def start_export(out_dir: Path, frames: list[Frame], submaps: list[SubmapResult], settings: Settings,
                 original_size: tuple[int, int], load_image: Callable, events: list[dict],
                 sparse: Optional[SparseModel] = None) -> ExportStart:
    """The export's first part, which depends on the submaps' cameras and not on the poses:
    the shared camera, ``OUT/images``, and the undistorted images, warped by COLMAP on a
    background thread (the undistorted model follows ``OUT/sparse/0`` in :func:`export_run`).
    ``sparse``: the final adjustment's model, whose camera is the one exported (else the
    submaps' consensus).

    The pipeline calls it once the bundle adjustments are done on a GPU run, so the warping
    uses the CPU cores that the alignment and the tracking leave idle."""
    ex = settings.export
    model = ex.camera_model
    if sparse is not None:  # the camera of the adjustment that posed the frames (RADIAL: exact in OPENCV)
        camera, refit_rms = sparse.camera.scaled(submaps[0].camera.width, submaps[0].camera.height), 0.0
    else:
        camera, refit_rms = export_camera(submaps, model)
    link_images(out_dir, frames, copy=ex.copy_images, load_image=load_image)
    if sparse is not None:
        cam_arg, assignment = sparse.camera.scaled(*original_size), None
    elif ex.per_submap_cameras:
        cams = []
        for s in submaps:
            c = s.camera
            cams.append(refit_camera(c, ("k3",))[0] if model == "OPENCV" else c)
        cam_arg: Any = cams
        assignment = frame_submap_assignment(frames, submaps)
    else:
        cam_arg, assignment = camera, None
    undistort = None
    if ex.undistorted:  # it takes longest (on 2 cores it is the export's critical path)
        # the undistorted images depend on the cameras alone: the poses are placeholders here
        # (write_colmap_model checks the real ones; the model written is the final one)
        in_model = frames if sparse is None else model_frames(frames, sparse)
        placeholder = np.broadcast_to(np.eye(4), (len(in_model), 4, 4))
        frames_model = colmap_frames_model(in_model, placeholder, cam_arg, original_size, ex,
                                           camera_assignment=assignment)
        undistort = _start_undistorted(out_dir, frames_model, events)
    return ExportStart(camera, refit_rms, cam_arg, assignment, undistort)


def model_frames(frames: Sequence[Frame], sparse: SparseModel) -> list[Frame]:
    """The frames of ``frames`` that the model registered (the images of ``OUT/sparse/0``)."""
    registered = set(sparse.registered)
    return [f for f in frames if f.index in registered]


def export_run(*, out_dir: Path, input_path: Path, frames: list[Frame], load_image: Callable,
               submaps: list[SubmapResult], world_from_submap: list[Sim3], cam_from_world: np.ndarray,
               keyframe_indices: list[int], settings: Settings, events: list[dict], align_report: dict,
               timings: dict, elapsed: float, device: str, original_size: tuple[int, int],
               frontend: str = "", started: Optional[ExportStart] = None,
               sparse: Optional[SparseModel] = None, input_kind: str = "video") -> dict[str, Any]:
    """Write the model, PLY, undistorted set, images, trajectories, calibration and report.

    ``frames``/``cam_from_world``: every frame with a pose (the trajectories); ``sparse``: the
    final adjustment's model (camera, the poses of the frames it registered, measured tracks),
    written as ``OUT/sparse/0``; without it every frame is an image of the model and the points3D
    are the Gaussian centres the keyframes see
    (:func:`~colmap_vggtgs.exporters.colmap_model.write_colmap_model`).

    The undistorted images depend on the cameras alone, so COLMAP warps them on a background
    thread (its own C++ threads, the interpreter lock released) from the moment ``OUT/images``
    exists (:func:`start_export`; ``started``: its result, when the caller ran it earlier),
    while this thread chooses the points3D, writes the model, the PLY and the calibration and
    draws the report's figures; the undistorted model follows ``OUT/sparse/0``. The files are
    those of writing everything one after the other.
    """
    out_dir = Path(out_dir)
    ex = settings.export
    model = ex.camera_model
    if started is None:
        started = start_export(out_dir, frames, submaps, settings, original_size, load_image, events, sparse)
    camera, refit_rms, undistort = started.camera, started.refit_rms, started.undistort
    cam_arg, assignment = started.cameras, started.assignment
    if sparse is not None:  # the camera written is the model's (calibration.json and the summary too)
        camera = sparse.camera.scaled(camera.width, camera.height)

    try:
        # Keyframes observe the points3D (each with the depth rendered by the submap that posed it).
        owner: dict[int, tuple[int, int]] = {}
        for k, s in enumerate(submaps):
            for local, fi in enumerate(s.frame_indices):
                owner.setdefault(int(fi), (k, local))
        kf = [i for i in keyframe_indices if i in owner or sparse is not None]
        write_trajectories(out_dir, frames, cam_from_world, kf)

        loops = align_report.get("loops", [])
        cands = [{"query": r.get("query_submap"), "match": r.get("matched_submap"), "accepted": r.get("accepted"),
                  "loss": r.get("loss"), "log_scale": r.get("delta_s"), "reason": r.get("reason")} for r in loops]
        summary_args = dict(
            frames=len(frames), keyframes=len(keyframe_indices), submaps=submaps,
            loops_accepted=align_report.get("loops_accepted", 0), loops_rejected=align_report.get("loops_rejected", 0),
            loop_candidates=cands, camera=camera.scaled(*original_size), camera_model=model,
            timings={**timings, "total": elapsed}, cam_from_world=cam_from_world, keyframe_indices=kf)
        # The merged map in the world frame and the keyframes' depth in world units, in one pass
        # over the submaps: a StoredSubmap reads both from its folder through a cache of a few
        # submaps, so two passes read every submap twice.
        parts, depth_of = [], {}
        for k, (s, G) in enumerate(zip(submaps, world_from_submap)):
            parts.append(s.gaussians.transformed(G.s, G.R, G.t))
            if sparse is not None:
                continue  # the points3D come from the model's tracks, not from rendered depth
            depth = s.depth
            for i in kf:
                if owner[i][0] == k:
                    depth_of[i] = depth[owner[i][1]] * G.s
        gaussians_world = Gaussians.concatenate(parts) if parts else None

        if sparse is not None:
            info = write_sparse_model(out_dir, sparse, frames, original_size, camera_model=model, text=ex.text)
        else:
            depths = np.stack([depth_of[i] for i in kf])
            info = write_colmap_model(out_dir, frames, cam_from_world, cam_arg, gaussians_world,
                                      image_size=original_size, settings=ex, camera_assignment=assignment,
                                      keyframe_indices=kf, keyframe_depths=depths, seed=settings.seed)
        if undistort is not None:
            undistort.model_written(info.path, num_images=info.num_images, num_points3D=info.num_points3D)
        if gaussians_world is not None:
            write_gaussians_ply(out_dir / "gaussians.ply", gaussians_world)
        write_calibration(out_dir, camera, model, image_size=original_size, submaps=submaps)
        # the figures need none of what is still being written (matplotlib holds the lock, COLMAP doesn't)
        figures = report_figures(make_summary(**summary_args), out_dir)
        if undistort is not None:
            try:
                undistort.result()
            except Exception as e:  # the distorted model is the product; this is a convenience copy
                log.warning("could not write OUT/undistorted (%s)", e)
                events.append({"kind": "undistorted_failed", "message": str(e)})
    finally:
        if undistort is not None:
            undistort.close()  # cancels it if something above failed, and leaves no temporary

    summary = make_summary(
        **summary_args, model_info=info, input=str(input_path), output=str(out_dir), device=device,
        frontend=frontend, preset=settings.preset, elapsed=elapsed,
        warnings=[f"{e.get('kind')}: {e.get('message', '')}" for e in events],
    )
    summary["degenerate"] = summary.get("degenerate", []) + [
        {"submap": e.get("window"), "frames": "", "status": "failed", "message": e.get("message", "")}
        for e in events if e.get("kind") in ("frontend_failure", "ba_failure")]
    summary["alignment"] = {"sequential": align_report.get("sequential", []),
                            "breaks": align_report.get("breaks", []),
                            "pose_graph": align_report.get("pose_graph", {}),
                            "global_ba": align_report.get("global_ba", {"ran": False}),
                            # x_world = s R x_submap + t, for each OUT/submaps/NNN (NNN = submap)
                            "world_from_submap": [
                                {"submap": int(sub.index), "s": float(G.s), "R": np.asarray(G.R).tolist(),
                                 "t": np.asarray(G.t).tolist()} for sub, G in zip(submaps, world_from_submap)]}
    summary["export"] = {"camera_refit_rms_px": refit_rms, "image_size": list(original_size),
                         "points3D": "measured tracks" if sparse is not None else "Gaussian centres"}
    summary["input_kind"] = input_kind
    write_report(out_dir, summary, figures)
    atomic_write_json(out_dir / "summary.json", summary)
    runfolder.update_state(out_dir, timings={**timings, "total": elapsed}, frontend=frontend)
    return summary


def _start_undistorted(out_dir: Path, frames_model, events: list[dict]):
    """An UndistortedWriter started on ``frames_model``, or None (with a warning) if it cannot start."""
    try:
        return UndistortedWriter(out_dir, frames_model)
    except Exception as e:  # the distorted model is the product; this is a convenience copy
        log.warning("could not write OUT/undistorted (%s)", e)
        events.append({"kind": "undistorted_failed", "message": str(e)})
        return None
