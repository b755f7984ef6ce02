"""COLMAP models of the same images to train splats on: pycolmap's own SfM, and ground truth.

* :func:`pycolmap_sfm_model`: pycolmap SfM of the images (SIFT at full resolution, exhaustive
  matching up to 50 images and sequential beyond, incremental mapping, one shared OPENCV
  camera: :func:`colmap_vggtgs.eval.compare.run_colmap_sfm`), its largest model written to
  ``WORK/sparse/0``.
* :func:`ground_truth_model`: the ground-truth camera and poses with points3D triangulated from
  SIFT matches with those poses held fixed (pycolmap ``triangulate_points``, COLMAP's
  ``point_triangulator``: poses and intrinsics are not refined), in ``WORK/sparse/0``.
* :func:`undistort_model`: ``WORK/undistorted/{images,sparse/0}`` (PINHOLE), with
  ``pycolmap.undistort_images`` as the run's own ``OUT/undistorted``
  (:func:`colmap_vggtgs.exporters.undistort.write_undistorted`).
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..camera import Camera
from ..errors import EvaluationError

log = logging.getLogger(__name__)

SEQUENTIAL_ABOVE = 50  # images: exhaustive matching up to this many, sequential (overlap 10) beyond


@dataclass
class BuiltModel:
    """A COLMAP model written for training (distorted cameras; see :func:`undistort_model`)."""

    model_dir: Path  # WORK/sparse/0
    num_images: int  # images in the model (registered)
    num_points3D: int
    timings: dict[str, float] = field(default_factory=dict)  # seconds per step
    camera: Optional[Camera] = None  # the shared camera (OpenCV pixel convention)


def pycolmap_sfm_model(image_dir: str | os.PathLike, names: Sequence[str], work_dir: str | os.PathLike, *,
                       seed: int = 0, num_threads: int = -1) -> BuiltModel:
    """pycolmap's SfM of ``names`` in ``image_dir`` (see the module docstring) -> ``WORK/sparse/0``.

    Raises EvaluationError when no model registers."""
    from ..eval.compare import run_colmap_sfm

    work = Path(work_dir)
    rec, timings, matcher = run_colmap_sfm(image_dir, list(names), work / "sfm", mapper="incremental",
                                           max_image_size=-1, camera_model="OPENCV", num_threads=num_threads,
                                           seed=seed)
    if rec is None or rec.num_reg_images() < 2:
        raise EvaluationError(f"pycolmap SfM registered no model of the {len(names)} images in {image_dir}")
    model_dir = work / "sparse" / "0"
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(model_dir))
    cam = next(iter(rec.cameras.values()))
    log.info("pycolmap SfM (%s matching): %d of %d images registered, %d points3D in %.1f s", matcher,
             rec.num_reg_images(), len(names), rec.num_points3D(), timings.get("total", 0.0))
    return BuiltModel(model_dir, rec.num_reg_images(), rec.num_points3D(), dict(timings),
                      Camera.from_colmap(cam.model.name, int(cam.width), int(cam.height), list(cam.params)))


def _colmap_model_name(camera: Camera) -> str:
    if camera.k3 != 0:
        return "FULL_OPENCV"
    if np.any(camera.dist() != 0):
        return "OPENCV"
    return "PINHOLE"


def ground_truth_model(image_dir: str | os.PathLike, cam_from_world: dict[str, np.ndarray], camera: Camera,
                       work_dir: str | os.PathLike, *, num_threads: int = -1,
                       max_num_features: int = 8192) -> BuiltModel:
    """A COLMAP model of the ground truth: ``camera`` shared by every image, ``cam_from_world``
    ``{name: [4, 4]}`` (world -> camera, OpenCV axes) held fixed, points3D triangulated from SIFT
    matches (see the module docstring). Raises EvaluationError when nothing triangulates."""
    import pycolmap

    from ..sfm.workspace import quiet_colmap

    work = Path(work_dir)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    names = sorted(cam_from_world)
    if len(names) < 2:
        raise EvaluationError(f"ground truth poses for {len(names)} images: need at least 2")
    db = work / "database.db"
    model, params = camera.to_colmap(_colmap_model_name(camera))
    timings = {}
    t0 = time.perf_counter()
    with quiet_colmap():
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = model
        reader.camera_params = ",".join(repr(float(p)) for p in params)
        ext = pycolmap.FeatureExtractionOptions()
        ext.num_threads = num_threads
        ext.use_gpu = False
        ext.sift.max_num_features = max_num_features
        pycolmap.extract_features(db, str(image_dir), image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
        timings["extract"] = time.perf_counter() - t0
        t = time.perf_counter()
        mopt = pycolmap.FeatureMatchingOptions()
        mopt.num_threads = num_threads
        mopt.use_gpu = False
        if len(names) > SEQUENTIAL_ABOVE:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = 10
            pycolmap.match_sequential(db, matching_options=mopt, pairing_options=pairing, device=pycolmap.Device.cpu)
        else:
            pycolmap.match_exhaustive(db, matching_options=mopt, device=pycolmap.Device.cpu)
        timings["match"] = time.perf_counter() - t
        t = time.perf_counter()
        # the database's cameras, rigs, frames and images, with the ground-truth poses on the frames
        dbo = pycolmap.Database.open(str(db))
        try:
            cams, rigs, frames, images = (dbo.read_all_cameras(), dbo.read_all_rigs(), dbo.read_all_frames(),
                                          dbo.read_all_images())
        finally:
            dbo.close()
        if (cams[0].width, cams[0].height) != (camera.width, camera.height):
            raise EvaluationError(f"the images in {image_dir} are {cams[0].width}x{cams[0].height}, the "
                                  f"ground-truth camera {camera.width}x{camera.height}")
        rec = pycolmap.Reconstruction()
        for c in cams:
            rec.add_camera(c)
        for r in rigs:
            rec.add_rig(r)
        name_of = {im.image_id: im.name for im in images}
        for f in frames:
            # trivial rigs (one image per frame): rig_from_world is the image's cam_from_world
            T = cam_from_world[name_of[next(iter(f.data_ids)).id]]
            f.rig_from_world = pycolmap.Rigid3d(np.ascontiguousarray(np.asarray(T, dtype=np.float64)[:3, :4]))
            rec.add_frame(f)
        for im in images:
            rec.add_image(im)
        for f in frames:
            rec.register_frame(f.frame_id)
        model_dir = work / "sparse" / "0"
        model_dir.mkdir(parents=True)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = num_threads
        try:
            rec = pycolmap.triangulate_points(rec, str(db), str(image_dir), str(model_dir), clear_points=True,
                                              options=opts, refine_intrinsics=False)
        except (RuntimeError, ValueError) as e:
            raise EvaluationError(f"triangulating the ground-truth model failed: {e}") from e
        timings["triangulate"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    if rec.num_points3D() == 0:
        raise EvaluationError("no points3D triangulated with the ground-truth poses (do camera and poses match "
                              "the images?)")
    rec.write(str(model_dir))
    log.info("ground-truth model: %d images, %d points3D triangulated (%.2f px mean reprojection error) in %.1f s",
             rec.num_reg_images(), rec.num_points3D(), rec.compute_mean_reprojection_error(), timings["total"])
    return BuiltModel(model_dir, rec.num_reg_images(), rec.num_points3D(), timings, camera)


def undistort_model(model_dir: str | os.PathLike, image_dir: str | os.PathLike,
                    work_dir: str | os.PathLike) -> Path:
    """``WORK/undistorted/{images,sparse/0}`` from ``model_dir`` (pycolmap.undistort_images at the
    input size, as the run's own ``OUT/undistorted``). Returns ``WORK/undistorted``."""
    from ..exporters.undistort import write_undistorted

    return write_undistorted(work_dir, model_dir=model_dir, image_dir=image_dir)
