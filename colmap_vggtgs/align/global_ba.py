"""Global keyframe bundle adjustment: feature tracks across all keyframes refine the submap
transforms ``world_from_submap`` after the pose graph.

The pose graph sees each pair of consecutive submaps through one shared keyframe (plus the
verified loops), so every link carries that frame's error and the chain drifts like a random walk.
Feature tracks see every keyframe that observes a scene point, across submaps. This stage extracts
SIFT features on the keyframes (pycolmap, at the input resolution), matches each keyframe with its
next ``neighbours`` keyframes and with up to ``covisible_pairs`` later ones whose views overlap
its own under the pose graph's poses (:func:`keyframe_pairs`: the revisits that tie far parts of
the chain), triangulates the matches with
the pose-graph poses and the run's calibration, and bundle-adjusts the keyframe poses and points
(with ``refine_calibration`` the shared focal length and OPENCV distortion k1, k2, p1, p2 too, the
principal point held; a robust loss; COLMAP's filtering and re-triangulation between rounds). With
``register_unheld_keyframes`` (opt-in: worse on real data, docs/experiments.md) the keyframes that no submap
holds (a failed window's) are matched with their neighbours in the sequence, registered into the
adjusted model by absolute pose after each round's first adjustment and then adjusted with the
others, so they are posed by the tracks instead of following the window's ends. The Gaussian BA's
calibration is a consensus of per-submap estimates; refined over every keyframe at once it lets
the tracks bend the chain less. The refined camera is reported, not exported (the submaps keep
their own): on real data it lay further from the factory camera than the run's
(docs/experiments.md).

Each submap's Gaussians, local poses and calibration are unchanged; its new G_i is the
similarity that best maps its local keyframe poses onto the adjusted ones (rotation from the
camera orientations, scale and translation from the camera centres). The adjusted keyframe
poses are returned too: the pipeline gives the keyframes those and lets the other frames
follow them (``tracking.follow_keyframes``; ``rigid_submaps`` keeps every pose on the G_i
instead, which was worse: docs/experiments.md). The adjusted trajectory is first
brought back onto the pose graph's world by the same kind of fit over all keyframes, so the
world frame does not move. Best effort: when any step fails, or too few keyframes take part,
the pose graph's transforms are kept and the report says why.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from ..camera import Camera, backproject_depth
from ..camera_fit import refit_camera
from ..config import GlobalBASettings
from ..geometry import Sim3, rotation_angle_deg, rotation_between, se3_inverse
from ..sfm.workspace import colmap_output_to, triangulation_options
from ..tracking import keyframe_poses_from_submaps
from ..types import SubmapResult

log = logging.getLogger(__name__)


def fit_similarity(local_cam_from_world: np.ndarray, target_cam_from_world: np.ndarray) -> Optional[Sim3]:
    """``G`` with ``G.transform_cam_from_world(local) ~ target`` for [K, 4, 4] pose pairs.

    The rotation is the chordal mean of the orientation differences (well determined even when
    the camera centres span a few centimetres, as in a rotation-dominated submap, where a fit
    on centres alone is not); scale and translation are the least-squares fit of the centres
    given that rotation. None with fewer than 3 pairs or a non-positive scale.
    """
    L = np.asarray(local_cam_from_world, np.float64)
    T = np.asarray(target_cam_from_world, np.float64)
    if len(L) < 3 or L.shape != T.shape:
        return None
    Rwc_l = np.transpose(L[:, :3, :3], (0, 2, 1))
    Rwc_t = np.transpose(T[:, :3, :3], (0, 2, 1))
    R = rotation_between(Rwc_t, Rwc_l)
    c_l = se3_inverse(L)[:, :3, 3]
    c_t = se3_inverse(T)[:, :3, 3]
    a = c_l @ R.T
    da, dc = a - a.mean(0), c_t - c_t.mean(0)
    denom = float((da ** 2).sum())
    if denom <= 0:
        return None
    s = float((da * dc).sum() / denom)
    if not np.isfinite(s) or s <= 0:
        return None
    return Sim3(s, R, c_t.mean(0) - s * a.mean(0))


def refine_submap_transforms(submaps: Sequence[SubmapResult], world_from_submap: Sequence[Sim3], source,
                             camera: Camera, settings: GlobalBASettings, *, threads: Optional[int] = None,
                             extra_frames: Sequence[int] = ()
                             ) -> tuple[list[Sim3], dict[str, Any], dict[int, np.ndarray]]:
    """New ``world_from_submap`` from a global bundle adjustment of the keyframes.

    ``source``: has ``load_original(frame_index) -> uint8 RGB [H, W, 3]`` and
    ``original_size`` (W, H); ``camera``: the run's shared camera (any resolution of the
    input's aspect ratio, OpenCV convention); it is scaled to the input resolution.
    ``extra_frames``: frames that no submap holds (the keyframes of a failed window); they are
    matched with their neighbours in the sequence and registered into the adjusted model by
    absolute pose (COLMAP's mapper thresholds) after each round's first adjustment, then adjusted
    with the keyframes. Those registered are in the returned poses too; the fits of the
    transforms use the submaps' keyframes alone.
    Returns the transforms (the input ones when the stage is off or fails), a report dict and
    the adjusted keyframe poses, {frame index: world cam_from_world} (empty when the stage did
    not run; in the pose graph's world frame, as the transforms are).
    """
    world = list(world_from_submap)
    report: dict[str, Any] = {"ran": False}
    if not settings.enabled:
        report["message"] = "off (global_ba.enabled)"
        return world, report, {}

    def keep(message: str, level: int = logging.WARNING) -> tuple[list[Sim3], dict[str, Any], dict]:
        """The pose graph's transforms, and why."""
        report["message"] = message
        log.log(level, "global BA %s", message)
        return world, report, {}

    kf = keyframe_poses_from_submaps(submaps, world, earlier=True)
    if len(submaps) < 2 or len(kf) < settings.min_keyframes:
        return keep(f"skipped: {len(submaps)} submaps, {len(kf)} keyframes (need 2 and {settings.min_keyframes})",
                    logging.INFO)
    t0 = time.perf_counter()
    try:
        pairs = keyframe_pairs(kf, settings.neighbours, settings.covisible_pairs, settings.covisible_overlap,
                               camera, _keyframe_depths(submaps, world))
        extra = sorted({int(fi) for fi in extra_frames} - set(kf))
        pairs = sorted(set(pairs) | set(_sequence_pairs(sorted(set(kf) | set(extra)), extra, settings.neighbours)))
        with tempfile.TemporaryDirectory(prefix="colmap_vggtgs_gba_") as tmp:
            adjusted, stats = _adjust(kf, pairs, source, camera, settings, Path(tmp), threads, extra)
    except Exception as e:  # noqa: BLE001 - best effort: the pose graph's result stands
        log.debug("global BA failed", exc_info=True)
        return keep(f"failed ({type(e).__name__}: {e}); keeping the pose graph's transforms")
    report.update(stats)
    report["seconds"] = round(time.perf_counter() - t0, 2)
    common = sorted(set(adjusted) & set(kf))
    if len(common) < max(settings.min_keyframes, int(np.ceil(settings.min_registered * len(kf)))):
        return keep(f"kept the pose graph's transforms: {len(common)} of {len(kf)} keyframes adjusted "
                    f"(need {settings.min_registered:.0%})")
    if stats["reprojection_error"] > settings.max_reprojection_error:
        return keep(f"kept the pose graph's transforms: mean reprojection error "
                    f"{stats['reprojection_error']:.2f} px > {settings.max_reprojection_error} px")
    # the adjusted keyframes, back onto the pose graph's world (BA fixes its own gauge)
    gauge = fit_similarity(np.stack([adjusted[i] for i in common]), np.stack([kf[i] for i in common]))
    if gauge is None:
        return keep("kept the pose graph's transforms: the adjusted trajectory is degenerate")
    adjusted = {i: gauge.transform_cam_from_world(T[None])[0] for i, T in adjusted.items()}
    new, moved = [], []
    for sm, G in zip(submaps, world):
        idx = [k for k, fi in enumerate(sm.frame_indices) if int(fi) in adjusted]
        fit = None
        if len(idx) >= 3:
            fit = fit_similarity(np.asarray(sm.cam_from_world, np.float64)[idx],
                                 np.stack([adjusted[int(sm.frame_indices[k])] for k in idx]))
        if fit is None:
            new.append(G)
            moved.append(None)
            continue
        new.append(fit)
        moved.append(_difference(G, fit, sm))
    rank = {fi: k for k, fi in enumerate(sorted(kf))}
    report["covisible_pairs"] = sum(1 for a, b in pairs
                                    if a in rank and b in rank and rank[b] - rank[a] > settings.neighbours)
    report["ran"] = True
    report["submaps_refit"] = sum(m is not None for m in moved)
    report["per_submap"] = [{"submap": int(sm.index), **(m or {"refit": False})} for sm, m in zip(submaps, moved)]
    extra_note = (f" (+{stats['extra_registered']} of {stats['extra_frames']} frames outside the submaps)"
                  if stats.get("extra_frames") else "")
    report["message"] = (f"{len(common)} keyframes{extra_note}, {len(pairs)} pairs "
                         f"({report['covisible_pairs']} covisible), "
                         f"{stats['points']} points (mean track {stats['mean_track_length']:.1f}), "
                         f"reprojection error {stats['initial_reprojection_error']:.2f} -> "
                         f"{stats['reprojection_error']:.2f} px; {report['submaps_refit']} of {len(submaps)} "
                         f"submaps re-anchored in {report['seconds']:.1f} s "
                         f"({', '.join(f'{k} {v:.1f}' for k, v in stats['phase_seconds'].items())})")
    log.info("global BA: %s", report["message"])
    return new, report, adjusted


def keyframe_pairs(kf: dict[int, np.ndarray], neighbours: int, covisible: int, min_overlap: float,
                   camera: Camera, depths: dict[int, np.ndarray]) -> list[tuple[int, int]]:
    """The keyframe pairs to match, as (earlier, later) frame indices: each keyframe with its next
    ``neighbours`` keyframes, plus up to ``covisible`` more that see the same scene.

    Two keyframes see the same scene when at least ``min_overlap`` of each one's view, its
    pixels back-projected with their depth (``depths``: {frame index: [P, 3] points in that
    camera's frame, world units}), falls inside the other's image in front of it. The extra
    pairs reach across the sequence (a revisit, a loop), so that feature tracks tie keyframes
    that the chain of consecutive ones links only through many steps; they are spread evenly
    over the candidates in sequence order, not the nearest ones.
    """
    order = sorted(kf)
    pairs = {(order[a], order[b]) for a in range(len(order))
             for b in range(a + 1, min(len(order), a + 1 + neighbours))}
    have = [fi for fi in order if fi in depths and len(depths[fi])]
    if covisible <= 0 or len(have) < 2:
        return sorted(pairs)
    rank = {fi: k for k, fi in enumerate(order)}
    cfw = np.stack([kf[fi] for fi in have])
    wfc = se3_inverse(cfw)
    pinhole = camera.pinhole()
    overlap = np.zeros((len(have), len(have)))
    for a, fi in enumerate(have):
        pts = depths[fi] @ wfc[a, :3, :3].T + wfc[a, :3, 3]  # [P, 3] world
        cam = np.einsum("kij,pj->kpi", cfw[:, :3, :3], pts) + cfw[:, None, :3, 3]  # [K, P, 3]
        px, valid = pinhole.project(cam)
        inside = valid & (px[..., 0] >= 0) & (px[..., 0] < camera.width) & (px[..., 1] >= 0) & \
            (px[..., 1] < camera.height)
        overlap[a] = inside.mean(1)
    overlap = np.minimum(overlap, overlap.T)
    for a, fi in enumerate(have):
        cand = [fj for b, fj in enumerate(have)
                if rank[fj] - rank[fi] > neighbours and overlap[a, b] >= min_overlap]
        if not cand:
            continue
        take = np.unique(np.round(np.linspace(0, len(cand) - 1, min(covisible, len(cand)))).astype(int))
        pairs.update((fi, cand[k]) for k in take)
    return sorted(pairs)


def _sequence_pairs(order: Sequence[int], extra: Sequence[int], neighbours: int) -> list[tuple[int, int]]:
    """Each frame in ``extra`` with the ``neighbours`` frames before and after it in ``order``
    (sorted frame indices, ``extra`` among them), as (earlier, later) pairs."""
    rank = {fi: k for k, fi in enumerate(order)}
    pairs = set()
    for fi in extra:
        r = rank[fi]
        pairs.update((order[a], fi) for a in range(max(0, r - neighbours), r))
        pairs.update((fi, order[b]) for b in range(r + 1, min(len(order), r + 1 + neighbours)))
    return sorted(pairs)


def _keyframe_depths(submaps: Sequence[SubmapResult], world_from_submap: Sequence[Sim3],
                     samples: int = 16) -> dict[int, np.ndarray]:
    """Each keyframe's view as points in its camera frame (world units): its rendered depth
    back-projected on a grid of about ``samples`` pixels across (pixels without depth left
    out); the overlap keyframe from its earlier submap, as in :func:`keyframe_poses_from_submaps`."""
    import torch

    out: dict[int, np.ndarray] = {}
    for sm, G in zip(submaps, world_from_submap):
        depth = np.asarray(getattr(sm, "depth", None))
        if depth.ndim != 3 or len(depth) != len(sm.frame_indices):
            continue
        h, w = depth.shape[1:]
        cam = sm.camera if (w, h) == (sm.camera.width, sm.camera.height) else sm.camera.scaled(w, h)
        params = torch.as_tensor(cam.params())
        for k, fi in enumerate(sm.frame_indices):
            if int(fi) in out:
                continue
            P = backproject_depth(torch.as_tensor(depth[k]), params, max(1, w // samples)).reshape(-1, 3).numpy()
            ok = np.isfinite(P[:, 2]) & (P[:, 2] > 0)
            out[int(fi)] = P[ok] * G.s
    return out


def _difference(old: Sim3, new: Sim3, sm: SubmapResult) -> dict[str, Any]:
    """How far a submap moved: its keyframe centres (mean, world units), rotation, scale."""
    c = se3_inverse(np.asarray(sm.cam_from_world, np.float64))[:, :3, 3]
    shift = np.linalg.norm(new.apply(c) - old.apply(c), axis=1).mean()
    return {"refit": True, "centre_shift": float(shift), "rotation_deg": float(rotation_angle_deg(old.R.T @ new.R)),
            "scale_ratio": float(new.s / old.s)}


def _adjust(kf: dict[int, np.ndarray], frame_pairs: Sequence[tuple[int, int]], source, camera: Camera,
            settings: GlobalBASettings, work: Path, threads: Optional[int], extra: Sequence[int] = ()
            ) -> tuple[dict[int, np.ndarray], dict[str, Any]]:
    """Features, matches, triangulation and bundle adjustment in ``work``; the adjusted
    ``cam_from_world`` by frame index (registered keyframes and ``extra`` frames only) and
    statistics. ``extra``: frames without a pose, registered by absolute pose on the way."""
    import cv2
    import pycolmap

    nthreads = int(threads or max(1, os.cpu_count() or 1))
    order = sorted(set(kf) | set(extra))
    names = {fi: f"{fi:06d}.png" for fi in order}
    image_dir = work / "images"
    image_dir.mkdir()

    def write(fi: int) -> None:
        rgb = np.ascontiguousarray(source.load_original(fi))
        if not cv2.imwrite(str(image_dir / names[fi]), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {image_dir / names[fi]}")

    tic = time.perf_counter()
    with ThreadPoolExecutor(max_workers=min(8, nthreads)) as pool:
        list(pool.map(write, order))
    seconds = {"images": time.perf_counter() - tic}
    W, H = (int(v) for v in source.original_size)
    if settings.refine_calibration:
        # refined in COLMAP's OPENCV model (k1, k2, p1, p2): FULL_OPENCV's rational terms k4-k6
        # take any value when free (docs/experiments.md); the run's k3 is refit away first
        model, params = refit_camera(camera.scaled(W, H))[0].to_colmap("OPENCV")
    else:
        model, params = camera.scaled(W, H).to_colmap("FULL_OPENCV")
    db_path = work / "database.db"
    stats: dict[str, Any] = {}
    with colmap_output_to(work / "colmap.log"):
        _register_images(pycolmap, db_path, [names[fi] for fi in order], model, W, H, params)
        reader = pycolmap.ImageReaderOptions()
        reader.existing_camera_id = 1
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = nthreads
        extraction.sift.max_num_features = int(settings.max_features)
        pycolmap.extract_features(db_path, image_dir, image_names=[names[fi] for fi in order],
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
        seconds["features"] = time.perf_counter() - tic - sum(seconds.values())
        pairs = [(names[a], names[b]) for a, b in frame_pairs]
        (work / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = nthreads
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.random_seed = 0  # COLMAP's default (-1) is a new seed every run
        pycolmap.match_image_pairs(db_path, matching_options=matching,
                                   pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(work / "pairs.txt")),
                                   verification_options=verification, device=pycolmap.Device.cpu)
        seconds["matching"] = time.perf_counter() - tic - sum(seconds.values())
        db = pycolmap.Database.open(str(db_path))
        try:
            cameras, images = db.read_all_cameras(), db.read_all_images()
        finally:
            db.close()
        rec = pycolmap.Reconstruction()
        for c in cameras:
            rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=W, height=H, params=list(params),
                                                            camera_id=c.camera_id))
        by_name = {n: fi for fi, n in names.items()}
        pending = {}  # extra frames not registered yet: frame index -> database image
        for im in images:
            fi = by_name[im.name]
            if fi not in kf:
                pending[fi] = im
                continue
            rec.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id),
                                             pycolmap.Rigid3d(np.ascontiguousarray(kf[fi][:3, :4])))
        tri_dir = work / "triangulated"
        tri_dir.mkdir()
        rec = pycolmap.triangulate_points(rec, db_path, image_dir, tri_dir, clear_points=True,
                                          options=triangulation_options(1 if settings.deterministic else nthreads, 0,
                                                                               settings.initial_tolerance))
        if rec.num_points3D() == 0:
            raise RuntimeError("no point could be triangulated from the keyframe matches")
        stats["pairs"] = len(pairs)
        stats["initial_points"] = int(rec.num_points3D())
        stats["initial_reprojection_error"] = float(rec.compute_mean_reprojection_error())
        ba = pycolmap.BundleAdjustmentOptions()
        # The Gaussian BA's calibration is a consensus of per-submap estimates, pixels off the
        # factory camera on real data; held fixed, its error bends the adjusted chain
        ba.refine_focal_length = ba.refine_extra_params = bool(settings.refine_calibration)
        ba.refine_principal_point = False  # free, it was worse (docs/experiments.md)
        ba.print_summary = False
        ba.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
        ba.ceres.loss_function_scale = float(settings.loss_scale)
        # threads make Ceres' sums, and on a weakly conditioned chain the result, vary run to run
        ba.ceres.solver_options.num_threads = 1 if settings.deterministic else nthreads
        # the chain's slow modes (drift along the sequence) converge last: no early stop on the cost
        ba.ceres.solver_options.function_tolerance = float(settings.function_tolerance)
        ba.ceres.solver_options.max_num_iterations = int(settings.max_iterations)
        def adjust_and_filter() -> None:
            pycolmap.bundle_adjustment(rec, ba)
            pycolmap.ObservationManager(rec).filter_all_points3D(settings.filter_max_reprojection_error,
                                                                 settings.filter_min_tri_angle)

        stats["extra_frames"] = len(pending)
        partners = {fi: set() for fi in pending}  # the images each one was matched with
        for a, b in frame_pairs:
            for x, y in ((a, b), (b, a)):
                if x in partners:
                    partners[x].add(names[y])
        for r in range(settings.rounds):
            adjust_and_filter()
            if pending:
                for fi in _register_by_absolute_pose(pycolmap, rec, db_path, pending, partners):
                    del pending[fi]
            # re-triangulate with the adjusted poses: tracks that the first poses broke join up
            rec = pycolmap.triangulate_points(rec, db_path, image_dir, tri_dir, clear_points=True,
                                              options=triangulation_options(1 if settings.deterministic else nthreads))
            adjust_and_filter()
            log.debug("global BA round %d: %d points, reprojection error %.3f px", r + 1, rec.num_points3D(),
                      rec.compute_mean_reprojection_error())
        seconds["adjustment"] = time.perf_counter() - tic - sum(seconds.values())
    stats["phase_seconds"] = {k: round(v, 2) for k, v in seconds.items()}
    out: dict[int, np.ndarray] = {}
    stats["extra_observations"] = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        if by_name[im.name] not in kf:
            stats["extra_observations"][by_name[im.name]] = int(im.num_points3D)
        T = np.eye(4)
        T[:3, :4] = im.cam_from_world().matrix()
        out[by_name[im.name]] = T
    stats["points"] = int(rec.num_points3D())
    stats["mean_track_length"] = float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0
    stats["reprojection_error"] = float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("inf")
    stats["keyframes_adjusted"] = len(set(out) & set(kf))
    stats["extra_registered"] = len(set(out) - set(kf))
    cam = next(iter(rec.cameras.values()))
    stats["camera"] = {"model": cam.model.name, "width": int(cam.width), "height": int(cam.height),
                       "params": [float(v) for v in cam.params]}
    return out, stats


def _register_by_absolute_pose(pycolmap, rec, db_path: Path, pending: dict, partners: dict[int, set[str]],
                               min_inliers: int = 30, min_inlier_ratio: float = 0.25) -> list[int]:
    """Register ``pending`` images ({frame index: database image}) into ``rec``: each one's
    verified matches to the registered images it was matched with (``partners``: {frame index:
    image names}) give 2D-3D correspondences through those images'
    triangulated points, and LO-RANSAC absolute pose with refinement poses it (the model's
    camera held). Accepted with at least ``min_inliers`` inliers, that share of the
    correspondences (COLMAP's mapper defaults). Returns the frame indices registered."""
    camera = next(iter(rec.cameras.values()))
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.random_seed = 0
    registered = []
    # the images triangulated so far (one registered here has no observations until the next pass)
    posed = [im for im in rec.images.values() if im.has_pose and im.num_points3D > 0]
    db = pycolmap.Database.open(str(db_path))
    try:
        for fi, im in sorted(pending.items()):
            xy = db.read_keypoints(im.image_id)[:, :2].astype(np.float64)
            seen: dict[int, int] = {}  # keypoint -> point3D id (the first match that gives one)
            for other in (o for o in posed if o.name in partners[fi]):
                matches = db.read_two_view_geometry(im.image_id, other.image_id).inlier_matches
                for a, b in np.asarray(matches, np.int64).reshape(-1, 2):
                    p2d = other.points2D[int(b)]
                    if int(a) not in seen and p2d.has_point3D():
                        seen[int(a)] = int(p2d.point3D_id)
            if len(seen) < min_inliers:
                continue
            kp = np.fromiter(seen, np.int64)
            xyz = np.stack([rec.points3D[seen[int(k)]].xyz for k in kp])
            result = pycolmap.estimate_and_refine_absolute_pose(xy[kp], xyz, camera, estimation)
            if result is None:
                continue
            inliers = int(result["num_inliers"])
            if inliers < min_inliers or inliers < min_inlier_ratio * len(kp):
                continue
            rec.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=camera.camera_id,
                                                            image_id=im.image_id), result["cam_from_world"])
            registered.append(fi)
    finally:
        db.close()
    log.debug("global BA: %d of %d frames outside the submaps registered by absolute pose", len(registered),
              len(pending))
    return registered


def _register_images(pycolmap, db_path: Path, names: list[str], model: str, width: int, height: int,
                     params: Sequence[float]) -> None:
    """A database holding the camera and the images, ids in ``names`` order: COLMAP's threaded
    extraction otherwise numbers images as they finish, and the triangulation follows ids."""
    db = pycolmap.Database.open(str(db_path))
    try:
        cam = pycolmap.Camera(model=model, width=width, height=height, params=list(params), camera_id=1)
        db.write_camera(cam, use_camera_id=True)
        rig = pycolmap.Rig(rig_id=1)
        rig.add_ref_sensor(cam.sensor_id)
        db.write_rig(rig, use_rig_id=True)
        for k, name in enumerate(names, start=1):
            image = pycolmap.Image(name=name, camera_id=1, image_id=k)
            db.write_image(image, use_image_id=True)
            frame = pycolmap.Frame(frame_id=k, rig_id=1)
            frame.add_data_id(image.data_id)
            db.write_frame(frame, use_frame_id=True)
    finally:
        db.close()
