"""VGGT camera encoding "absT_quaR_FoV" <-> extrinsics / intrinsics.

``pose_enc[..., 9]`` = ``[t_x, t_y, t_z, q_x, q_y, q_z, q_w, fov_h, fov_w]``:

* ``[R | t]`` maps world (frame-0 camera) points to camera coordinates
  (``cam_from_world``), OpenCV axes (x right, y down, z forward);
* the quaternion is scalar-last and need not be unit length (``s = 2 / |q|^2``);
* FoVs are full angles in radians; with the model input size ``(H, W)``:
  ``fx = (W/2) / tan(fov_w/2)``, ``fy = (H/2) / tan(fov_h/2)``, ``cx = W/2``, ``cy = H/2``.
  A FoV of 0 (the head's ReLU clipped it) gives an infinite focal length.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "quat_to_rotmat",
    "rotmat_to_quat",
    "pose_encoding_to_extri_intri",
    "extri_intri_to_pose_encoding",
    "depth_to_world_points",
]


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Quaternion ``[..., 4]`` (x, y, z, w; any non-zero norm) -> rotation ``[..., 3, 3]``."""
    x, y, z, w = q.unbind(-1)
    s = 2.0 / (q * q).sum(-1)
    m = torch.stack(
        (
            1 - s * (y * y + z * z),
            s * (x * y - z * w),
            s * (x * z + y * w),
            s * (x * y + z * w),
            1 - s * (x * x + z * z),
            s * (y * z - x * w),
            s * (x * z - y * w),
            s * (y * z + x * w),
            1 - s * (x * x + y * y),
        ),
        dim=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def _sqrt_pos(x: Tensor) -> Tensor:
    return torch.where(x > 0, torch.sqrt(torch.clamp(x, min=0)), torch.zeros_like(x))


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Rotation ``[..., 3, 3]`` -> unit quaternion ``[..., 4]`` (x, y, z, w) with ``w >= 0``.

    Uses the best-conditioned of the four closed-form candidates.
    """
    batch = R.shape[:-2]
    m = R.reshape(batch + (9,))
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m.unbind(-1)
    q_abs = _sqrt_pos(
        torch.stack(
            (
                1.0 + m00 + m11 + m22,
                1.0 + m00 - m11 - m22,
                1.0 - m00 + m11 - m22,
                1.0 - m00 - m11 + m22,
            ),
            dim=-1,
        )
    )
    # candidates in (w, x, y, z) order, one row per pivot
    cand = torch.stack(
        (
            torch.stack((q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01), dim=-1),
            torch.stack((m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20), dim=-1),
            torch.stack((m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21), dim=-1),
            torch.stack((m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2), dim=-1),
        ),
        dim=-2,
    )
    floor = torch.tensor(0.1, dtype=q_abs.dtype, device=q_abs.device)
    cand = cand / (2.0 * q_abs[..., None].maximum(floor))
    idx = q_abs.argmax(dim=-1)
    wxyz = torch.gather(cand, -2, idx[..., None, None].expand(batch + (1, 4))).squeeze(-2)
    xyzw = wxyz[..., [1, 2, 3, 0]]
    return torch.where(xyzw[..., 3:4] < 0, -xyzw, xyzw)


def pose_encoding_to_extri_intri(pose_enc: Tensor, image_size_hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Decode ``pose_enc [..., 9]``.

    Args:
        pose_enc: ``[..., 9]`` absT_quaR_FoV encodings.
        image_size_hw: (H, W) of the images that were fed to the model.
    Returns:
        ``cam_from_world [..., 3, 4]`` and ``K [..., 3, 3]`` (float32 K, like the reference).
    """
    H, W = int(image_size_hw[0]), int(image_size_hw[1])
    t = pose_enc[..., :3]
    R = quat_to_rotmat(pose_enc[..., 3:7])
    extr = torch.cat((R, t[..., None]), dim=-1)
    fy = (H / 2.0) / torch.tan(pose_enc[..., 7] / 2.0)
    fx = (W / 2.0) / torch.tan(pose_enc[..., 8] / 2.0)
    K = torch.zeros(pose_enc.shape[:-1] + (3, 3), device=pose_enc.device, dtype=torch.float32)
    K[..., 0, 0] = fx
    K[..., 1, 1] = fy
    K[..., 0, 2] = W / 2.0
    K[..., 1, 2] = H / 2.0
    K[..., 2, 2] = 1.0
    return extr, K


def extri_intri_to_pose_encoding(extrinsics: Tensor, intrinsics: Tensor, image_size_hw: tuple[int, int]) -> Tensor:
    """Inverse of :func:`pose_encoding_to_extri_intri` (principal point is ignored).

    Args:
        extrinsics: ``[..., 3, 4]`` cam_from_world; intrinsics: ``[..., 3, 3]``.
        image_size_hw: (H, W) of the model input.
    Returns:
        ``[..., 9]`` float32, quaternion normalised with ``w >= 0``.
    """
    H, W = int(image_size_hw[0]), int(image_size_hw[1])
    quat = rotmat_to_quat(extrinsics[..., :3, :3])
    t = extrinsics[..., :3, 3]
    fov_h = 2 * torch.atan((H / 2) / intrinsics[..., 1, 1])
    fov_w = 2 * torch.atan((W / 2) / intrinsics[..., 0, 0])
    return torch.cat((t, quat, fov_h[..., None], fov_w[..., None]), dim=-1).float()


def depth_to_world_points(depth: Tensor, cam_from_world: Tensor, K: Tensor) -> Tensor:
    """Unproject z-depth maps to world points (the reference's recommended path).

    Pixel ``(u, v)`` = (column, row) integer indices (no +0.5 offset):
    ``p_cam = ((u - cx) d / fx, (v - cy) d / fy, d)``, ``p_world = R^T (p_cam - t)``.

    Args:
        depth: ``[S, H, W]`` or ``[S, H, W, 1]``.
        cam_from_world: ``[S, 3, 4]``; K: ``[S, 3, 3]``.
    Returns:
        ``[S, H, W, 3]`` in the dtype of ``depth`` (use float64 inputs for the reference's
        NumPy precision).
    """
    if depth.dim() == 4:
        depth = depth[..., 0]
    S, H, W = depth.shape
    dt, dev = depth.dtype, depth.device
    K = K.to(dt)
    E = cam_from_world.to(dt)
    u = torch.arange(W, dtype=dt, device=dev)[None, None, :]
    v = torch.arange(H, dtype=dt, device=dev)[None, :, None]
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
    cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    x = (u - cx) * depth / fx
    y = (v - cy) * depth / fy
    p = torch.stack((x, y, depth), dim=-1)  # [S, H, W, 3]
    R, t = E[:, :3, :3], E[:, :3, 3]
    return torch.einsum("sji,shwj->shwi", R, p - t[:, None, None, :])
