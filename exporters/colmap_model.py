"""COLMAP sparse model writer (``OUT/sparse/0``) through pycolmap.

What is written
---------------
* Cameras: one shared camera (default) or one per submap, model ``OPENCV``
  (fx, fy, cx, cy, k1, k2, p1, p2: COLMAP's OPENCV has no k3, so the camera must have
  k3 == 0; the pipeline's final joint calibration holds k3 at 0 for this model) or
  ``FULL_OPENCV`` (adds k3; k4..k6 = 0). Intrinsics are converted to COLMAP's pixel
  convention (+0.5) by :meth:`Camera.to_colmap`, the only place that converts.
  Cameras are rescaled from the working resolution to ``image_size``, the size of the
  images that ``OUT/images`` holds, so that every trainer sees a camera that matches its
  images.
* Images: every input frame, registered with its ``cam_from_world`` pose, named by its path
  relative to the input folder. COLMAP 3.12+/4.x stores images inside frames of rigs: each
  camera gets a trivial rig (rig_id = camera_id) and each image a trivial frame
  (frame_id = image_id); ``images.bin`` keeps the classic layout, and ``rigs.bin`` /
  ``frames.bin`` are written next to it (older readers ignore them).
  Ids: ``image_id = frame position + 1``, ``camera_id = camera position + 1``.
* points3D: Gaussian centres (world frame), kept when (1) opacity >= ``min_point_opacity``,
  (2) observed in at least ``min_views`` observer frames (the keyframes), (3) not a
  statistical outlier (open3d's algorithm, on scipy), (4) within the ``max_points`` cap (uniform random subset).
  A centre is *observed* in a frame when it projects inside the image through that frame's
  camera (distortion included, inside the model's monotonic field of view) and its z-depth
  agrees with the frame's rendered expected depth at that pixel within ``depth_tolerance``
  (relative). Without rendered depth maps a z-buffer of the centres themselves is used
  (a centre is visible when it is within the tolerance of the nearest centre in its cell).
  Each observation becomes a point2D at the projected (distorted) location in COLMAP pixels,
  so tracks are consistent with the exported cameras and poses by construction.
  Colours come from the SH DC term (``0.5 + C0 * dc``).
"""

from __future__ import annotations

import logging
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.config import ExportSettings
from colmap_vggtgs.errors import ExportError
from colmap_vggtgs.io.atomic import staging
from colmap_vggtgs.types import Frame, Gaussians

log = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814  # Y_0^0, converts the DC coefficient to RGB
SUPPORTED_MODELS = ("OPENCV", "FULL_OPENCV")
# Threads of the visibility test. Each frame's work is a few memory-bound passes over the
# candidates, so past a handful of cores more threads only queue on memory bandwidth, and the
# export runs the undistortion's C++ threads alongside.
MAX_VISIBILITY_WORKERS = 8


def _observer_workers(num_frames: int) -> int:
    """Threads for the per-frame visibility test: the cores this process may use, capped."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_VISIBILITY_WORKERS, num_frames))


@dataclass
class ColmapModelInfo:
    """What :func:`write_colmap_model` wrote. Usable as a path (``os.fspath`` gives ``path``)."""

    path: Path  # OUT/sparse/0
    camera_model: str
    num_cameras: int
    num_images: int
    num_points3D: int
    num_observations: int
    mean_track_length: float
    mean_reprojection_error_px: float
    points_filtered: dict  # how many Gaussians each filter stage kept

    def __fspath__(self) -> str:
        return os.fspath(self.path)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["path"] = str(self.path)
        return d


# ---------------------------------------------------------------------------
def export_cameras(cameras: Sequence[Camera], image_size: Optional[tuple[int, int]],
                   model: str) -> list[Camera]:
    """Cameras at the export resolution ``image_size = (width, height)`` (None: unchanged).

    Raises ExportError for OPENCV with k3 != 0 (COLMAP's OPENCV has no k3).
    """
    if model not in SUPPORTED_MODELS:
        raise ExportError(f"camera model must be one of {SUPPORTED_MODELS}, got {model!r}")
    out = []
    for c in cameras:
        if model == "OPENCV" and c.k3 != 0.0:
            raise ExportError(
                f"camera has k3 = {c.k3:.3g} but COLMAP's OPENCV model has no k3: refit the "
                "calibration with k3 held at 0 (the pipeline's final refinement does this) or "
                "export with camera_model FULL_OPENCV")
        if image_size is not None and (c.width, c.height) != tuple(image_size):
            w, h = int(image_size[0]), int(image_size[1])
            if abs(w / c.width - h / c.height) > 0.02 * max(w / c.width, h / c.height):
                raise ExportError(f"image size {w}x{h} does not have the aspect ratio of the "
                                  f"working camera {c.width}x{c.height}")
            c = c.scaled(w, h)
        out.append(c)
    return out


def to_pycolmap_camera(camera: Camera, model: str, camera_id: int):
    """A pycolmap.Camera (COLMAP pixel convention) for our OpenCV-convention Camera."""
    import pycolmap

    name, params = camera.to_colmap(model)
    return pycolmap.Camera(model=name, width=int(camera.width), height=int(camera.height),
                           params=[float(p) for p in params], camera_id=int(camera_id))


def _rigid3d(T: np.ndarray):
    import pycolmap

    return pycolmap.Rigid3d(np.ascontiguousarray(np.asarray(T, dtype=np.float64)[:3, :4]))


def _undistorted_bounds(camera: Camera) -> tuple[float, float, float, float]:
    """Bounding box (u_min, u_max, v_min, v_max) of the image in undistorted normalised coordinates.

    Inside the monotonic field of view the image rectangle's preimage is bounded by the preimage
    of its border, so its box (plus a margin) is a safe pre-cull before the exact projection.
    """
    W, H = camera.width, camera.height
    t = np.linspace(0.0, 1.0, 65)
    xs, ys = -0.5 + t * W, -0.5 + t * H
    border = np.concatenate([np.stack([xs, np.full_like(xs, -0.5)], 1), np.stack([xs, np.full_like(xs, H - 0.5)], 1),
                             np.stack([np.full_like(ys, -0.5), ys], 1), np.stack([np.full_like(ys, W - 0.5), ys], 1)])
    uv = camera.unproject(border)
    ok = np.isfinite(uv).all(1)
    if not ok.all() or not ok.any():
        return (-np.inf, np.inf, -np.inf, np.inf)
    (u0, v0), (u1, v1) = uv.min(0), uv.max(0)
    mu, mv = 0.05 * (u1 - u0) + 1e-3, 0.05 * (v1 - v0) + 1e-3
    return (u0 - mu, u1 + mu, v0 - mv, v1 + mv)


def project_frame(points_world: np.ndarray, cam_from_world: np.ndarray, camera: Camera,
                  bounds: Optional[tuple[float, float, float, float]] = None,
                  max_radius2: Optional[float] = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project world points [P, 3] into one frame; only the points that land in the image.

    Returns ``idx`` [M] indices of the points in front of the camera, inside the distortion's
    monotonic field of view and inside the image, their ``uv`` [M, 2] pixels (OpenCV convention,
    distorted) and camera z-depth ``z`` [M]. ``bounds`` (from ``_undistorted_bounds``) pre-culls
    points clearly outside the image before the exact projection (the export projects every
    candidate into every keyframe: some 10^5 points x 10^2 frames); ``max_radius2`` is
    ``camera.max_radius2()``, passed in to pay its polynomial roots once per camera.

    :meth:`Camera.project` (through :meth:`Camera.project_normalized`, the same bits) on columns:
    every test is one mask over all points and the survivors are gathered once (gathering [M, 3] rows
    twice, as a front test and then the bounds did, cost more than the projection itself).
    """
    T = np.asarray(cam_from_world, dtype=np.float64)
    # a contiguous R^T: NumPy's matmul with a transposed 3x3 view runs 4x slower on 300k points
    pc = points_world @ np.ascontiguousarray(T[:3, :3].T) + T[:3, 3]
    z = pc[:, 2]
    keep = z > 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):  # points behind the camera are masked
        u, v = pc[:, 0] / z, pc[:, 1] / z
    if bounds is not None:
        keep &= (u >= bounds[0]) & (u <= bounds[1]) & (v >= bounds[2]) & (v <= bounds[3])
    idx = np.flatnonzero(keep)
    u, v, z = u[idx], v[idx], z[idx]
    px, py, ok = camera.project_normalized(u, v, max_radius2)
    ok &= (px >= -0.5) & (px < camera.width - 0.5) & (py >= -0.5) & (py < camera.height - 0.5)
    sel = np.flatnonzero(ok)
    return idx[sel], np.stack([px[sel], py[sel]], axis=-1), z[sel]


def _visible_depth_map(uv: np.ndarray, z: np.ndarray, depth: np.ndarray, tol: float) -> np.ndarray:
    """Which projections [M] agree with a rendered depth map [H, W] (working resolution, 0 = no coverage)."""
    H, W = depth.shape
    ix = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, W - 1)
    iy = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, H - 1)
    d = depth[iy, ix].astype(np.float64)
    return (d > 0) & np.isfinite(d) & (np.abs(z - d) <= tol * d)


def _visible_zbuffer(uv: np.ndarray, z: np.ndarray, width: int, height: int, tol: float, cell: int) -> np.ndarray:
    """Which projections [M] are nearest in their cell: a z-buffer of the centres themselves
    (fallback without rendered depth)."""
    if len(z) == 0:
        return np.zeros(0, dtype=bool)
    gw = (width + cell - 1) // cell
    cx = np.clip(((uv[:, 0] + 0.5) // cell).astype(np.int64), 0, gw - 1)
    cy = np.clip(((uv[:, 1] + 0.5) // cell).astype(np.int64), 0, (height + cell - 1) // cell - 1)
    key = cy * gw + cx
    zmin = np.full(int(key.max()) + 1, np.inf)
    np.minimum.at(zmin, key, z)
    return z <= (1.0 + tol) * zmin[key]


def _remove_outliers(points: np.ndarray, nb_neighbors: int, std_ratio: float) -> np.ndarray:
    """Indices of the inliers of a statistical outlier removal.

    The algorithm of open3d's ``remove_statistical_outlier`` (mean distance to the
    ``nb_neighbors`` nearest points, the point itself included; keep those below
    mean + std_ratio * std over the cloud), on scipy's KD-tree: open3d is not a dependency
    (about 0.9 GB with its web stack and 1.2 s to import, for this one filter).
    """
    if len(points) <= nb_neighbors + 1:
        return np.arange(len(points))
    dist, _ = cKDTree(points).query(points, k=nb_neighbors, workers=-1)  # same result on every core
    avg = dist.mean(1)
    thr = avg.mean() + std_ratio * avg.std(ddof=1)
    return np.nonzero(avg < thr)[0]


def sh_dc_to_rgb8(sh_dc: np.ndarray) -> np.ndarray:
    """[N, 3] SH DC coefficients -> [N, 3] uint8 colours."""
    return np.clip(np.rint((0.5 + SH_C0 * np.asarray(sh_dc, dtype=np.float64)) * 255), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------
def select_points(
    gaussians_world: Gaussians,
    cam_from_world: np.ndarray,
    cameras: Sequence[Camera],
    camera_index: np.ndarray,
    observers: np.ndarray,
    depths: Optional[np.ndarray],
    *,
    min_opacity: float,
    max_points: int,
    min_views: int = 2,
    depth_tolerance: float = 0.05,
    outlier_neighbors: int = 20,
    outlier_std_ratio: float = 2.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]], dict]:
    """Choose the points3D and their observations (working resolution).

    ``cam_from_world`` [N, 4, 4] world; ``cameras`` working-resolution cameras indexed by
    ``camera_index`` [N]; ``observers`` [J] frame indices tested for visibility; ``depths``
    [J, H, W] rendered z-depth maps of the observers (or None).
    Returns ``xyz`` [P, 3] world, ``rgb`` [P, 3] uint8, per observer ``(point_idx [M], uv [M, 2])``
    with uv in OpenCV working-resolution pixels, and the per-stage counts.
    """
    means = gaussians_world.means.detach().cpu().double().numpy()
    opac = gaussians_world.opacities.detach().cpu().double().numpy()
    dc = gaussians_world.sh_dc.detach().cpu().double().numpy()
    counts = {"gaussians": int(len(means))}
    finite = np.isfinite(means).all(1)
    cand = np.nonzero(finite & (opac >= min_opacity))[0]
    counts["opacity"] = int(len(cand))
    rng = np.random.default_rng(seed)
    # Visibility is the costly step: test a generous random subset only.
    budget = max(3 * max_points, 1)
    if len(cand) > budget:
        cand = np.sort(rng.choice(cand, budget, replace=False))
    pts = means[cand]
    bounds = [_undistorted_bounds(c) for c in cameras]
    radius2 = [c.max_radius2() for c in cameras]

    def observe(j: int) -> tuple[np.ndarray, np.ndarray]:
        f = observers[j]
        ci = camera_index[f]
        cam = cameras[ci]
        idx, uv, z = project_frame(pts, cam_from_world[f], cam, bounds[ci], radius2[ci])
        if depths is not None:
            vis = _visible_depth_map(uv, z, depths[j], depth_tolerance)
        else:
            cell = max(2, int(round(min(cam.width, cam.height) / 60)))
            vis = _visible_zbuffer(uv, z, cam.width, cam.height, depth_tolerance, cell)
        return idx[vis], uv[vis]

    # Frames are independent and NumPy releases the interpreter lock inside each array
    # operation, so threads share the frames (map keeps their order: same result as a loop).
    workers = _observer_workers(len(observers))
    if workers > 1:
        with ThreadPoolExecutor(workers, thread_name_prefix="export-visibility") as pool:
            per_obs = list(pool.map(observe, range(len(observers))))
    else:
        per_obs = [observe(j) for j in range(len(observers))]
    nviews = np.zeros(len(cand), dtype=np.int64)
    for idx, _ in per_obs:
        nviews[idx] += 1  # a frame sees a point at most once
    keep = np.nonzero(nviews >= min_views)[0]
    counts["visibility"] = int(len(keep))
    keep = keep[_remove_outliers(pts[keep], outlier_neighbors, outlier_std_ratio)]
    counts["outliers"] = int(len(keep))
    if len(keep) > max_points:
        keep = np.sort(rng.choice(keep, max_points, replace=False))
    counts["points3D"] = int(len(keep))

    remap = np.full(len(cand), -1, dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    xyz = pts[keep]
    obs = []
    for idx, uv in per_obs:
        local = remap[idx]
        ok = local >= 0
        obs.append((local[ok], uv[ok]))
    return xyz, sh_dc_to_rgb8(dc[cand[keep]]), obs, counts


def _check_frames(frames: Sequence[Frame], cam_from_world: np.ndarray, camera: Camera | Sequence[Camera],
                  camera_assignment: Optional[Sequence[int]]) -> tuple[np.ndarray, list[Camera], np.ndarray]:
    """Validate the frames, poses and cameras of an export: ``cam_from_world`` [N, 4, 4] float64,
    the working cameras and each frame's camera index [N]. Raises ExportError."""
    n = len(frames)
    T = np.asarray(cam_from_world, dtype=np.float64)
    if T.shape != (n, 4, 4):
        raise ExportError(f"cam_from_world must be [{n}, 4, 4] (one per frame), got {T.shape}")
    if not np.isfinite(T).all():
        bad = [frames[i].name for i in np.nonzero(~np.isfinite(T).all((1, 2)))[0][:5]]
        raise ExportError(f"non-finite poses for frames {bad}")
    if n == 0:
        raise ExportError("no frames to export")
    if len({f.name for f in frames}) != n:
        raise ExportError("frame names must be unique (they become COLMAP image names)")

    if isinstance(camera, Camera):
        working = [camera]
        cam_idx = np.zeros(n, dtype=np.int64)
    else:
        working = list(camera)
        if camera_assignment is None:
            if len(working) != 1:
                raise ExportError("several cameras need camera_assignment (camera index per frame)")
            camera_assignment = [0] * n
        cam_idx = np.asarray(camera_assignment, dtype=np.int64)
        if cam_idx.shape != (n,) or cam_idx.min() < 0 or cam_idx.max() >= len(working):
            raise ExportError(f"camera_assignment must be [{n}] indices < {len(working)}")
    return T, working, cam_idx


def _frames_reconstruction(frames: Sequence[Frame], T: np.ndarray, exported: Sequence[Camera], cam_idx: np.ndarray,
                           model: str, keypoints: Optional[dict] = None):
    """A pycolmap.Reconstruction with the exported cameras and every frame registered (ids as in
    the module docstring); ``keypoints`` {frame position: [M, 2] COLMAP pixels}, none if absent."""
    import pycolmap

    keypoints = keypoints or {}
    rec = pycolmap.Reconstruction()
    for ci, c in enumerate(exported):
        rec.add_camera_with_trivial_rig(to_pycolmap_camera(c, model, ci + 1))
    for i, fr in enumerate(frames):
        uv = keypoints.get(i, np.zeros((0, 2)))
        image = pycolmap.Image(name=fr.name, keypoints=np.ascontiguousarray(uv, dtype=np.float64),
                               camera_id=int(cam_idx[i]) + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, _rigid3d(T[i]))
    return rec


def colmap_frames_model(frames: Sequence[Frame], cam_from_world: np.ndarray, camera: Camera | Sequence[Camera],
                        image_size: Optional[tuple[int, int]] = None, settings: Optional[ExportSettings] = None,
                        *, camera_assignment: Optional[Sequence[int]] = None):
    """The cameras and images that :func:`write_colmap_model` writes for these arguments, without
    keypoints or points3D, as a pycolmap.Reconstruction (in memory).

    Everything that depends on the cameras alone (the undistorted images) can start from it
    while the points3D are still being chosen. Raises ExportError as write_colmap_model does.
    """
    settings = settings or ExportSettings()
    frames = list(frames)
    T, working, cam_idx = _check_frames(frames, cam_from_world, camera, camera_assignment)
    exported = export_cameras(working, image_size, settings.camera_model)
    return _frames_reconstruction(frames, T, exported, cam_idx, settings.camera_model)


def write_colmap_model(
    out_dir: str | os.PathLike,
    frames: Sequence[Frame],
    cam_from_world: np.ndarray,
    camera: Camera | Sequence[Camera],
    gaussians_world: Optional[Gaussians],
    image_size: Optional[tuple[int, int]] = None,
    settings: Optional[ExportSettings] = None,
    *,
    camera_assignment: Optional[Sequence[int]] = None,
    keyframe_indices: Optional[Sequence[int]] = None,
    keyframe_depths: Optional[np.ndarray] = None,
    min_views: int = 2,
    depth_tolerance: float = 0.05,
    seed: int = 0,
) -> ColmapModelInfo:
    """Write the COLMAP model to ``OUT/sparse/0`` (binary; also text if ``settings.text``).

    Args:
        out_dir: the run folder OUT.
        frames: [N] every input frame; ``frame.name`` becomes the image name.
        cam_from_world: [N, 4, 4] float64 world poses (OpenCV axes), one per frame.
        camera: the shared working-resolution camera, or a list of cameras (one per submap)
            with ``camera_assignment`` [N] giving each frame's camera index.
        gaussians_world: the merged map in the world frame (None: no points3D).
        image_size: (width, height) of the images in OUT/images; cameras are rescaled to it
            (None: the working resolution).
        settings: ``camera_model`` (OPENCV needs k3 == 0; raise otherwise), ``text``,
            ``max_points``, ``min_point_opacity``.
        keyframe_indices: [K] frame indices used as observers for visibility and tracks
            (None: every frame).
        keyframe_depths: [K, H, W] rendered expected z-depth of those frames at the working
            resolution, in WORLD units (a submap's ``SubmapResult.depth`` times the scale ``s``
            of its ``world_from_submap``), 0 = no coverage; None uses a z-buffer of the centres.
        min_views: minimum number of observers that see a point.
        depth_tolerance: relative depth agreement for an observation.

    Returns:
        ColmapModelInfo (``os.fspath(info)`` is the model folder).
    """
    import pycolmap

    settings = settings or ExportSettings()
    out_dir = Path(out_dir)
    frames = list(frames)
    n = len(frames)
    T, working, cam_idx = _check_frames(frames, cam_from_world, camera, camera_assignment)
    model = settings.camera_model
    exported = export_cameras(working, image_size, model)

    observers = np.arange(n) if keyframe_indices is None else np.asarray(keyframe_indices, dtype=np.int64)
    if keyframe_depths is not None:
        keyframe_depths = np.asarray(keyframe_depths)
        if keyframe_depths.ndim != 3 or len(keyframe_depths) != len(observers):
            raise ExportError(f"keyframe_depths must be [{len(observers)}, H, W], got {keyframe_depths.shape}")
        for j, f in enumerate(observers):
            c = working[cam_idx[f]]
            if keyframe_depths.shape[1:] != (c.height, c.width):
                raise ExportError(f"depth maps are {keyframe_depths.shape[1:]} but the working camera "
                                  f"is {c.height}x{c.width} (H x W)")

    if gaussians_world is not None and len(gaussians_world) > 0:
        xyz, rgb, obs_work, counts = select_points(
            gaussians_world, T, working, cam_idx, observers, keyframe_depths,
            min_opacity=settings.min_point_opacity, max_points=settings.max_points,
            min_views=min_views, depth_tolerance=depth_tolerance, seed=seed)
    else:
        xyz, rgb, obs_work, counts = np.zeros((0, 3)), np.zeros((0, 3), np.uint8), [], {"gaussians": 0}

    # Observations in exported (COLMAP) pixels. Camera.scaled maps OpenCV pixels affinely,
    # u_exported = s (u_working + 0.5) - 0.5, so no second projection is needed; COLMAP adds 0.5.
    keypoints: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for (local, uv), f in zip(obs_work, observers):
        w, e = working[cam_idx[f]], exported[cam_idx[f]]
        s = np.array([e.width / w.width, e.height / w.height])
        keypoints[int(f)] = (local, (uv + 0.5) * s)

    rec = _frames_reconstruction(frames, T, exported, cam_idx, model, {f: uv for f, (_, uv) in keypoints.items()})
    obs_point, obs_image, obs_key = [], [], []  # one entry per observation: point, image id, keypoint
    for i in range(n):
        local = keypoints[i][0] if i in keypoints else np.zeros(0, np.int64)
        obs_point.append(local)
        obs_image.append(np.full(len(local), i + 1, dtype=np.int64))
        obs_key.append(np.arange(len(local), dtype=np.int64))
    # Tracks grouped by point with NumPy (a stable sort keeps each track in image order); the
    # per-observation Python work left is one add_element with plain ints (millions of them).
    if obs_point:
        pt = np.concatenate(obs_point)
        order = np.argsort(pt, kind="stable")
        img_ids, key_ids = np.concatenate(obs_image)[order].tolist(), np.concatenate(obs_key)[order].tolist()
        ends = np.cumsum(np.bincount(pt, minlength=len(xyz))).tolist()
    else:
        img_ids, key_ids, ends = [], [], [0] * len(xyz)
    start = 0
    for p in range(len(xyz)):
        track = pycolmap.Track()
        for j in range(start, ends[p]):
            track.add_element(img_ids[j], key_ids[j])
        start = ends[p]
        rec.add_point3D(xyz[p], track, rgb[p])
    rec.update_point_3d_errors()

    info = ColmapModelInfo(
        path=out_dir / "sparse" / "0", camera_model=model, num_cameras=len(exported),
        num_images=rec.num_reg_images(), num_points3D=rec.num_points3D(),
        num_observations=int(rec.compute_num_observations()),
        mean_track_length=float(rec.compute_mean_track_length()) if len(xyz) else 0.0,
        mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()) if len(xyz) else 0.0,
        points_filtered=counts)
    if rec.num_reg_images() != n:
        raise ExportError(f"internal error: {rec.num_reg_images()} of {n} images registered")
    (out_dir / "sparse").mkdir(parents=True, exist_ok=True)
    with staging(info.path, directory=True) as tmp:
        try:
            rec.write(tmp)
            if settings.text:
                rec.write_text(tmp)
        except (RuntimeError, ValueError) as e:  # pycolmap reports I/O failures as RuntimeError
            raise ExportError(f"cannot write the COLMAP model to {info.path}: {e}") from e
        verify_model(tmp, info.num_images, info.num_points3D, final=info.path)
    log.info("COLMAP model: %d images, %d points3D (mean track %.1f, reprojection %.3f px) -> %s",
             info.num_images, info.num_points3D, info.mean_track_length,
             info.mean_reprojection_error_px, info.path)
    return info


def verify_model(model_dir: Path, num_images: int, num_points3D: int, final: Optional[Path] = None) -> None:
    """Read a written model back and check its counts.

    COLMAP's writers do not report a failed write (a full disk leaves truncated files), so every
    model is verified before it is renamed into place. Raises ExportError.
    """
    import pycolmap

    where = final or model_dir
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
        ok = rec.num_reg_images() == num_images and rec.num_points3D() == num_points3D
    except Exception as e:  # truncated files raise anything from IndexError to RuntimeError
        ok, rec = False, None
        log.debug("reading back %s failed: %s", model_dir, e)
    if not ok:
        free = shutil.disk_usage(model_dir).free
        raise ExportError(f"writing the COLMAP model to {where} failed (the written files do not read back; "
                          f"{free / 2**20:.1f} MiB free on that disk)")


def read_colmap_model(model_dir: str | os.PathLike):
    """Read a model with pycolmap (for tests and ``compare``)."""
    import pycolmap

    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ExportError(f"no COLMAP model at {model_dir}")
    return pycolmap.Reconstruction(str(model_dir))


def colmap_camera_to_ours(cam) -> Camera:
    """A pycolmap.Camera -> our Camera (OpenCV pixel convention)."""
    return Camera.from_colmap(cam.model.name, int(cam.width), int(cam.height), list(cam.params))
