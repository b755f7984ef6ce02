"""The final adjustment of a video: keyframe tracks adjusted together, then every other frame
registered against them.

The SLAM stages give every keyframe a pose in one world. Here SIFT features (COLMAP, at the
input resolution) are matched between keyframes (their neighbours in the sequence and the later
ones that see the same scene), triangulated with those poses and the run's camera, and adjusted
with the shared camera (:func:`~colmap_vggtgs.sfm.calibrate.adjust_model`). Each other frame is
then matched with the keyframes nearest it in time and posed by absolute pose against their
triangulated points (COLMAP's LO-RANSAC with refinement, the model's camera held); its matches
extend the tracks, and one more adjustment moves every pose. Frames that find too few
correspondences keep the pose they came with (``unregistered`` in the report).

The model that comes out is what the run exports: camera, poses and points3D from the same
adjustment, every track a measured keypoint.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..camera import Camera
from ..types import Frame
from .calibrate import AdjustSettings, adjust_model
from .model import SparseModel
from .workspace import (Workspace, colmap_output_to, cpu_threads, extract_features, init_database, make_workspace,
                        match_pairs, sync_database_cameras, triangulation_options)

log = logging.getLogger(__name__)


@dataclass
class SequenceAdjustSettings:
    """The video's final adjustment (``global_ba`` settings map onto these)."""

    max_features: int = 4096  # SIFT features per frame (at the input resolution)
    frame_partners: int = 2  # each non-keyframe is matched with this many keyframes on either side
    initial_tolerance: float = 3.0  # first triangulation: COLMAP's track thresholds times this
    min_inliers: int = 30  # absolute pose of a non-keyframe: inliers needed (COLMAP's mapper default)
    min_inlier_ratio: float = 0.25  # ... and this share of its correspondences
    max_move: float = 0.25  # ... and its centre within this share of the median keyframe depth of its prior pose
    adjust: AdjustSettings = field(default_factory=AdjustSettings)
    seed: int = 0


def frame_partner_pairs(keyframes: Sequence[int], others: Sequence[int], partners: int) -> list[tuple[int, int]]:
    """(frame, keyframe) pairs: each of ``others`` with the ``partners`` nearest keyframes before
    it and after it in the sequence (frame indices)."""
    kf = np.asarray(sorted(keyframes))
    pairs = []
    for fi in others:
        k = int(np.searchsorted(kf, fi))
        for j in list(range(max(0, k - partners), k)) + list(range(k, min(len(kf), k + partners))):
            if int(kf[j]) != int(fi):
                pairs.append((int(fi), int(kf[j])))
    return pairs


def adjust_sequence(frames: Sequence[Frame], source, keyframe_poses: dict[int, np.ndarray], camera: Camera,
                    keyframe_pairs: Sequence[tuple[int, int]], settings: SequenceAdjustSettings, work: Path,
                    others: dict[int, np.ndarray] | None = None, threads: Optional[int] = None) -> SparseModel:
    """Adjust the keyframes (``keyframe_poses``: {frame index: cam_from_world}, ``keyframe_pairs``
    to match) with ``camera`` (any resolution of the input's aspect), then register ``others``
    ({frame index: prior cam_from_world}) against them and adjust everything once more.

    Returns the SparseModel (its report says what registered). Raises RuntimeError when the
    keyframe matches triangulate no point."""
    import pycolmap

    threads = int(threads or cpu_threads())
    others = dict(others or {})
    tic = time.perf_counter()
    seconds: dict[str, float] = {}

    def lap(name: str) -> None:
        seconds[name] = round(time.perf_counter() - tic - sum(seconds.values()), 2)

    kf_order = sorted(keyframe_poses)
    all_order = sorted(set(kf_order) | set(others))
    by_index = {int(f.index): f for f in frames}
    ws = make_workspace(Path(work), [by_index[i] for i in all_order], source, 0, threads=threads)
    W, H = ws.size
    with colmap_output_to(Path(work) / "colmap.log"):
        init_database(ws, all_order, camera, model="RADIAL")
        extract_features(ws, all_order, settings.max_features, threads)
        lap("features")
        pairs = sorted(set(keyframe_pairs) | set(frame_partner_pairs(kf_order, sorted(others), settings.frame_partners)))
        match_pairs(ws, pairs, threads)
        lap("matching")
        rec = _posed_reconstruction(ws, keyframe_poses, camera.scaled(W, H))
        tri_dir = Path(work) / "triangulated"
        tri_dir.mkdir(exist_ok=True)
        rec = pycolmap.triangulate_points(rec, ws.db_path, ws.image_dir, tri_dir, clear_points=True,
                                          options=triangulation_options(threads, settings.seed, settings.initial_tolerance))
        if rec.num_points3D() == 0:
            raise RuntimeError("no point could be triangulated from the keyframe matches")
        initial_error = float(rec.compute_mean_reprojection_error())

        def retriangulate(r):
            sync_database_cameras(ws, r)
            return pycolmap.triangulate_points(r, ws.db_path, ws.image_dir, tri_dir, clear_points=False,
                                               options=triangulation_options(threads, settings.seed))

        rec, keyframe_report = adjust_model(rec, settings.adjust, retriangulate=retriangulate)
        lap("keyframes")
        registered: list[int] = []
        if others:
            registered = _register(pycolmap, rec, ws, others, pairs, keyframe_poses, settings)
            sync_database_cameras(ws, rec)
            rec = retriangulate(rec)
            final = AdjustSettings(**{**settings.adjust.__dict__, "rounds": 1})
            rec, _ = adjust_model(rec, final, retriangulate=retriangulate, principal_point=False)
            lap("frames")
    model = SparseModel.from_reconstruction(rec, ws.frame_of, ws.size)
    model.report = {
        "keyframes": len(kf_order), "keyframes_adjusted": len(set(model.registered) & set(kf_order)),
        "frames": len(others), "frames_registered": len(registered),
        "unregistered": sorted(set(others) - set(registered)), "pairs": len(pairs),
        "initial_reprojection_error": initial_error, "adjustment": keyframe_report.to_dict(),
        "points": int(rec.num_points3D()), "reprojection_error": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "seconds": seconds,
    }
    return model


def triangulate_sequence(frames: Sequence[Frame], source, cam_from_world: dict[int, np.ndarray], camera: Camera,
                         keyframes: Sequence[int], keyframe_pairs: Sequence[tuple[int, int]],
                         settings: SequenceAdjustSettings, work: Path, threads: Optional[int] = None) -> SparseModel:
    """Measured tracks for final poses: SIFT on every frame of ``cam_from_world`` ({frame index:
    cam_from_world}, all held), matched between ``keyframe_pairs`` and each other frame with its
    nearest keyframes, triangulated with those poses and ``camera`` (held too). Nothing moves:
    the model is the run's poses and camera with real tracks and their real reprojection errors.
    Raises RuntimeError when nothing triangulates."""
    import pycolmap

    threads = int(threads or cpu_threads())
    tic = time.perf_counter()
    order = sorted(cam_from_world)
    by_index = {int(f.index): f for f in frames}
    ws = make_workspace(Path(work), [by_index[i] for i in order], source, 0, threads=threads)
    W, H = ws.size
    kf = [k for k in sorted(keyframes) if k in cam_from_world]
    others = [i for i in order if i not in set(kf)]
    with colmap_output_to(Path(work) / "colmap.log"):
        init_database(ws, order, camera, model="OPENCV")
        extract_features(ws, order, settings.max_features, threads)
        pairs = sorted(set(keyframe_pairs) | set(frame_partner_pairs(kf, others, settings.frame_partners)))
        match_pairs(ws, pairs, threads)
        rec = _posed_reconstruction(ws, cam_from_world, camera.scaled(W, H), model="OPENCV")
        tri_dir = Path(work) / "triangulated"
        tri_dir.mkdir(exist_ok=True)
        rec = pycolmap.triangulate_points(rec, ws.db_path, ws.image_dir, tri_dir, clear_points=True,
                                          options=triangulation_options(threads, settings.seed))
        if rec.num_points3D() == 0:
            raise RuntimeError("no point could be triangulated from the frames' matches")
        pycolmap.ObservationManager(rec).filter_all_points3D(settings.adjust.filter_max_reprojection_error,
                                                             settings.adjust.filter_min_tri_angle)
        rec.extract_colors_for_all_images(str(ws.image_dir))
    model = SparseModel.from_reconstruction(rec, ws.frame_of, ws.size)
    observing = sum(1 for im in rec.images.values() if im.has_pose and im.num_points3D > 0)
    model.report = {"frames": len(order), "frames_observing": observing, "pairs": len(pairs),
                    "points": int(rec.num_points3D()),
                    "reprojection_error": float(rec.compute_mean_reprojection_error()),
                    "mean_track_length": float(rec.compute_mean_track_length()),
                    "seconds": round(time.perf_counter() - tic, 2)}
    log.info("measured tracks: %d points3D over %d of %d frames (%d pairs, mean track %.1f, reprojection %.2f px) "
             "in %.1f s", model.report["points"], observing, len(order), len(pairs),
             model.report["mean_track_length"], model.report["reprojection_error"], model.report["seconds"])
    return model


def _posed_reconstruction(ws: Workspace, poses: dict[int, np.ndarray], camera: Camera, model: str = "RADIAL"):
    """A reconstruction with the database's camera (``model``) and the posed images, no points."""
    import pycolmap

    from .workspace import camera_params

    db = pycolmap.Database.open(str(ws.db_path))
    try:
        images = db.read_all_images()
    finally:
        db.close()
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=ws.size[0], height=ws.size[1],
                                                    params=camera_params(camera, model), camera_id=1))
    frame_of = ws.frame_of
    for im in images:
        fi = frame_of[im.name]
        if fi in poses:
            rec.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=1, image_id=im.image_id),
                                             pycolmap.Rigid3d(np.ascontiguousarray(poses[fi][:3, :4])))
    return rec


def _register(pycolmap, rec, ws: Workspace, others: dict[int, np.ndarray], pairs, keyframe_poses,
              settings: SequenceAdjustSettings) -> list[int]:
    """Pose each frame of ``others`` by absolute pose from its verified matches to the keyframes
    it was paired with (their triangulated points), and add it to ``rec``. A pose is kept with
    enough inliers and when its centre lies near its prior pose's (a wrong PnP solution on a
    repetitive texture lands far away). Returns the frames registered."""
    camera = next(iter(rec.cameras.values()))
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.random_seed = int(settings.seed)
    partners: dict[int, list[int]] = {}
    for a, b in pairs:
        if a in others:
            partners.setdefault(a, []).append(b)
    img_of = {}
    db = pycolmap.Database.open(str(ws.db_path))
    registered = []
    try:
        for im in db.read_all_images():
            img_of[ws.frame_of[im.name]] = im
        depth = _median_keyframe_depth(rec)
        for fi in sorted(others):
            im = img_of[fi]
            xy = db.read_keypoints(im.image_id)[:, :2].astype(np.float64)
            seen: dict[int, int] = {}
            for kf in partners.get(fi, []):
                if kf not in img_of or img_of[kf].image_id not in rec.images:
                    continue
                other = rec.images[img_of[kf].image_id]
                if not other.has_pose:
                    continue
                matches = db.read_two_view_geometry(im.image_id, other.image_id).inlier_matches
                for a, b in np.asarray(matches, np.int64).reshape(-1, 2):
                    p2d = other.points2D[int(b)]
                    if int(a) not in seen and p2d.has_point3D():
                        seen[int(a)] = int(p2d.point3D_id)
            if len(seen) < settings.min_inliers:
                continue
            kp = np.fromiter(seen, np.int64)
            xyz = np.stack([rec.points3D[seen[int(k)]].xyz for k in kp])
            result = pycolmap.estimate_and_refine_absolute_pose(xy[kp], xyz, camera, estimation)
            if result is None:
                continue
            inliers = int(result["num_inliers"])
            if inliers < settings.min_inliers or inliers < settings.min_inlier_ratio * len(kp):
                continue
            pose = result["cam_from_world"]
            T = np.eye(4)
            T[:3, :4] = pose.matrix()
            centre, prior = -T[:3, :3].T @ T[:3, 3], -others[fi][:3, :3].T @ others[fi][:3, 3]
            if np.linalg.norm(centre - prior) > settings.max_move * depth:
                continue
            rec.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=camera.camera_id,
                                                            image_id=im.image_id), pose)
            registered.append(fi)
    finally:
        db.close()
    log.debug("sequence adjustment: %d of %d frames registered by absolute pose", len(registered), len(others))
    return registered


def _median_keyframe_depth(rec) -> float:
    z = []
    for im in rec.images.values():
        if not im.has_pose:
            continue
        T = im.cam_from_world().matrix()
        for p in im.points2D:
            if p.has_point3D():
                z.append(float(T[2, :3] @ rec.points3D[p.point3D_id].xyz + T[2, 3]))
    return float(np.median(z)) if z else 1.0
