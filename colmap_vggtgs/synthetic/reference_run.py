"""Run folders built from known poses, calibration and depth (ground truth or references).

Used by the exporter and ``compare`` tests, and to make a reference OUT folder from a
benchmark's ground truth (``compare`` then measures COLMAP against it).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from ..camera import Camera, backproject_depth
from ..config import ExportSettings
from ..exporters.calibration import write_calibration
from ..exporters.colmap_model import write_colmap_model
from ..exporters.images import link_images
from ..exporters.ply import write_gaussians_ply
from ..exporters.trajectory import write_trajectories
from ..exporters.undistort import write_undistorted
from ..types import Frame, Gaussians

SH_C0 = 0.28209479177387814


def gaussians_from_depth(images: np.ndarray, depth: np.ndarray, cam_from_world: np.ndarray, camera: Camera,
                         stride: int = 4, frame_indices: Optional[Sequence[int]] = None,
                         opacity: float = 0.9) -> tuple[Gaussians, np.ndarray]:
    """Gaussians on the surface seen by depth maps: one per ``stride`` pixel of each frame.

    ``images`` [N, H, W, 3] in [0, 1]; ``depth`` [N, H, W] z-depth (0 = none); ``cam_from_world``
    [N, 4, 4]; ``camera`` at W x H. Returns the Gaussians (world frame) and their source
    ``[M, 3]`` (frame index, pixel x, pixel y) in OpenCV pixels.
    """
    idx = range(len(depth)) if frame_indices is None else frame_indices
    params = torch.as_tensor(camera.params())
    means, cols, src, sizes = [], [], [], []
    for i in idx:
        d = torch.as_tensor(np.asarray(depth[i], dtype=np.float64))
        pc = backproject_depth(d, params, stride).reshape(-1, 3).numpy()
        ys, xs = np.meshgrid(np.arange(0, camera.height, stride), np.arange(0, camera.width, stride), indexing="ij")
        ok = pc[:, 2] > 0
        T = np.asarray(cam_from_world[i], dtype=np.float64)
        pw = (pc[ok] - T[:3, 3]) @ T[:3, :3]  # R^T (x - t)
        means.append(pw)
        cols.append(np.asarray(images[i])[::stride, ::stride].reshape(-1, 3)[ok])
        src.append(np.stack([np.full(ok.sum(), i), xs.reshape(-1)[ok], ys.reshape(-1)[ok]], 1))
        sizes.append(pc[ok, 2] * stride / camera.fx / 2)  # half the footprint of a stride cell
    m = np.concatenate(means)
    n = len(m)
    g = Gaussians(
        means=torch.as_tensor(m, dtype=torch.float32),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        log_scales=torch.as_tensor(np.log(np.concatenate(sizes)), dtype=torch.float32)[:, None].repeat(1, 3),
        opacity_logits=torch.full((n,), float(np.log(opacity / (1 - opacity)))),
        sh_dc=torch.as_tensor((np.concatenate(cols) - 0.5) / SH_C0, dtype=torch.float32),
        sh_rest=torch.zeros(n, 0, 3))
    return g, np.concatenate(src).astype(np.float64)


def write_reference_run(out_dir: str | os.PathLike, frames: Sequence[Frame], cam_from_world: np.ndarray,
                        camera: Camera, gaussians: Optional[Gaussians] = None,
                        image_size: Optional[tuple[int, int]] = None,
                        settings: Optional[ExportSettings] = None,
                        keyframe_indices: Optional[Sequence[int]] = None,
                        keyframe_depths: Optional[np.ndarray] = None, load_image=None,
                        undistorted: bool = False) -> Path:
    """Write a run folder (sparse/0, images, gaussians.ply, trajectories, calibration.json).

    The frames need files (or ``load_image``). Returns ``out_dir``.
    """
    settings = settings or ExportSettings()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    link_images(out_dir, frames, copy=settings.copy_images, load_image=load_image)
    write_colmap_model(out_dir, frames, cam_from_world, camera, gaussians, image_size, settings,
                       keyframe_indices=keyframe_indices, keyframe_depths=keyframe_depths)
    if gaussians is not None:
        write_gaussians_ply(out_dir / "gaussians.ply", gaussians)
    write_trajectories(out_dir, frames, cam_from_world, keyframe_indices)
    write_calibration(out_dir, camera, settings.camera_model, image_size)
    if undistorted:
        write_undistorted(out_dir)
    return out_dir
