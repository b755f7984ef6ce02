"""COLMAP sparse model writer for a bundle-adjusted :class:`~colmap_vggtgs.sfm.model.SparseModel`.

The camera, the poses and the points3D all come from the model's final adjustment: every
track element is a measured SIFT keypoint, and the reprojection errors are those the adjustment
left. Written as COLMAP ``OPENCV`` (or ``FULL_OPENCV``) at the size of ``OUT/images``, with the
images named by their frame names (the model's workspace names may differ), registered images
only (as COLMAP writes them), and point colours read from the images.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.errors import ExportError
from colmap_vggtgs.types import Frame

from colmap_vggtgs.io.atomic import staging
from .colmap_model import ColmapModelInfo, to_pycolmap_camera, verify_model

log = logging.getLogger(__name__)


def export_reconstruction(model, frames: Sequence[Frame], image_size: tuple[int, int], camera_model: str = "OPENCV",
                          image_dir: Optional[Path] = None):
    """A copy of ``model.reconstruction`` as it is exported: images renamed to their frames'
    names, unregistered ones removed, the camera in ``camera_model`` at ``image_size`` (keypoints
    rescaled with it), colours from ``image_dir`` (the model's workspace images) when given.
    Returns ``(reconstruction, camera)``."""
    import pycolmap

    if camera_model not in ("OPENCV", "FULL_OPENCV"):
        raise ExportError(f"camera model must be OPENCV or FULL_OPENCV, got {camera_model!r}")
    src = model.reconstruction
    rec = pycolmap.Reconstruction(src)
    if image_dir is not None:
        rec.extract_colors_for_all_images(str(image_dir))
    W, H = (int(v) for v in image_size)
    w0, h0 = model.image_size
    if abs(W / w0 - H / h0) > 0.02 * max(W / w0, H / h0):
        raise ExportError(f"image size {W}x{H} does not have the aspect ratio of the model's {w0}x{h0}")
    camera: Camera = model.camera.scaled(W, H)
    cam_id = next(iter(rec.cameras))
    rec.cameras[cam_id] = to_pycolmap_camera(camera, camera_model, cam_id)
    sx, sy = W / w0, H / h0
    names = {f.index: f.name for f in frames}
    for image_id, fi in model.frame_of_image.items():
        im = rec.images[image_id]
        if not im.has_pose:
            continue
        im.name = names[fi]
        if (sx, sy) != (1.0, 1.0):  # COLMAP pixels scale about the image corner
            for p in im.points2D:
                p.xy = np.asarray(p.xy) * (sx, sy)
    rec.update_point_3d_errors()
    return rec, camera


def write_sparse_model(out_dir: str | os.PathLike, model, frames: Sequence[Frame], image_size: tuple[int, int],
                       camera_model: str = "OPENCV", text: bool = False,
                       image_dir: Optional[Path] = None) -> ColmapModelInfo:
    """Write ``model`` as ``OUT/sparse/0`` (binary, and text with ``text``), verified before it
    replaces any earlier model. Returns what was written."""
    rec, _ = export_reconstruction(model, frames, image_size, camera_model, image_dir)
    out_dir = Path(out_dir)
    n_points = int(rec.num_points3D())
    info = ColmapModelInfo(
        path=out_dir / "sparse" / "0", camera_model=camera_model, num_cameras=int(rec.num_cameras()),
        num_images=int(rec.num_reg_images()), num_points3D=n_points,
        num_observations=int(rec.compute_num_observations()),
        mean_track_length=float(rec.compute_mean_track_length()) if n_points else 0.0,
        mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()) if n_points else 0.0,
        points_filtered={"source": "sfm tracks", "points": n_points})
    (out_dir / "sparse").mkdir(parents=True, exist_ok=True)
    with staging(info.path, directory=True) as tmp:
        try:
            rec.write(tmp)
            if text:
                rec.write_text(tmp)
        except (RuntimeError, ValueError) as e:  # pycolmap reports I/O failures as RuntimeError
            raise ExportError(f"cannot write the COLMAP model to {info.path}: {e}") from e
        verify_model(tmp, info.num_images, info.num_points3D, final=info.path)
    log.info("COLMAP model: %d images, %d points3D from measured tracks (mean track %.1f, reprojection %.2f px) -> %s",
             info.num_images, info.num_points3D, info.mean_track_length, info.mean_reprojection_error_px, info.path)
    return info
