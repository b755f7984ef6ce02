"""Differentiable Gaussian splatting through the OPENCV camera model.

Entry point: :func:`render`. It projects Gaussians with our own projection (the
OPENCV model with analytic calibration Jacobians: gsplat 1.5 gives no gradients for
intrinsics or distortion) and rasterizes them with gsplat on CUDA tensors or with a CPU
tile rasterizer elsewhere. Every backend follows gsplat's compositing rules.

Rasterizer backends (``backend=``):

* ``"gsplat"`` — gsplat's CUDA rasterizer (:mod:`.rasterize_gsplat`);
* ``"torch"`` — the CPU rasterizer: the fused C++ extension :func:`.rasterize_cpp.rasterize_cpp`
  for CPU tensors when it builds (``COLMAP_VGGTGS_CPU_EXT=0`` disables it), else its
  pure-PyTorch twin :func:`.rasterize_torch.rasterize_torch`;
* ``"torch-ops"`` — always the pure-PyTorch twin (any device);
* ``"auto"`` — ``"gsplat"`` on CUDA tensors, else ``"torch"``.

Projection implementations (``projection=``):

* ``"reference"`` — :func:`.projection.project_reference`, plain autograd;
* ``"analytic"`` — :func:`.analytic.project_analytic`, hand-derived backward (torch);
* ``"triton"`` — :func:`.triton_projection.project_triton`, the fused kernel (CUDA, or
  the CPU under ``TRITON_INTERPRET=1``); falls back to ``"analytic"`` when it cannot run;
* ``"auto"`` — ``"triton"`` on CUDA when available (``COLMAP_VGGTGS_TRITON=0`` disables it),
  else ``"analytic"``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from ..types import Gaussians
from .projection import Projection, broadcast_calib, max_radius2_tensor, quat_scale_to_covar6

log = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814
DEPTH_EPS = 1e-6  # alpha floor when normalising the expected depth


@dataclass
class RenderOutput:
    """Rendered views (C views of N Gaussians, H x W pixels)."""

    rgb: torch.Tensor  # [C, H, W, 3]
    depth: torch.Tensor  # [C, H, W] expected z-depth sum(w z) / max(alpha, eps)
    alpha: torch.Tensor  # [C, H, W] accumulated opacity
    means2d: torch.Tensor  # [C, N, 2] OpenCV pixels (retain_grad() when it requires grad)
    radii: torch.Tensor  # [C, N, 2] int32, 0 = culled
    visible: torch.Tensor  # [C, N] bool


def _sh_bases(degree: int, dirs: torch.Tensor) -> torch.Tensor:
    """Real SH bases [..., (degree+1)^2] at unit directions [..., 3] (gsplat's ordering/signs)."""
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        a = 0.48860251190292
        out += [-a * y, a * z, -a * x]
    if degree >= 2:
        z2 = z * z
        fB = -1.092548430592079 * z
        fA = 0.5462742152960395
        c1 = x * x - y * y
        s1 = 2 * x * y
        out += [fA * s1, fB * y, 0.9461746957575601 * z2 - 0.3153915652525201, fB * x, fA * c1]
    if degree >= 3:
        fC = -2.285228997322329 * z2 + 0.4570457994644658
        fB = 1.445305721320277 * z
        fA = -0.5900435899266435
        c2 = x * c1 - y * s1
        s2 = x * s1 + y * c1
        out += [fA * s2, fB * s1, fC * y, z * (1.865881662950577 * z2 - 1.119528997770346),
                fC * x, fB * c1, fA * c2]
    if degree > 3:
        raise ValueError(f"sh_degree must be 0..3, got {degree}")
    return torch.stack(out, -1)


def sh_colors(gaussians: Gaussians, cam_from_world: torch.Tensor, sh_degree: int) -> torch.Tensor:
    """Per-view colours [C, N, 3] = max(SH(dir) + 0.5, 0), as gsplat.

    Directions run from each camera centre to the Gaussian means (world frame).
    """
    C = cam_from_world.shape[0]
    N = len(gaussians)
    if sh_degree == 0 or gaussians.sh_rest.numel() == 0:
        col = SH_C0 * gaussians.sh_dc + 0.5
        return torch.clamp_min(col, 0.0)[None].expand(C, N, 3)
    K = (sh_degree + 1) ** 2 - 1
    if gaussians.sh_rest.shape[1] < K:
        raise ValueError(f"sh_degree {sh_degree} needs {K} sh_rest coefficients, "
                         f"got {gaussians.sh_rest.shape[1]}")
    R = cam_from_world[:, :3, :3]
    t = cam_from_world[:, :3, 3]
    centres = -(R.transpose(-1, -2) @ t[..., None])[..., 0]  # [C, 3] world
    dirs = gaussians.means[None] - centres[:, None]
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    bases = _sh_bases(sh_degree, dirs)  # [C, N, K+1]
    coeffs = torch.cat([gaussians.sh_dc[:, None], gaussians.sh_rest[:, :K]], 1)  # [N, K+1, 3]
    col = torch.einsum("cnk,nkd->cnd", bases, coeffs) + 0.5
    return torch.clamp_min(col, 0.0)


def project(means: torch.Tensor, covars6: torch.Tensor, cam_from_world: torch.Tensor,
            calib: torch.Tensor, width: int, height: int, near: float = 0.01, far: float = 1e4,
            r2_max: torch.Tensor | None = None, projection: str = "auto",
            opacities: torch.Tensor | None = None) -> Projection:
    """Project Gaussians with the chosen implementation (see the module docstring).

    means [N, 3] world; covars6 [N, 6] world upper triangles; cam_from_world [C, 4, 4];
    calib [9] or [C, 9]; r2_max [C] (computed from calib when None); opacities [N] optional
    (opacity-aware radii, see :func:`.projection.cull_mask`).
    """
    C = cam_from_world.shape[0]
    calib = broadcast_calib(calib, C)
    if r2_max is None:
        r2_max = max_radius2_tensor(calib)
    impl = projection
    if impl == "auto":
        from .triton_projection import triton_enabled

        impl = "triton" if (means.is_cuda and triton_enabled()) else "analytic"
    if impl == "reference":
        from .projection import project_reference

        return project_reference(means, covars6, cam_from_world, calib, width, height, near, far,
                                 r2_max=r2_max, opacities=opacities)
    if impl == "triton":
        from .triton_projection import project_triton

        return project_triton(means, covars6, cam_from_world, calib, width, height, near, far,
                              r2_max=r2_max, opacities=opacities)
    if impl == "analytic":
        from .analytic import project_analytic

        return project_analytic(means, covars6, cam_from_world, calib, width, height, near, far,
                                r2_max=r2_max, opacities=opacities)
    raise ValueError(f"unknown projection {projection!r} (auto, reference, analytic, triton)")


def render(gaussians: Gaussians, cam_from_world: torch.Tensor, calib: torch.Tensor, width: int,
           height: int, *, sh_degree: int = 0, background: torch.Tensor | None = None,
           near: float = 0.01, far: float = 1e4, backend: str = "auto",
           projection: str = "auto", tile_size: int | None = None) -> RenderOutput:
    """Render C views of a set of Gaussians.

    Args:
        gaussians: N Gaussians in the world frame of ``cam_from_world``.
        cam_from_world: [C, 4, 4] world -> camera (OpenCV axes).
        calib: [9] shared or [C, 9] per-view physical (fx, fy, cx, cy, k1, k2, k3, p1, p2),
            OpenCV pixel convention.
        width, height: image size in pixels.
        sh_degree: SH degree used for colours (0..3).
        background: [3] colour behind the Gaussians (None: black).
        near, far: depth range kept (metres).
        backend: "auto" (gsplat on CUDA tensors, torch otherwise), "gsplat", "torch" (the C++
            CPU rasterizer when available, else torch ops) or "torch-ops" (always torch ops);
            see the module docstring.
        projection: see the module docstring.
        tile_size: rasterizer tile edge in pixels (None: 16 for gsplat, 32 for the C++ CPU
            rasterizer, 4 for torch ops: the fastest for each). Radii are opacity-aware, so the
            image does not depend on it.

    Returns:
        :class:`RenderOutput`, differentiable w.r.t. every Gaussian tensor, cam_from_world
        and calib.
    """
    means = gaussians.means
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"gaussians.means must be [N, 3], got {tuple(means.shape)}")
    if cam_from_world.ndim != 3 or cam_from_world.shape[1:] != (4, 4):
        raise ValueError(f"cam_from_world must be [C, 4, 4], got {tuple(cam_from_world.shape)}")
    C = cam_from_world.shape[0]
    dtype = means.dtype
    viewmats = cam_from_world.to(dtype)
    calib = broadcast_calib(calib.to(dtype), C)
    covars6 = quat_scale_to_covar6(gaussians.quats, gaussians.log_scales)
    opacities = torch.sigmoid(gaussians.opacity_logits)
    proj = project(means, covars6, viewmats, calib, width, height, near, far, projection=projection,
                   opacities=opacities)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    colors = sh_colors(gaussians, viewmats, sh_degree)  # [C, N, 3]
    feats = torch.cat([colors, proj.depths[..., None]], -1)  # depth rides as a 4th channel
    opac = opacities[None].expand(C, -1)
    bg = torch.zeros(C, 4, dtype=dtype, device=means.device)
    if background is not None:
        bg = torch.cat([background.to(dtype).reshape(1, 3).expand(C, 3), bg[:, 3:]], -1)
    use = backend
    if use == "auto":
        use = "gsplat" if means.is_cuda else "torch"
    if use == "gsplat":
        from .rasterize_gsplat import rasterize_gsplat

        img, alpha = rasterize_gsplat(means2d, proj.conics, feats, opac, proj.radii, proj.depths,
                                      width, height, bg, tile_size=tile_size or 16)
    elif use in ("torch", "torch-ops"):
        from .rasterize_cpp import cpu_extension_available

        if use == "torch" and means.device.type == "cpu" and cpu_extension_available():
            from .rasterize_cpp import rasterize_cpp

            img, alpha = rasterize_cpp(means2d, proj.conics, feats, opac, proj.radii, proj.depths,
                                       width, height, bg, tile_size=tile_size or 32)
        else:
            from .rasterize_torch import rasterize_torch

            img, alpha = rasterize_torch(means2d, proj.conics, feats, opac, proj.radii,
                                         proj.depths, width, height, bg, tile_size=tile_size or 4)
    else:
        raise ValueError(f"unknown backend {backend!r} (auto, gsplat, torch, torch-ops)")
    depth = img[..., 3] / alpha.clamp_min(DEPTH_EPS)
    return RenderOutput(rgb=img[..., :3], depth=depth, alpha=alpha, means2d=means2d,
                        radii=proj.radii, visible=proj.visible)


__all__ = ["render", "RenderOutput", "project", "sh_colors", "Projection"]
