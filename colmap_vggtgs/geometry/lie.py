"""SO(3)/SE(3) maps in torch (differentiable, batched) with numpy convenience."""

from __future__ import annotations

import numpy as np
import torch


def skew(w: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] cross-product matrix."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack([
        torch.stack([z, -w[..., 2], w[..., 1]], -1),
        torch.stack([w[..., 2], z, -w[..., 0]], -1),
        torch.stack([-w[..., 1], w[..., 0], z], -1),
    ], -2)


def _coeffs(theta2: torch.Tensor):
    """sin(t)/t, (1-cos t)/t^2, (t - sin t)/t^3 with Taylor expansions near 0."""
    small = theta2 < 1e-8
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(t2)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(t) / t)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(t)) / t2)
    c = torch.where(small, 1.0 / 6 - theta2 / 120, (t - torch.sin(t)) / (t2 * t))
    return a, b, c


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues: [..., 3] axis-angle -> [..., 3, 3]."""
    theta2 = (w * w).sum(-1)
    a, b, _ = _coeffs(theta2)
    K = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> [..., 3] axis-angle (via the quaternion, stable near 0 and pi)."""
    q = rotmat_to_quat_wxyz(R)
    w = q[..., 0].clamp(-1.0, 1.0)
    xyz = q[..., 1:]
    n = xyz.norm(dim=-1)
    angle = 2 * torch.atan2(n, w)
    scale = torch.where(n > 1e-12, angle / n.clamp_min(1e-12), 2.0 / w.clamp_min(1e-12))
    return xyz * scale[..., None]


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """[..., 6] twist (v, w) -> [..., 4, 4] homogeneous transform."""
    v, w = xi[..., :3], xi[..., 3:]
    theta2 = (w * w).sum(-1)
    a, b, c = _coeffs(theta2)
    K = skew(w)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(K.shape)
    KK = K @ K
    R = eye + a[..., None, None] * K + b[..., None, None] * KK
    V = eye + b[..., None, None] * K + c[..., None, None] * KK
    t = (V @ v[..., None])[..., 0]
    T = torch.zeros(xi.shape[:-1] + (4, 4), dtype=xi.dtype, device=xi.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def se3_inverse(T):
    """Inverse of [..., 4, 4] rigid transforms (torch or numpy)."""
    if isinstance(T, np.ndarray):
        out = np.zeros_like(T)
        R = T[..., :3, :3]
        Rt = np.swapaxes(R, -1, -2)
        out[..., :3, :3] = Rt
        out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
        out[..., 3, 3] = 1
        return out
    R = T[..., :3, :3]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1
    return out


def quat_wxyz_to_rotmat(q):
    """[..., 4] (w, x, y, z), any norm -> [..., 3, 3]. Works for torch and numpy."""
    if isinstance(q, np.ndarray):
        return quat_wxyz_to_rotmat(torch.as_tensor(q)).numpy()
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rotmat_to_quat_wxyz(R):
    """[..., 3, 3] -> [..., 4] unit quaternion (w, x, y, z) with w >= 0."""
    if isinstance(R, np.ndarray):
        return rotmat_to_quat_wxyz(torch.as_tensor(R)).numpy()
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack([
        torch.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
    ], -2)  # [..., 4, 4]: row i is 4 q q_i (unnormalised)
    diag = torch.stack([1 + tr, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    idx = diag.argmax(-1)
    q = torch.gather(cands, -2, idx[..., None, None].expand(idx.shape + (1, 4)))[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(q[..., :1] < 0, -q, q)


def make_pose(R, t) -> np.ndarray:
    """[4, 4] from R [3, 3] and t [3] (numpy)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R)
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def rotation_between(targets, sources) -> np.ndarray:
    """The rotation R [3, 3] nearest to ``targets[i] ~ R @ sources[i]`` over [N, 3, 3] pairs
    (chordal mean of ``targets[i] sources[i]^T``, projected onto SO(3) by SVD)."""
    M = (np.asarray(targets, np.float64) @ np.swapaxes(np.asarray(sources, np.float64), -1, -2)).sum(0)
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def rotation_angle_deg(R) -> float | np.ndarray:
    """Rotation angle(s) of [..., 3, 3] matrices in degrees."""
    R = np.asarray(R)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
