"""Optimisation parameterisations of the camera model and of camera poses.

Paper, "Joint Bundle Adjustment": log-space focal lengths, additive principal
point, bounded distortion ``k_j = s_k tanh(rho_kj)`` (j = 1..3) and
``p_j = s_p tanh(rho_pj)`` (j = 1, 2), and left-multiplicative SE(3) increments
``T_i <- exp(xi_i) T_i`` on ``cam_from_world`` with the first pose fixed.

The renderer consumes physical values (``CalibrationParameters.forward()``);
autograd applies the bounded-parameter chain rule
``dL/drho = dL/dk * s (1 - tanh(rho)^2)`` on top of the analytic Jacobians.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from ..camera import Camera
from ..geometry import se3_exp

# Largest |tanh| used when inverting the bound for an initial value outside it.
_TANH_LIMIT = 1.0 - 1e-6


def _atanh_bounded(value: float, scale: float) -> float:
    x = max(-_TANH_LIMIT, min(_TANH_LIMIT, value / scale))
    return math.atanh(x)


class CalibrationParameters(nn.Module):
    """Shared OPENCV calibration as optimisable parameters.

    Parameters (all ``nn.Parameter``): ``log_f`` [2] log (fx, fy) in pixels, ``pp`` [2]
    (cx, cy) in pixels (OpenCV convention), ``rho_k`` [3], ``rho_p`` [2] unbounded
    distortion parameters. Frozen groups keep ``requires_grad=False``.

    Args:
        camera: initial calibration (its distortion is clamped into the bounds).
        s_k, s_p: ranges of the radial and tangential coefficients.
        optimize_intrinsics: optimise fx, fy, cx, cy.
        optimize_distortion: optimise k1, k2, (k3), p1, p2.
        optimize_k3: optimise k3 (only with ``optimize_distortion``); otherwise k3 stays
            at its initial value.
    """

    def __init__(self, camera: Camera, s_k: float = 2.0, s_p: float = 0.05,
                 optimize_intrinsics: bool = True, optimize_distortion: bool = True,
                 optimize_k3: bool = True, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        if s_k <= 0 or s_p <= 0:
            raise ValueError(f"distortion ranges must be positive, got s_k={s_k}, s_p={s_p}")
        self.s_k = float(s_k)
        self.s_p = float(s_p)
        self.optimize_k3 = bool(optimize_k3)
        kw = dict(dtype=dtype, device=device)
        self.log_f = nn.Parameter(torch.tensor([math.log(camera.fx), math.log(camera.fy)], **kw),
                                  requires_grad=optimize_intrinsics)
        self.pp = nn.Parameter(torch.tensor([camera.cx, camera.cy], **kw), requires_grad=optimize_intrinsics)
        rk = [_atanh_bounded(v, self.s_k) for v in (camera.k1, camera.k2, camera.k3)]
        rp = [_atanh_bounded(v, self.s_p) for v in (camera.p1, camera.p2)]
        self.rho_k = nn.Parameter(torch.tensor(rk, **kw), requires_grad=optimize_distortion)
        self.rho_p = nn.Parameter(torch.tensor(rp, **kw), requires_grad=optimize_distortion)
        # k3 when it is not optimised: a buffer, so weight decay on rho_k cannot move it.
        self.register_buffer("rho_k3_fixed", torch.tensor(rk[2], **kw))

    def forward(self) -> torch.Tensor:
        """[9] physical ``(fx, fy, cx, cy, k1, k2, k3, p1, p2)``, OpenCV pixel convention."""
        f = torch.exp(self.log_f)
        rk3 = self.rho_k[2:3] if self.optimize_k3 else self.rho_k3_fixed.reshape(1)
        rk = torch.cat([self.rho_k[:2], rk3])
        k = self.s_k * torch.tanh(rk)
        p = self.s_p * torch.tanh(self.rho_p)
        return torch.cat([f, self.pp, k, p])

    def to_camera(self, width: int, height: int) -> Camera:
        """The current calibration as a :class:`Camera` of the given size."""
        vals = self.forward().detach().to("cpu", torch.float64).tolist()
        return Camera.from_params(width, height, vals)

    def param_groups(self, lr_focal: float, lr_pp: float, lr_dist: float) -> list[dict]:
        """Optimizer parameter groups (only those with ``requires_grad``), each with a ``name``."""
        groups = [("log_f", self.log_f, lr_focal), ("pp", self.pp, lr_pp),
                  ("rho_k", self.rho_k, lr_dist), ("rho_p", self.rho_p, lr_dist)]
        return [{"params": [p], "lr": lr, "name": name} for name, p, lr in groups if p.requires_grad]


class PoseParameters(nn.Module):
    """Left-multiplicative SE(3) increments on ``cam_from_world`` poses.

    ``forward()`` returns ``se3_exp(xi_i) @ T0_i`` [C, 4, 4]; rows listed in ``fixed``
    return ``T0_i`` exactly and receive no gradient.

    Args:
        cam_from_world: [C, 4, 4] initial poses (world -> camera, OpenCV axes).
        fixed: indices of poses kept fixed (default: the first, which defines the frame).
    """

    def __init__(self, cam_from_world: torch.Tensor, fixed: Sequence[int] = (0,)) -> None:
        super().__init__()
        T0 = torch.as_tensor(cam_from_world)
        if T0.ndim != 3 or T0.shape[-2:] != (4, 4):
            raise ValueError(f"cam_from_world must be [C, 4, 4], got {tuple(T0.shape)}")
        C = T0.shape[0]
        if not T0.is_floating_point():
            T0 = T0.double()
        self.register_buffer("T0", T0.detach().clone())
        mask = torch.zeros(C, dtype=torch.bool, device=T0.device)
        for i in fixed:
            if not -C <= int(i) < C:
                raise ValueError(f"fixed pose index {i} out of range for {C} poses")
            mask[int(i)] = True
        self.register_buffer("fixed_mask", mask)
        self.xi = nn.Parameter(torch.zeros(C, 6, dtype=T0.dtype, device=T0.device))

    def forward(self) -> torch.Tensor:
        """[C, 4, 4] current ``cam_from_world``."""
        xi = torch.where(self.fixed_mask[:, None], torch.zeros_like(self.xi), self.xi)
        T = se3_exp(xi) @ self.T0
        return torch.where(self.fixed_mask[:, None, None], self.T0, T)

    @torch.no_grad()
    def bake(self) -> None:
        """Fold the increments into ``T0`` and zero ``xi`` (re-orthonormalising rotations)."""
        T = self.forward()
        U, _, Vh = torch.linalg.svd(T[:, :3, :3])
        R = U @ Vh
        T = T.clone()
        T[:, :3, :3] = torch.where(self.fixed_mask[:, None, None], self.T0[:, :3, :3], R)
        self.T0.copy_(T)
        self.xi.zero_()
