"""Gaussian initialisation from a depth prior (paper: "Gaussian initialization from depth").

Following MonoGS, every ``stride``-th pixel with a valid depth becomes one Gaussian centred
at its back-projected point (through the current calibration, distortion included, as
:func:`colmap_vggtgs.camera.backproject_depth` does),
coloured by the pixel, with identity rotation, opacity 0.5 and an isotropic scale of
a tenth of the nearest-neighbour distance among the points of the same frame.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree
import torch

from ..camera import Camera, unproject_pixels
from ..errors import OptimizationError
from ..types import Gaussians, WindowPrior

logger = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814  # Y_0^0: colour = 0.5 + SH_C0 * sh_dc
MIN_DEPTH = 1e-8  # the paper's validity threshold on the prior depth


def rgb_to_sh_dc(rgb: torch.Tensor) -> torch.Tensor:
    """[..., 3] colours in [0, 1] -> degree-0 SH coefficients."""
    return (rgb - 0.5) / SH_C0


def sh_dc_to_rgb(sh_dc: torch.Tensor) -> torch.Tensor:
    return sh_dc * SH_C0 + 0.5


def nearest_neighbour_distance(points: np.ndarray) -> np.ndarray:
    """[N, 3] -> [N] distance of each point to its nearest other point (KD-tree).

    Coincident points (distance 0) and single-point inputs get the median positive
    distance (or 1 when none exists) so that log-scales stay finite.
    """
    n = len(points)
    if n < 2:
        return np.ones(n, dtype=np.float64)
    d, _ = cKDTree(points).query(points, k=2)
    d = d[:, 1]
    pos = d[d > 0]
    fill = float(np.median(pos)) if len(pos) else 1.0
    return np.where(d > 0, d, fill)


def init_gaussians_from_prior(prior: WindowPrior, camera: Camera, stride: int,
                              device: torch.device | str = "cpu", *, return_host: bool = False,
                              scale_factor: float = 0.1):
    """Create one Gaussian per ``stride``-th valid depth pixel of every frame of the window.

    Args:
        prior: the window prior; uses ``images`` [S, H, W, 3], ``depth`` [S, H, W] (window
            units), ``valid`` [S, H, W] and ``cam_from_world`` [S, 4, 4] (window frame).
        camera: the calibration to back-project through (working resolution H x W).
        stride: pixel stride of the sampling grid (every ``stride``-th row and column, the grid
            centred in the image).
        device: where the returned tensors live.
        scale_factor: initial isotropic scale as a fraction of the nearest-neighbour distance
            (the paper's 0.1; larger values cover more of the image at the start, which small
            images with few iterations need).

    Returns:
        Gaussians in the window (submap) frame, float32, with ``sh_rest`` of shape [N, 0, 3]
        and ``observations`` None. With ``return_host``: ``(gaussians, host)``, ``host`` [N] int64
        the frame each Gaussian was back-projected from.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    S, H, W = prior.depth.shape
    if (camera.width, camera.height) != (W, H):
        raise ValueError(f"camera is {camera.width}x{camera.height} but the prior is {W}x{H}")
    if prior.images.shape[:3] != (S, H, W) or prior.valid.shape != (S, H, W):
        raise ValueError(f"prior arrays disagree: images {prior.images.shape}, depth {prior.depth.shape}, "
                         f"valid {prior.valid.shape}")
    params = torch.as_tensor(camera.params(), dtype=torch.float64)
    # The sampling grid is centred in the image (equal margins on both sides) so that the
    # uncovered border strips left by the stride do not bias the focal length upwards.
    oy, ox = (H - 1 - (H - 1) // stride * stride) // 2, (W - 1 - (W - 1) // stride * stride) // 2
    rows, cols = np.arange(oy, H, stride), np.arange(ox, W, stride)
    gy, gx = np.meshgrid(rows, cols, indexing="ij")
    pix = torch.as_tensor(np.stack([gx, gy], -1).reshape(-1, 2), dtype=torch.float64)
    xy = unproject_pixels(pix, params).numpy()  # [P, 2] undistorted normalised coordinates
    means, colors, log_scales, hosts = [], [], [], []
    for i in range(S):
        d = prior.depth[i][gy, gx].reshape(-1).astype(np.float64)
        keep = prior.valid[i][gy, gx].reshape(-1) & np.isfinite(d) & (d > MIN_DEPTH)
        if not keep.any():
            continue
        pts_cam = np.concatenate([xy[keep] * d[keep, None], d[keep, None]], 1)  # camera frame
        T = np.asarray(prior.cam_from_world[i], dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        pts_world = (pts_cam - t) @ R  # x_world = R^T (x_cam - t), row-vector form
        rgb = prior.images[i][gy, gx].reshape(-1, 3)[keep]
        d_nn = nearest_neighbour_distance(pts_world)
        means.append(pts_world)
        colors.append(rgb)
        log_scales.append(np.log(scale_factor * d_nn))
        hosts.append(np.full(len(pts_world), i, dtype=np.int64))
    if not means:
        raise OptimizationError("no valid depth pixels in the window prior: cannot initialise Gaussians "
                                "(check the frontend's depth and validity masks)")
    means_t = torch.as_tensor(np.concatenate(means), dtype=torch.float32, device=device)
    n = means_t.shape[0]
    rgb_t = torch.as_tensor(np.concatenate(colors), dtype=torch.float32, device=device).clamp(0, 1)
    ls = torch.as_tensor(np.concatenate(log_scales), dtype=torch.float32, device=device)
    quats = torch.zeros(n, 4, dtype=torch.float32, device=device)
    quats[:, 0] = 1.0
    logger.debug("initialised %d Gaussians from %d frames (stride %d)", n, S, stride)
    g = Gaussians(
        means=means_t,
        quats=quats,
        log_scales=ls[:, None].expand(n, 3).contiguous(),
        opacity_logits=torch.zeros(n, dtype=torch.float32, device=device),
        sh_dc=rgb_to_sh_dc(rgb_t),
        sh_rest=torch.zeros(n, 0, 3, dtype=torch.float32, device=device),
    )
    if return_host:
        return g, torch.as_tensor(np.concatenate(hosts), device=device)
    return g
