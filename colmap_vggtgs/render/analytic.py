"""Projection with a hand-derived backward pass (paper: "Analytic Calibration Jacobians").

:class:`ProjectGaussians` is a ``torch.autograd.Function`` whose backward evaluates
the paper's formulas instead of autograd. With ``m_d = (u_d, v_d)``, ``D = diag(fx, fy)``,
``A = d m_d / d(u, v)``, ``B = d(u, v) / d(x, y, z)`` and ``J = D A B``:

* ``dm2d/dq = dD/dq m_d + D dm_d/dq + dc/dq`` for q in (fx, fy, cx, cy, k1, k2, k3, p1, p2);
* ``dJ/dq = dD/dq A B + D dA/dq B``, ``dSigma2d/dq = dJ/dq Sigma_c J^T + J Sigma_c dJ/dq^T``;
* conic = Sigma2d^-1, so ``dL/dSigma2d = -Sigma2d^-1 G Sigma2d^-1``;
* the chain continues to the camera-frame mean (through u, v, B), to ``Sigma_c = R Sigma R^T``
  and to ``p = R m + t`` (gradients for means, covariances and cam_from_world).

The functions here are plain torch (any device, float32 or float64), so the same formulas
run on the CPU for the 1e-9 test against autograd and serve as the fallback for the fused
Triton kernel, which implements them line by line. Gradients are w.r.t. the physical
calibration; autograd applies the bounded-parameter chain rule above them
(:class:`.parameterization.CalibrationParameters`).
"""

from __future__ import annotations

import torch

from .projection import EPS2D, Projection, broadcast_calib, covar_from_6, cull_mask, max_radius2_tensor


def _forward_terms(means, covars6, viewmats, calib, r2_max, width, height, near, far, eps2d,
                   opacities=None):
    """All forward intermediates, [C, N] tensors (culled entries kept finite)."""
    R = viewmats[:, :3, :3]
    t = viewmats[:, :3, 3]
    p = torch.einsum("cij,nj->cni", R, means) + t[:, None, :]
    x, y, z = p.unbind(-1)
    zvalid = (z > near) & (z < far)
    zs = torch.where(zvalid, z, torch.ones_like(z))
    iz = 1 / zs
    u, v = x * iz, y * iz
    inside = zvalid & (u * u + v * v < r2_max[:, None])
    u = torch.where(inside, u, torch.zeros_like(u))
    v = torch.where(inside, v, torch.zeros_like(v))
    fx, fy, cx, cy, k1, k2, k3, p1, p2 = [calib[:, i:i + 1] for i in range(9)]
    r2 = u * u + v * v
    d = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    d1 = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    ud = d * u + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
    vd = d * v + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v
    U = fx * ud + cx
    V = fy * vd + cy
    a00 = d + 2 * u * u * d1 + 2 * p1 * v + 6 * p2 * u
    a01 = 2 * u * v * d1 + 2 * p1 * u + 2 * p2 * v
    a11 = d + 2 * v * v * d1 + 6 * p1 * v + 2 * p2 * u
    # M = A B (2 x 3); J = D M
    m00, m01, m02 = a00 * iz, a01 * iz, -(a00 * u + a01 * v) * iz
    m10, m11, m12 = a01 * iz, a11 * iz, -(a01 * u + a11 * v) * iz
    J = torch.stack([torch.stack([fx * m00, fx * m01, fx * m02], -1),
                     torch.stack([fy * m10, fy * m11, fy * m12], -1)], -2)  # [C, N, 2, 3]
    S = covar_from_6(covars6)  # [N, 3, 3]
    Sc = torch.einsum("cij,njk,clk->cnil", R, S, R)  # [C, N, 3, 3]
    JS = J @ Sc  # [C, N, 2, 3]
    S2 = JS @ J.transpose(-1, -2)
    c00 = S2[..., 0, 0] + eps2d
    c01 = S2[..., 0, 1]
    c11 = S2[..., 1, 1] + eps2d
    det = c00 * c11 - c01 * c01
    valid, radii = cull_mask(inside, det, c00, c11, U, V, width, height, opacities)
    dets = torch.where(valid, det, torch.ones_like(det))
    return dict(R=R, p=p, z=z, iz=iz, u=u, v=v, r2=r2, d1=d1, ud=ud, vd=vd, U=U, V=V,
                a00=a00, a01=a01, a11=a11, m=(m00, m01, m02, m10, m11, m12), J=J, S=S, Sc=Sc,
                JS=JS, c00=c00, c01=c01, c11=c11, det=dets, valid=valid, radii=radii,
                calib=(fx, fy, cx, cy, k1, k2, k3, p1, p2))


def projection_forward(means, covars6, viewmats, calib, r2_max, width, height, near=0.01,
                       far=1e4, eps2d=EPS2D, opacities=None):
    """Forward values (no autograd): means2d [C,N,2], conics [C,N,3], depths [C,N], radii."""
    f = _forward_terms(means, covars6, viewmats, calib, r2_max, width, height, near, far, eps2d,
                       opacities)
    valid = f["valid"]
    vm = valid[..., None]
    det = f["det"]
    m2d = torch.stack([f["U"], f["V"]], -1)
    conics = torch.stack([f["c11"] / det, -f["c01"] / det, f["c00"] / det], -1)
    zero = torch.zeros((), dtype=means.dtype, device=means.device)
    return (torch.where(vm, m2d, zero), torch.where(vm, conics, zero),
            torch.where(valid, f["z"], zero), f["radii"])


def projection_backward(means, covars6, viewmats, calib, r2_max, width, height, near, far, eps2d,
                        g_m2d, g_conic, g_depth, opacities=None):
    """Vector-Jacobian product of :func:`projection_forward` by the analytic formulas.

    Args:
        g_m2d [C, N, 2], g_conic [C, N, 3], g_depth [C, N]: output gradients.

    Returns:
        ``(g_means [N, 3], g_covars6 [N, 6], g_viewmats [C, 4, 4], g_calib [C, 9])``.
    """
    f = _forward_terms(means, covars6, viewmats, calib, r2_max, width, height, near, far, eps2d,
                       opacities)
    valid = f["valid"]
    zero = torch.zeros((), dtype=means.dtype, device=means.device)
    g_m2d = torch.where(valid[..., None], g_m2d, zero)
    g_conic = torch.where(valid[..., None], g_conic, zero)
    g_depth = torch.where(valid, g_depth, zero)
    fx, fy, cx, cy, k1, k2, k3, p1, p2 = f["calib"]
    u, v, r2, d1, iz = f["u"], f["v"], f["r2"], f["d1"], f["iz"]
    a00, a01, a11 = f["a00"], f["a01"], f["a11"]
    m00, m01, m02, m10, m11, m12 = f["m"]
    x, y, _ = f["p"].unbind(-1)

    # conic = Sigma2d^-1 -> dL/dSigma2d = -Inv G Inv (G symmetric, off-diagonal halved).
    det = f["det"]
    i00, i01, i11 = f["c11"] / det, -f["c01"] / det, f["c00"] / det
    ga, gb, gc = g_conic.unbind(-1)
    gb = 0.5 * gb
    # T = G Inv, then GS = -Inv T
    t00 = ga * i00 + gb * i01
    t01 = ga * i01 + gb * i11
    t10 = gb * i00 + gc * i01
    t11 = gb * i01 + gc * i11
    gs00 = -(i00 * t00 + i01 * t10)
    gs01 = -(i00 * t01 + i01 * t11)
    gs11 = -(i01 * t01 + i11 * t11)
    GS = torch.stack([torch.stack([gs00, gs01], -1), torch.stack([gs01, gs11], -1)], -2)

    # Sigma2d = J Sc J^T: dL/dJ = 2 GS J Sc, dL/dSc = J^T GS J
    J, Sc, JS = f["J"], f["Sc"], f["JS"]
    GJ = 2 * GS @ JS  # [C, N, 2, 3]
    GSc = J.transpose(-1, -2) @ GS @ J  # [C, N, 3, 3]
    # Sc = R S R^T
    R = f["R"]
    GSw = torch.einsum("cji,cnjk,ckl->nil", R, GSc, R)  # sum over views: R^T GSc R
    g_cov6 = torch.stack([GSw[:, 0, 0], 2 * GSw[:, 0, 1], 2 * GSw[:, 0, 2], GSw[:, 1, 1],
                          2 * GSw[:, 1, 2], GSw[:, 2, 2]], -1)
    g_R = 2 * torch.einsum("cnij,cjk,nkl->cil", GSc, R, f["S"])

    # J = D M
    gJ0, gJ1 = GJ[..., 0, :], GJ[..., 1, :]
    g_fx = gJ0[..., 0] * m00 + gJ0[..., 1] * m01 + gJ0[..., 2] * m02
    g_fy = gJ1[..., 0] * m10 + gJ1[..., 1] * m11 + gJ1[..., 2] * m12
    gm0 = fx[..., None] * gJ0
    gm1 = fy[..., None] * gJ1
    # M = A B: GA = GM B^T, GB = A^T GM
    gA00 = (gm0[..., 0] - gm0[..., 2] * u) * iz
    gA01 = (gm0[..., 1] - gm0[..., 2] * v) * iz
    gA10 = (gm1[..., 0] - gm1[..., 2] * u) * iz
    gA11 = (gm1[..., 1] - gm1[..., 2] * v) * iz
    gA01 = gA01 + gA10  # A is symmetric: a01 = a10
    gB00 = a00 * gm0[..., 0] + a01 * gm1[..., 0]
    gB02 = a00 * gm0[..., 2] + a01 * gm1[..., 2]
    gB11 = a01 * gm0[..., 1] + a11 * gm1[..., 1]
    gB12 = a01 * gm0[..., 2] + a11 * gm1[..., 2]
    iz2 = iz * iz
    g_x = -gB02 * iz2
    g_y = -gB12 * iz2
    g_z = -(gB00 + gB11) * iz2 + 2 * (gB02 * x + gB12 * y) * iz2 * iz

    # A(u, v; k, p)
    d2 = 2 * k2 + 6 * k3 * r2
    uu, vv, uv = u * u, v * v, u * v
    da00_du = 6 * u * d1 + 4 * uu * u * d2 + 6 * p2
    da00_dv = 2 * v * d1 + 4 * uu * v * d2 + 2 * p1
    da01_du = da00_dv
    da01_dv = 2 * u * d1 + 4 * u * vv * d2 + 2 * p2
    da11_du = da01_dv
    da11_dv = 6 * v * d1 + 4 * vv * v * d2 + 6 * p1
    g_u = gA00 * da00_du + gA01 * da01_du + gA11 * da11_du
    g_v = gA00 * da00_dv + gA01 * da01_dv + gA11 * da11_dv
    r4 = r2 * r2
    # d a / d k_j: radial factor derivative r2^j, its r2-derivative j r2^(j-1)
    g_k1 = gA00 * (r2 + 2 * uu) + gA01 * (2 * uv) + gA11 * (r2 + 2 * vv)
    g_k2 = gA00 * (r4 + 4 * uu * r2) + gA01 * (4 * uv * r2) + gA11 * (r4 + 4 * vv * r2)
    g_k3 = gA00 * (r4 * r2 + 6 * uu * r4) + gA01 * (6 * uv * r4) + gA11 * (r4 * r2 + 6 * vv * r4)
    g_p1 = gA00 * (2 * v) + gA01 * (2 * u) + gA11 * (6 * v)
    g_p2 = gA00 * (6 * u) + gA01 * (2 * v) + gA11 * (2 * u)

    # centre: m2d = D m_d + c
    gU, gV = g_m2d.unbind(-1)
    g_fx = g_fx + gU * f["ud"]
    g_fy = g_fy + gV * f["vd"]
    g_ud = fx * gU
    g_vd = fy * gV
    g_u = g_u + a00 * g_ud + a01 * g_vd
    g_v = g_v + a01 * g_ud + a11 * g_vd
    gr = g_ud * u + g_vd * v
    g_k1 = g_k1 + gr * r2
    g_k2 = g_k2 + gr * r4
    g_k3 = g_k3 + gr * r4 * r2
    g_p1 = g_p1 + g_ud * (2 * uv) + g_vd * (r2 + 2 * vv)
    g_p2 = g_p2 + g_ud * (r2 + 2 * uu) + g_vd * (2 * uv)

    # (u, v) = (x, y) / z and the depth output
    g_x = g_x + g_u * iz
    g_y = g_y + g_v * iz
    g_z = g_z - (g_u * u + g_v * v) * iz + g_depth
    g_p = torch.stack([g_x, g_y, g_z], -1)
    g_p = torch.where(valid[..., None], g_p, zero)

    # p = R m + t
    g_means = torch.einsum("cji,cnj->ni", R, g_p)
    g_t = g_p.sum(1)
    g_R = g_R + torch.einsum("cni,nj->cij", g_p, means)
    C = viewmats.shape[0]
    g_view = torch.zeros(C, 4, 4, dtype=means.dtype, device=means.device)
    g_view[:, :3, :3] = g_R
    g_view[:, :3, 3] = g_t
    g_calib = torch.stack([g_fx, g_fy, gU, gV, g_k1, g_k2, g_k3, g_p1, g_p2], -1)
    g_calib = torch.where(valid[..., None], g_calib, zero).sum(1)
    return g_means, g_cov6, g_view, g_calib


class ProjectGaussians(torch.autograd.Function):
    """Projection whose backward is :func:`projection_backward` (not autograd)."""

    @staticmethod
    def forward(ctx, means, covars6, viewmats, calib, r2_max, width, height, near, far, eps2d,
                opacities=None):
        opacities = None if opacities is None else opacities.detach()
        m2d, conics, depths, radii = projection_forward(means, covars6, viewmats, calib, r2_max,
                                                        width, height, near, far, eps2d, opacities)
        ctx.opacities = opacities
        ctx.save_for_backward(means, covars6, viewmats, calib, r2_max)
        ctx.cfg = (width, height, near, far, eps2d)
        ctx.mark_non_differentiable(radii)
        return m2d, conics, depths, radii

    @staticmethod
    def backward(ctx, g_m2d, g_conics, g_depths, _g_radii):
        means, covars6, viewmats, calib, r2_max = ctx.saved_tensors
        zeros = lambda g, ref: torch.zeros_like(ref) if g is None else g  # noqa: E731
        C, N = viewmats.shape[0], means.shape[0]
        ref2 = torch.zeros(C, N, 2, dtype=means.dtype, device=means.device)
        g_m2d = zeros(g_m2d, ref2)
        g_conics = zeros(g_conics, torch.zeros(C, N, 3, dtype=means.dtype, device=means.device))
        g_depths = zeros(g_depths, ref2[..., 0])
        gm, gc, gv, gk = projection_backward(means, covars6, viewmats, calib, r2_max, *ctx.cfg,
                                             g_m2d, g_conics, g_depths, ctx.opacities)
        return gm, gc, gv, gk, None, None, None, None, None, None, None


def project_analytic(means: torch.Tensor, covars6: torch.Tensor, viewmats: torch.Tensor,
                     calib: torch.Tensor, width: int, height: int, near: float = 0.01,
                     far: float = 1e4, eps2d: float = EPS2D,
                     r2_max: torch.Tensor | None = None,
                     opacities: torch.Tensor | None = None) -> Projection:
    """Same contract as :func:`.projection.project_reference`, analytic backward."""
    C = viewmats.shape[0]
    calib = broadcast_calib(calib, C).contiguous()
    if r2_max is None:
        r2_max = max_radius2_tensor(calib)
    m2d, conics, depths, radii = ProjectGaussians.apply(
        means, covars6, viewmats, calib, r2_max.to(means.dtype), int(width), int(height),
        float(near), float(far), float(eps2d), opacities)
    return Projection(means2d=m2d, conics=conics, depths=depths, radii=radii)
