"""Projection of 3D Gaussians through the OPENCV camera model (PyTorch reference).

For a world-frame Gaussian (mean ``m``, covariance ``Sigma``) and a view
``cam_from_world = [R | t]``:

* ``p = R m + t = (x, y, z)``, ``Sigma_cam = R Sigma R^T``;
* ``u = x / z, v = y / z``; distortion gives ``m_d = (u_d, v_d)``;
  ``m2d = D m_d + c`` with ``D = diag(fx, fy)``, ``c = (cx, cy)`` (OpenCV pixels);
* ``J = D A B`` with ``A = d(u_d, v_d)/d(u, v)`` and ``B = d(u, v)/d(x, y, z)``;
  ``Sigma2d = J Sigma_cam J^T + eps2d I`` (a 0.3 px^2 low-pass blur, as in gsplat);
* ``conic = Sigma2d^-1`` as ``(a, b, c)`` upper triangle, ``radii = ceil(3 sqrt(diag Sigma2d))``.

Culling (radii 0, every other output 0, no gradient): depth outside ``(near, far)``;
normalised radius^2 ``u^2 + v^2 >= r2_max`` (beyond it the distortion polynomial is no
longer monotonic and a Gaussian would fold back into the image: see
:func:`colmap_vggtgs.camera.max_radius2`); non-positive ``det Sigma2d``; the 3-sigma box
entirely outside the image. Those decisions are not differentiable.

This module is differentiated by autograd and is the reference that the analytic
backward (:mod:`.analytic`) and the fused kernel (:mod:`.triton_projection`) are tested
against.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..camera import max_radius2
from ..geometry import quat_wxyz_to_rotmat

EPS2D = 0.3  # px^2 low-pass blur added to every projected covariance (gsplat's eps2d)
# Screen-space extent in standard deviations, gsplat's 3.33 > sqrt(2 ln 255) = 3.329: with the
# opacity-aware extent min(3.33, sqrt(2 ln(255 o))) every pixel outside the box has
# alpha < 1/255, so a rasterizer may evaluate boxes or any tile size and get gsplat's image.
RADIUS_SIGMAS = 3.33
ALPHA_THRESHOLD = 1.0 / 255.0
# gsplat evaluates pixel centres at (j + 0.5, i + 0.5); our means2d use OpenCV centres (j, i).
GSPLAT_PIXEL_OFFSET = 0.5


@dataclass
class Projection:
    """Projected Gaussians for C views of N Gaussians (OpenCV pixel convention)."""

    means2d: torch.Tensor  # [C, N, 2] pixels
    conics: torch.Tensor  # [C, N, 3] inverse 2D covariance (a, b, c): [[a, b], [b, c]]
    depths: torch.Tensor  # [C, N] camera z (metres)
    radii: torch.Tensor  # [C, N, 2] int32 pixel half-extent (0 = culled)

    @property
    def visible(self) -> torch.Tensor:
        """[C, N] bool."""
        return (self.radii > 0).all(-1)


def quat_scale_to_covar6(quats: torch.Tensor, log_scales: torch.Tensor) -> torch.Tensor:
    """World covariances ``R diag(s^2) R^T`` as upper triangles [N, 6] (xx, xy, xz, yy, yz, zz).

    quats: [N, 4] wxyz (any norm); log_scales: [N, 3] log standard deviations.
    """
    R = quat_wxyz_to_rotmat(quats)
    M = R * torch.exp(log_scales)[..., None, :]
    S = M @ M.transpose(-1, -2)
    return covar_to_6(S)


def covar_to_6(S: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] symmetric -> [..., 6] upper triangle (xx, xy, xz, yy, yz, zz)."""
    return torch.stack([S[..., 0, 0], S[..., 0, 1], S[..., 0, 2], S[..., 1, 1], S[..., 1, 2], S[..., 2, 2]], -1)


def covar_from_6(c: torch.Tensor) -> torch.Tensor:
    """[..., 6] upper triangle -> [..., 3, 3] symmetric."""
    a, b, cc, d, e, f = c.unbind(-1)
    return torch.stack([torch.stack([a, b, cc], -1), torch.stack([b, d, e], -1),
                        torch.stack([cc, e, f], -1)], -2)


def max_radius2_tensor(calib: torch.Tensor) -> torch.Tensor:
    """[C] monotonic-FoV limit r^2 for each view's calibration [C, 9] (non-differentiable)."""
    vals = calib.detach().to("cpu", torch.float64).reshape(-1, 9).tolist()
    cache: dict[tuple, float] = {}
    out = []
    for v in vals:
        key = (v[4], v[5], v[6])
        if key not in cache:
            cache[key] = max_radius2(*key)
        out.append(cache[key])
    return torch.tensor(out, dtype=calib.dtype, device=calib.device)


def broadcast_calib(calib: torch.Tensor, C: int) -> torch.Tensor:
    """[9] or [C, 9] -> [C, 9] (an expand, so a shared calibration receives summed gradients)."""
    if calib.ndim == 1:
        if calib.shape[0] != 9:
            raise ValueError(f"calib must be [9] or [C, 9], got {tuple(calib.shape)}")
        return calib[None].expand(C, 9)
    if calib.shape != (C, 9):
        raise ValueError(f"calib must be [9] or [{C}, 9], got {tuple(calib.shape)}")
    return calib


def radius_extent(opacities: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    """Extent in standard deviations: [N] opacity-aware (gsplat 1.5), or RADIUS_SIGMAS."""
    if opacities is None:
        return torch.full_like(like[:1, :1], RADIUS_SIGMAS)
    o = opacities.detach().to(like.dtype).reshape(1, -1)
    ext = torch.sqrt(2.0 * torch.log(o.clamp_min(ALPHA_THRESHOLD) / ALPHA_THRESHOLD))
    return torch.clamp_max(ext, RADIUS_SIGMAS)


def cull_mask(inside, det, cov00, cov11, U, V, width, height, opacities=None):
    """Visibility [C, N] and int radii [C, N, 2] from the forward quantities (no grad).

    ``inside``: [C, N] depth in range and centre inside the monotonic FoV.
    ``opacities``: optional [N]; Gaussians under 1/255 are culled and the extent shrinks
    to where alpha reaches 1/255 (as gsplat does when given opacities).
    """
    with torch.no_grad():
        valid = inside & (det > 0)
        ext = radius_extent(opacities, cov00)
        if opacities is not None:
            valid = valid & (opacities.detach().reshape(1, -1) >= ALPHA_THRESHOLD)
        rx = torch.ceil(ext * torch.sqrt(cov00.clamp_min(0)))
        ry = torch.ceil(ext * torch.sqrt(cov11.clamp_min(0)))
        gx = U + GSPLAT_PIXEL_OFFSET
        gy = V + GSPLAT_PIXEL_OFFSET
        onscreen = (gx + rx > 0) & (gx - rx < width) & (gy + ry > 0) & (gy - ry < height)
        valid = valid & onscreen & torch.isfinite(U) & torch.isfinite(V)
        radii = torch.stack([rx, ry], -1)
        radii = torch.where(valid[..., None], radii, torch.zeros_like(radii)).to(torch.int32)
    return valid, radii


def project_reference(means: torch.Tensor, covars6: torch.Tensor, viewmats: torch.Tensor,
                      calib: torch.Tensor, width: int, height: int, near: float = 0.01,
                      far: float = 1e4, eps2d: float = EPS2D,
                      r2_max: torch.Tensor | None = None,
                      opacities: torch.Tensor | None = None) -> Projection:
    """Project N world Gaussians into C views with autograd-differentiable torch ops.

    Args:
        means: [N, 3] world means.
        covars6: [N, 6] world covariances, upper triangle (see :func:`covar_to_6`).
        viewmats: [C, 4, 4] cam_from_world.
        calib: [9] or [C, 9] physical (fx, fy, cx, cy, k1, k2, k3, p1, p2), OpenCV pixels.
        width, height: image size in pixels.
        near, far: depth range kept.
        eps2d: blur added to the 2D covariance diagonal (px^2).
        r2_max: [C] FoV limit on u^2 + v^2; computed from calib when None.
        opacities: optional [N] in [0, 1] for opacity-aware radii (see :func:`cull_mask`).

    Returns:
        :class:`Projection`; culled entries are zero and carry no gradient.
    """
    C = viewmats.shape[0]
    calib = broadcast_calib(calib, C)
    if r2_max is None:
        r2_max = max_radius2_tensor(calib)
    R = viewmats[:, :3, :3]  # [C, 3, 3]
    t = viewmats[:, :3, 3]  # [C, 3]
    p = torch.einsum("cij,nj->cni", R, means) + t[:, None, :]  # [C, N, 3]
    S = covar_from_6(covars6)  # [N, 3, 3]
    Sc = torch.einsum("cij,njk,clk->cnil", R, S, R)  # [C, N, 3, 3]
    x, y, z = p.unbind(-1)
    zvalid = (z > near) & (z < far)
    zs = torch.where(zvalid, z, torch.ones_like(z))
    u, v = x / zs, y / zs
    cal = [calib[:, i:i + 1] for i in range(9)]
    fx, fy, cx, cy, k1, k2, k3, p1, p2 = cal
    r2 = u * u + v * v
    inside = zvalid & (r2 < r2_max[:, None])
    # Keep culled points' arithmetic finite (their outputs are masked below).
    u = torch.where(inside, u, torch.zeros_like(u))
    v = torch.where(inside, v, torch.zeros_like(v))
    r2 = u * u + v * v
    d = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dd = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    ud = d * u + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
    vd = d * v + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v
    U = fx * ud + cx
    V = fy * vd + cy
    a00 = d + 2 * u * u * dd + 2 * p1 * v + 6 * p2 * u
    a01 = 2 * u * v * dd + 2 * p1 * u + 2 * p2 * v
    a11 = d + 2 * v * v * dd + 6 * p1 * v + 2 * p2 * u
    iz = 1 / zs
    # J = D A B, B = [[1/z, 0, -u/z], [0, 1/z, -v/z]]
    j00 = fx * a00 * iz
    j01 = fx * a01 * iz
    j02 = -fx * (a00 * u + a01 * v) * iz
    j10 = fy * a01 * iz
    j11 = fy * a11 * iz
    j12 = -fy * (a01 * u + a11 * v) * iz
    J = torch.stack([torch.stack([j00, j01, j02], -1), torch.stack([j10, j11, j12], -1)], -2)
    S2 = J @ Sc @ J.transpose(-1, -2)
    c00 = S2[..., 0, 0] + eps2d
    c01 = S2[..., 0, 1]
    c11 = S2[..., 1, 1] + eps2d
    det = c00 * c11 - c01 * c01
    valid, radii = cull_mask(inside, det, c00, c11, U, V, width, height, opacities)
    dets = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c11 / dets, -c01 / dets, c00 / dets], -1)
    m2d = torch.stack([U, V], -1)
    vm = valid[..., None]
    return Projection(
        means2d=torch.where(vm, m2d, torch.zeros_like(m2d)),
        conics=torch.where(vm, conics, torch.zeros_like(conics)),
        depths=torch.where(valid, z, torch.zeros_like(z)),
        radii=radii,
    )
