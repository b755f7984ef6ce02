"""Fused Gaussian projection in Triton: forward and analytic backward in one kernel each.

The kernels implement, line by line, the formulas of :mod:`.analytic` (which is their
PyTorch twin and the CPU test reference): one program handles ``BLOCK`` Gaussians of one
view; the backward recomputes the forward terms in registers, writes the per-Gaussian
gradients (means, covariance upper triangles) with atomic adds over the views and reduces
the per-view gradients (rotation, translation and all nine calibration parameters) inside
the block, leaving one partial row per block that the host sums in float64.

Feature flag: ``COLMAP_VGGTGS_TRITON=0`` disables the kernel. When Triton is missing, no
CUDA device is present (and ``TRITON_INTERPRET=1`` is not set) or the kernel fails to build,
:func:`project_triton` logs once and falls back to :func:`.analytic.project_analytic`.
Under ``TRITON_INTERPRET=1`` the same kernels run on the CPU (slowly), which is how CI
tests the kernel code itself.
"""

from __future__ import annotations

import logging
import os

import torch

from .projection import (ALPHA_THRESHOLD, EPS2D, GSPLAT_PIXEL_OFFSET, RADIUS_SIGMAS, Projection,
                         broadcast_calib, max_radius2_tensor)

log = logging.getLogger(__name__)

_BROKEN: str | None = None  # reason the kernel could not run (set once, then we fall back)
N_VIEW_GRADS = 21  # 9 rotation + 3 translation + 9 calibration
# Arithmetic precision inside the kernels for float32 tensors. float32 arithmetic reaches
# ~1e-6 relative L2 on the calibration gradients (cancellation in the per-view sums and in
# det Sigma2d); float64 registers with float32 memory traffic keep the memory-bound kernels'
# speed and match the float64 reference to ~1e-7. Override with COLMAP_VGGTGS_TRITON_FP64=0.
COMPUTE_FLOAT64 = os.environ.get("COLMAP_VGGTGS_TRITON_FP64", "1") != "0"

try:  # Triton is optional: the package must import without it.
    import triton
    import triton.language as tl

    HAVE_TRITON = True
except Exception:  # pragma: no cover - depends on the environment
    triton = None
    tl = None
    HAVE_TRITON = False


def interpreting() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


def triton_enabled() -> bool:
    """True when the fused kernel may be used (flag on, Triton present, CUDA or interpreter)."""
    if os.environ.get("COLMAP_VGGTGS_TRITON", "1") == "0" or not HAVE_TRITON or _BROKEN:
        return False
    return interpreting() or torch.cuda.is_available()


if HAVE_TRITON:
    _ALPHA_T = tl.constexpr(ALPHA_THRESHOLD)
    _EXTENT = tl.constexpr(RADIUS_SIGMAS)
    _OFFSET = tl.constexpr(GSPLAT_PIXEL_OFFSET)

    @triton.jit
    def _cvt(x, ACC64: tl.constexpr):
        if ACC64:
            return x.to(tl.float64)
        else:
            return x

    @triton.jit
    def _forward_terms(means_ptr, cov_ptr, view_ptr, calib_ptr, r2max_ptr, opac_ptr, c, offs, mask,
                       N, width, height, near, far, eps2d, HAS_OPAC: tl.constexpr,
                       ACC64: tl.constexpr):
        vb = view_ptr + c * 16
        r00 = _cvt(tl.load(vb + 0), ACC64)
        r01 = _cvt(tl.load(vb + 1), ACC64)
        r02 = _cvt(tl.load(vb + 2), ACC64)
        t0 = _cvt(tl.load(vb + 3), ACC64)
        r10 = _cvt(tl.load(vb + 4), ACC64)
        r11 = _cvt(tl.load(vb + 5), ACC64)
        r12 = _cvt(tl.load(vb + 6), ACC64)
        t1 = _cvt(tl.load(vb + 7), ACC64)
        r20 = _cvt(tl.load(vb + 8), ACC64)
        r21 = _cvt(tl.load(vb + 9), ACC64)
        r22 = _cvt(tl.load(vb + 10), ACC64)
        t2 = _cvt(tl.load(vb + 11), ACC64)
        cb = calib_ptr + c * 9
        fx = _cvt(tl.load(cb + 0), ACC64)
        fy = _cvt(tl.load(cb + 1), ACC64)
        cx = _cvt(tl.load(cb + 2), ACC64)
        cy = _cvt(tl.load(cb + 3), ACC64)
        k1 = _cvt(tl.load(cb + 4), ACC64)
        k2 = _cvt(tl.load(cb + 5), ACC64)
        k3 = _cvt(tl.load(cb + 6), ACC64)
        p1 = _cvt(tl.load(cb + 7), ACC64)
        p2 = _cvt(tl.load(cb + 8), ACC64)
        r2max = _cvt(tl.load(r2max_ptr + c), ACC64)
        mx = _cvt(tl.load(means_ptr + offs * 3 + 0, mask=mask, other=0.0), ACC64)
        my = _cvt(tl.load(means_ptr + offs * 3 + 1, mask=mask, other=0.0), ACC64)
        mz = _cvt(tl.load(means_ptr + offs * 3 + 2, mask=mask, other=0.0), ACC64)
        s00 = _cvt(tl.load(cov_ptr + offs * 6 + 0, mask=mask, other=0.0), ACC64)
        s01 = _cvt(tl.load(cov_ptr + offs * 6 + 1, mask=mask, other=0.0), ACC64)
        s02 = _cvt(tl.load(cov_ptr + offs * 6 + 2, mask=mask, other=0.0), ACC64)
        s11 = _cvt(tl.load(cov_ptr + offs * 6 + 3, mask=mask, other=0.0), ACC64)
        s12 = _cvt(tl.load(cov_ptr + offs * 6 + 4, mask=mask, other=0.0), ACC64)
        s22 = _cvt(tl.load(cov_ptr + offs * 6 + 5, mask=mask, other=0.0), ACC64)
        px = r00 * mx + r01 * my + r02 * mz + t0
        py = r10 * mx + r11 * my + r12 * mz + t1
        pz = r20 * mx + r21 * my + r22 * mz + t2
        zvalid = (pz > near) & (pz < far) & mask
        zs = tl.where(zvalid, pz, 1.0)
        iz = 1.0 / zs
        u = px * iz
        v = py * iz
        inside = zvalid & (u * u + v * v < r2max)
        u = tl.where(inside, u, 0.0)
        v = tl.where(inside, v, 0.0)
        r2 = u * u + v * v
        d = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        d1 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        ud = d * u + 2.0 * p1 * u * v + p2 * (r2 + 2.0 * u * u)
        vd = d * v + p1 * (r2 + 2.0 * v * v) + 2.0 * p2 * u * v
        U = fx * ud + cx
        V = fy * vd + cy
        a00 = d + 2.0 * u * u * d1 + 2.0 * p1 * v + 6.0 * p2 * u
        a01 = 2.0 * u * v * d1 + 2.0 * p1 * u + 2.0 * p2 * v
        a11 = d + 2.0 * v * v * d1 + 6.0 * p1 * v + 2.0 * p2 * u
        m00 = a00 * iz
        m01 = a01 * iz
        m02 = -(a00 * u + a01 * v) * iz
        m10 = a01 * iz
        m11 = a11 * iz
        m12 = -(a01 * u + a11 * v) * iz
        j00 = fx * m00
        j01 = fx * m01
        j02 = fx * m02
        j10 = fy * m10
        j11 = fy * m11
        j12 = fy * m12
        # Sc = R S R^T via Q = R S
        q00 = r00 * s00 + r01 * s01 + r02 * s02
        q01 = r00 * s01 + r01 * s11 + r02 * s12
        q02 = r00 * s02 + r01 * s12 + r02 * s22
        q10 = r10 * s00 + r11 * s01 + r12 * s02
        q11 = r10 * s01 + r11 * s11 + r12 * s12
        q12 = r10 * s02 + r11 * s12 + r12 * s22
        q20 = r20 * s00 + r21 * s01 + r22 * s02
        q21 = r20 * s01 + r21 * s11 + r22 * s12
        q22 = r20 * s02 + r21 * s12 + r22 * s22
        c00_ = q00 * r00 + q01 * r01 + q02 * r02
        c01_ = q00 * r10 + q01 * r11 + q02 * r12
        c02_ = q00 * r20 + q01 * r21 + q02 * r22
        c11_ = q10 * r10 + q11 * r11 + q12 * r12
        c12_ = q10 * r20 + q11 * r21 + q12 * r22
        c22_ = q20 * r20 + q21 * r21 + q22 * r22
        # JS = J Sc (2 x 3)
        js00 = j00 * c00_ + j01 * c01_ + j02 * c02_
        js01 = j00 * c01_ + j01 * c11_ + j02 * c12_
        js02 = j00 * c02_ + j01 * c12_ + j02 * c22_
        js10 = j10 * c00_ + j11 * c01_ + j12 * c02_
        js11 = j10 * c01_ + j11 * c11_ + j12 * c12_
        js12 = j10 * c02_ + j11 * c12_ + j12 * c22_
        e00 = js00 * j00 + js01 * j01 + js02 * j02 + eps2d
        e01 = js00 * j10 + js01 * j11 + js02 * j12
        e11 = js10 * j10 + js11 * j11 + js12 * j12 + eps2d
        det = e00 * e11 - e01 * e01
        valid = inside & (det > 0.0)
        if HAS_OPAC:
            o = _cvt(tl.load(opac_ptr + offs, mask=mask, other=0.0), ACC64)
            valid = valid & (o >= _ALPHA_T)
            ext = tl.sqrt(2.0 * tl.log(tl.maximum(o, _ALPHA_T) / _ALPHA_T))
            ext = tl.minimum(ext, _EXTENT)
        else:
            ext = _EXTENT
        rx = tl.ceil(ext * tl.sqrt(tl.maximum(e00, 0.0)))
        ry = tl.ceil(ext * tl.sqrt(tl.maximum(e11, 0.0)))
        gx = U + _OFFSET
        gy = V + _OFFSET
        valid = valid & (gx + rx > 0.0) & (gx - rx < width) & (gy + ry > 0.0) & (gy - ry < height)
        dets = tl.where(valid, det, 1.0)
        return (valid, px, py, pz, iz, u, v, r2, d1, ud, vd, U, V, a00, a01, a11,
                m00, m01, m02, m10, m11, m12, j00, j01, j02, j10, j11, j12,
                c00_, c01_, c02_, c11_, c12_, c22_, js00, js01, js02, js10, js11, js12,
                e00, e01, e11, dets, rx, ry, mx, my, mz, s00, s01, s02, s11, s12, s22,
                r00, r01, r02, r10, r11, r12, r20, r21, r22, fx, fy, k1, k2, k3, p1, p2)

    @triton.jit
    def _proj_fwd_kernel(means_ptr, cov_ptr, view_ptr, calib_ptr, r2max_ptr, opac_ptr,
                         m2d_ptr, conic_ptr, depth_ptr, radii_ptr, N, width, height, near, far,
                         eps2d, HAS_OPAC: tl.constexpr, ACC64: tl.constexpr, BLOCK: tl.constexpr):
        pid = tl.program_id(0)
        c = tl.program_id(1)
        offs = pid * BLOCK + tl.arange(0, BLOCK)
        mask = offs < N
        (valid, px, py, pz, iz, u, v, r2, d1, ud, vd, U, V, a00, a01, a11,
         m00, m01, m02, m10, m11, m12, j00, j01, j02, j10, j11, j12,
         c00_, c01_, c02_, c11_, c12_, c22_, js00, js01, js02, js10, js11, js12,
         e00, e01, e11, dets, rx, ry, mx, my, mz, s00, s01, s02, s11, s12, s22,
         r00, r01, r02, r10, r11, r12, r20, r21, r22, fx, fy, k1, k2, k3, p1, p2) = _forward_terms(
            means_ptr, cov_ptr, view_ptr, calib_ptr, r2max_ptr, opac_ptr, c, offs, mask,
            N, width, height, near, far, eps2d, HAS_OPAC, ACC64)
        o = c * N + offs
        OUT_T = m2d_ptr.dtype.element_ty
        tl.store(m2d_ptr + o * 2 + 0, tl.where(valid, U, 0.0).to(OUT_T), mask=mask)
        tl.store(m2d_ptr + o * 2 + 1, tl.where(valid, V, 0.0).to(OUT_T), mask=mask)
        tl.store(conic_ptr + o * 3 + 0, tl.where(valid, e11 / dets, 0.0).to(OUT_T), mask=mask)
        tl.store(conic_ptr + o * 3 + 1, tl.where(valid, -e01 / dets, 0.0).to(OUT_T), mask=mask)
        tl.store(conic_ptr + o * 3 + 2, tl.where(valid, e00 / dets, 0.0).to(OUT_T), mask=mask)
        tl.store(depth_ptr + o, tl.where(valid, pz, 0.0).to(OUT_T), mask=mask)
        tl.store(radii_ptr + o * 2 + 0, tl.where(valid, rx, 0.0).to(tl.int32), mask=mask)
        tl.store(radii_ptr + o * 2 + 1, tl.where(valid, ry, 0.0).to(tl.int32), mask=mask)

    @triton.jit
    def _proj_bwd_kernel(means_ptr, cov_ptr, view_ptr, calib_ptr, r2max_ptr, opac_ptr,
                         gm2d_ptr, gconic_ptr, gdepth_ptr, gmeans_ptr, gcov_ptr, gview_ptr,
                         N, NB, width, height, near, far, eps2d,
                         HAS_OPAC: tl.constexpr, ACC64: tl.constexpr, BLOCK: tl.constexpr):
        pid = tl.program_id(0)
        c = tl.program_id(1)
        offs = pid * BLOCK + tl.arange(0, BLOCK)
        mask = offs < N
        (valid, px, py, pz, iz, u, v, r2, d1, ud, vd, U, V, a00, a01, a11,
         m00, m01, m02, m10, m11, m12, j00, j01, j02, j10, j11, j12,
         c00_, c01_, c02_, c11_, c12_, c22_, js00, js01, js02, js10, js11, js12,
         e00, e01, e11, dets, rx, ry, mx, my, mz, s00, s01, s02, s11, s12, s22,
         r00, r01, r02, r10, r11, r12, r20, r21, r22, fx, fy, k1, k2, k3, p1, p2) = _forward_terms(
            means_ptr, cov_ptr, view_ptr, calib_ptr, r2max_ptr, opac_ptr, c, offs, mask,
            N, width, height, near, far, eps2d, HAS_OPAC, ACC64)
        o = c * N + offs
        OUT_T = gmeans_ptr.dtype.element_ty
        gU = tl.where(valid, _cvt(tl.load(gm2d_ptr + o * 2 + 0, mask=mask, other=0.0), ACC64), 0.0)
        gV = tl.where(valid, _cvt(tl.load(gm2d_ptr + o * 2 + 1, mask=mask, other=0.0), ACC64), 0.0)
        ga = tl.where(valid, _cvt(tl.load(gconic_ptr + o * 3 + 0, mask=mask, other=0.0), ACC64), 0.0)
        gb = tl.where(valid, _cvt(tl.load(gconic_ptr + o * 3 + 1, mask=mask, other=0.0), ACC64), 0.0) * 0.5
        gc = tl.where(valid, _cvt(tl.load(gconic_ptr + o * 3 + 2, mask=mask, other=0.0), ACC64), 0.0)
        gz = tl.where(valid, _cvt(tl.load(gdepth_ptr + o, mask=mask, other=0.0), ACC64), 0.0)
        # conic = Sigma2d^-1: dL/dSigma2d = -Inv G Inv
        i00 = e11 / dets
        i01 = -e01 / dets
        i11 = e00 / dets
        t00 = ga * i00 + gb * i01
        t01 = ga * i01 + gb * i11
        t10 = gb * i00 + gc * i01
        t11 = gb * i01 + gc * i11
        gs00 = -(i00 * t00 + i01 * t10)
        gs01 = -(i00 * t01 + i01 * t11)
        gs11 = -(i01 * t01 + i11 * t11)
        # dL/dJ = 2 GS J Sc
        gj00 = 2.0 * (gs00 * js00 + gs01 * js10)
        gj01 = 2.0 * (gs00 * js01 + gs01 * js11)
        gj02 = 2.0 * (gs00 * js02 + gs01 * js12)
        gj10 = 2.0 * (gs01 * js00 + gs11 * js10)
        gj11 = 2.0 * (gs01 * js01 + gs11 * js11)
        gj12 = 2.0 * (gs01 * js02 + gs11 * js12)
        # dL/dSc = J^T GS J, with W = GS J
        w00 = gs00 * j00 + gs01 * j10
        w01 = gs00 * j01 + gs01 * j11
        w02 = gs00 * j02 + gs01 * j12
        w10 = gs01 * j00 + gs11 * j10
        w11 = gs01 * j01 + gs11 * j11
        w12 = gs01 * j02 + gs11 * j12
        h00 = j00 * w00 + j10 * w10
        h01 = j00 * w01 + j10 * w11
        h02 = j00 * w02 + j10 * w12
        h11 = j01 * w01 + j11 * w11
        h12 = j01 * w02 + j11 * w12
        h22 = j02 * w02 + j12 * w12
        # Y = H R ; dL/dS = R^T Y ; dL/dR (covariance part) = 2 Y S
        y00 = h00 * r00 + h01 * r10 + h02 * r20
        y01 = h00 * r01 + h01 * r11 + h02 * r21
        y02 = h00 * r02 + h01 * r12 + h02 * r22
        y10 = h01 * r00 + h11 * r10 + h12 * r20
        y11 = h01 * r01 + h11 * r11 + h12 * r21
        y12 = h01 * r02 + h11 * r12 + h12 * r22
        y20 = h02 * r00 + h12 * r10 + h22 * r20
        y21 = h02 * r01 + h12 * r11 + h22 * r21
        y22 = h02 * r02 + h12 * r12 + h22 * r22
        gw00 = r00 * y00 + r10 * y10 + r20 * y20
        gw01 = r00 * y01 + r10 * y11 + r20 * y21
        gw02 = r00 * y02 + r10 * y12 + r20 * y22
        gw11 = r01 * y01 + r11 * y11 + r21 * y21
        gw12 = r01 * y02 + r11 * y12 + r21 * y22
        gw22 = r02 * y02 + r12 * y12 + r22 * y22
        tl.atomic_add(gcov_ptr + offs * 6 + 0, (gw00).to(OUT_T), mask=mask)
        tl.atomic_add(gcov_ptr + offs * 6 + 1, (2.0 * gw01).to(OUT_T), mask=mask)
        tl.atomic_add(gcov_ptr + offs * 6 + 2, (2.0 * gw02).to(OUT_T), mask=mask)
        tl.atomic_add(gcov_ptr + offs * 6 + 3, (gw11).to(OUT_T), mask=mask)
        tl.atomic_add(gcov_ptr + offs * 6 + 4, (2.0 * gw12).to(OUT_T), mask=mask)
        tl.atomic_add(gcov_ptr + offs * 6 + 5, (gw22).to(OUT_T), mask=mask)
        gr00 = 2.0 * (y00 * s00 + y01 * s01 + y02 * s02)
        gr01 = 2.0 * (y00 * s01 + y01 * s11 + y02 * s12)
        gr02 = 2.0 * (y00 * s02 + y01 * s12 + y02 * s22)
        gr10 = 2.0 * (y10 * s00 + y11 * s01 + y12 * s02)
        gr11 = 2.0 * (y10 * s01 + y11 * s11 + y12 * s12)
        gr12 = 2.0 * (y10 * s02 + y11 * s12 + y12 * s22)
        gr20 = 2.0 * (y20 * s00 + y21 * s01 + y22 * s02)
        gr21 = 2.0 * (y20 * s01 + y21 * s11 + y22 * s12)
        gr22 = 2.0 * (y20 * s02 + y21 * s12 + y22 * s22)
        # J = D M
        g_fx = gj00 * m00 + gj01 * m01 + gj02 * m02
        g_fy = gj10 * m10 + gj11 * m11 + gj12 * m12
        gm00 = fx * gj00
        gm01 = fx * gj01
        gm02 = fx * gj02
        gm10 = fy * gj10
        gm11 = fy * gj11
        gm12 = fy * gj12
        # M = A B
        gA00 = (gm00 - gm02 * u) * iz
        gA01 = (gm01 - gm02 * v) * iz + (gm10 - gm12 * u) * iz
        gA11 = (gm11 - gm12 * v) * iz
        gB00 = a00 * gm00 + a01 * gm10
        gB02 = a00 * gm02 + a01 * gm12
        gB11 = a01 * gm01 + a11 * gm11
        gB12 = a01 * gm02 + a11 * gm12
        iz2 = iz * iz
        g_x = -gB02 * iz2
        g_y = -gB12 * iz2
        g_z = -(gB00 + gB11) * iz2 + 2.0 * (gB02 * px + gB12 * py) * iz2 * iz
        # A(u, v; k, p)
        d2 = 2.0 * k2 + 6.0 * k3 * r2
        uu = u * u
        vv = v * v
        uv = u * v
        da00_du = 6.0 * u * d1 + 4.0 * uu * u * d2 + 6.0 * p2
        da00_dv = 2.0 * v * d1 + 4.0 * uu * v * d2 + 2.0 * p1
        da01_dv = 2.0 * u * d1 + 4.0 * u * vv * d2 + 2.0 * p2
        da11_dv = 6.0 * v * d1 + 4.0 * vv * v * d2 + 6.0 * p1
        g_u = gA00 * da00_du + gA01 * da00_dv + gA11 * da01_dv
        g_v = gA00 * da00_dv + gA01 * da01_dv + gA11 * da11_dv
        r4 = r2 * r2
        g_k1 = gA00 * (r2 + 2.0 * uu) + gA01 * (2.0 * uv) + gA11 * (r2 + 2.0 * vv)
        g_k2 = gA00 * (r4 + 4.0 * uu * r2) + gA01 * (4.0 * uv * r2) + gA11 * (r4 + 4.0 * vv * r2)
        g_k3 = (gA00 * (r4 * r2 + 6.0 * uu * r4) + gA01 * (6.0 * uv * r4)
                + gA11 * (r4 * r2 + 6.0 * vv * r4))
        g_p1 = gA00 * (2.0 * v) + gA01 * (2.0 * u) + gA11 * (6.0 * v)
        g_p2 = gA00 * (6.0 * u) + gA01 * (2.0 * v) + gA11 * (2.0 * u)
        # centre
        g_fx = g_fx + gU * ud
        g_fy = g_fy + gV * vd
        g_ud = fx * gU
        g_vd = fy * gV
        g_u = g_u + a00 * g_ud + a01 * g_vd
        g_v = g_v + a01 * g_ud + a11 * g_vd
        gr = g_ud * u + g_vd * v
        g_k1 = g_k1 + gr * r2
        g_k2 = g_k2 + gr * r4
        g_k3 = g_k3 + gr * r4 * r2
        g_p1 = g_p1 + g_ud * (2.0 * uv) + g_vd * (r2 + 2.0 * vv)
        g_p2 = g_p2 + g_ud * (r2 + 2.0 * uu) + g_vd * (2.0 * uv)
        g_x = tl.where(valid, g_x + g_u * iz, 0.0)
        g_y = tl.where(valid, g_y + g_v * iz, 0.0)
        g_z = tl.where(valid, g_z - (g_u * u + g_v * v) * iz + gz, 0.0)
        # p = R m + t
        tl.atomic_add(gmeans_ptr + offs * 3 + 0, (r00 * g_x + r10 * g_y + r20 * g_z).to(OUT_T), mask=mask)
        tl.atomic_add(gmeans_ptr + offs * 3 + 1, (r01 * g_x + r11 * g_y + r21 * g_z).to(OUT_T), mask=mask)
        tl.atomic_add(gmeans_ptr + offs * 3 + 2, (r02 * g_x + r12 * g_y + r22 * g_z).to(OUT_T), mask=mask)
        vb = gview_ptr + (c * NB + pid) * 21
        tl.store(vb + 0, tl.sum((tl.where(valid, gr00 + g_x * mx, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 1, tl.sum((tl.where(valid, gr01 + g_x * my, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 2, tl.sum((tl.where(valid, gr02 + g_x * mz, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 3, tl.sum((tl.where(valid, gr10 + g_y * mx, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 4, tl.sum((tl.where(valid, gr11 + g_y * my, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 5, tl.sum((tl.where(valid, gr12 + g_y * mz, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 6, tl.sum((tl.where(valid, gr20 + g_z * mx, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 7, tl.sum((tl.where(valid, gr21 + g_z * my, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 8, tl.sum((tl.where(valid, gr22 + g_z * mz, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 9, tl.sum((g_x).to(tl.float64), axis=0))
        tl.store(vb + 10, tl.sum((g_y).to(tl.float64), axis=0))
        tl.store(vb + 11, tl.sum((g_z).to(tl.float64), axis=0))
        tl.store(vb + 12, tl.sum((tl.where(valid, g_fx, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 13, tl.sum((tl.where(valid, g_fy, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 14, tl.sum((gU).to(tl.float64), axis=0))
        tl.store(vb + 15, tl.sum((gV).to(tl.float64), axis=0))
        tl.store(vb + 16, tl.sum((tl.where(valid, g_k1, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 17, tl.sum((tl.where(valid, g_k2, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 18, tl.sum((tl.where(valid, g_k3, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 19, tl.sum((tl.where(valid, g_p1, 0.0)).to(tl.float64), axis=0))
        tl.store(vb + 20, tl.sum((tl.where(valid, g_p2, 0.0)).to(tl.float64), axis=0))


def _acc64(dtype: torch.dtype) -> bool:
    """Compute in float64 registers (float32 tensors in and out) when COMPUTE_FLOAT64 is on."""
    return COMPUTE_FLOAT64 or dtype == torch.float64


def _block(n: int) -> int:
    # One Gaussian per thread (4 warps): the backward keeps ~100 values live, in float64
    # registers by default, so wider blocks would spill. The interpreter prefers few programs.
    return 128 if not interpreting() else max(16, min(1024, triton.next_power_of_2(max(1, n))))


class TritonProjectGaussians(torch.autograd.Function):
    """Fused projection; backward by the analytic formulas in one kernel."""

    @staticmethod
    def forward(ctx, means, covars6, viewmats, calib, r2_max, width, height, near, far, eps2d,
                opacities=None):
        C, N = viewmats.shape[0], means.shape[0]
        dt, dev = means.dtype, means.device
        means_c = means.detach().contiguous()
        cov_c = covars6.detach().to(dt).contiguous()
        view_c = viewmats.detach().to(dt).contiguous()
        calib_c = calib.detach().to(dt).contiguous()
        r2_c = r2_max.detach().to(dt).contiguous()
        opac_c = (opacities.detach().to(dt).contiguous() if opacities is not None
                  else torch.zeros(1, dtype=dt, device=dev))
        m2d = torch.empty(C, N, 2, dtype=dt, device=dev)
        conics = torch.empty(C, N, 3, dtype=dt, device=dev)
        depths = torch.empty(C, N, dtype=dt, device=dev)
        radii = torch.empty(C, N, 2, dtype=torch.int32, device=dev)
        BLOCK = _block(N)
        grid = (triton.cdiv(N, BLOCK), C)
        if N > 0 and C > 0:
            _proj_fwd_kernel[grid](means_c, cov_c, view_c, calib_c, r2_c, opac_c, m2d, conics, depths,
                                   radii, N, float(width), float(height), float(near), float(far),
                                   float(eps2d), HAS_OPAC=opacities is not None,
                                   ACC64=_acc64(dt), BLOCK=BLOCK)
        ctx.save_for_backward(means_c, cov_c, view_c, calib_c, r2_c, opac_c)
        ctx.cfg = (width, height, near, far, eps2d, opacities is not None, BLOCK)
        ctx.mark_non_differentiable(radii)
        return m2d, conics, depths, radii

    @staticmethod
    def backward(ctx, g_m2d, g_conics, g_depths, _g_radii):
        means, cov, view, calib, r2, opac = ctx.saved_tensors
        width, height, near, far, eps2d, has_opac, BLOCK = ctx.cfg
        C, N = view.shape[0], means.shape[0]
        dt, dev = means.dtype, means.device
        prep = lambda g, shape: (torch.zeros(shape, dtype=dt, device=dev) if g is None  # noqa: E731
                                 else g.to(dt).contiguous())
        g_m2d = prep(g_m2d, (C, N, 2))
        g_conics = prep(g_conics, (C, N, 3))
        g_depths = prep(g_depths, (C, N))
        NB = triton.cdiv(N, BLOCK)
        g_means = torch.zeros(N, 3, dtype=dt, device=dev)
        g_cov = torch.zeros(N, 6, dtype=dt, device=dev)
        partial = torch.zeros(C, max(NB, 1), N_VIEW_GRADS, dtype=torch.float64, device=dev)
        if N > 0 and C > 0:
            try:
                _proj_bwd_kernel[(NB, C)](means, cov, view, calib, r2, opac, g_m2d, g_conics,
                                          g_depths, g_means, g_cov, partial, N, NB, float(width),
                                          float(height), float(near), float(far), float(eps2d),
                                          HAS_OPAC=has_opac, ACC64=_acc64(dt), BLOCK=BLOCK)
            except Exception as exc:  # the backward kernel builds lazily: same fallback as forward
                global _BROKEN
                _BROKEN = f"{type(exc).__name__}: {exc}"
                log.warning("fused Triton projection backward unavailable (%s); using the PyTorch "
                            "analytic backward", _BROKEN)
                from .analytic import projection_backward

                return (*projection_backward(means, cov, view, calib, r2, width, height, near, far,
                                             eps2d, g_m2d, g_conics, g_depths,
                                             opac if has_opac else None),
                        None, None, None, None, None, None, None)
        sums = partial.double().sum(1).to(dt)  # [C, 21]
        g_view = torch.zeros(C, 4, 4, dtype=dt, device=dev)
        g_view[:, :3, :3] = sums[:, :9].reshape(C, 3, 3)
        g_view[:, :3, 3] = sums[:, 9:12]
        g_calib = sums[:, 12:21]
        return g_means, g_cov, g_view, g_calib, None, None, None, None, None, None, None


def project_triton(means: torch.Tensor, covars6: torch.Tensor, viewmats: torch.Tensor,
                   calib: torch.Tensor, width: int, height: int, near: float = 0.01,
                   far: float = 1e4, eps2d: float = EPS2D, r2_max: torch.Tensor | None = None,
                   opacities: torch.Tensor | None = None) -> Projection:
    """Same contract as :func:`.projection.project_reference`, fused Triton kernels.

    Falls back to :func:`.analytic.project_analytic` (logged once) when the kernel cannot run.
    """
    global _BROKEN
    C = viewmats.shape[0]
    calib = broadcast_calib(calib, C)
    if r2_max is None:
        r2_max = max_radius2_tensor(calib)
    if triton_enabled() and (means.is_cuda or interpreting()):
        try:
            m2d, conics, depths, radii = TritonProjectGaussians.apply(
                means, covars6, viewmats, calib, r2_max, int(width), int(height), float(near),
                float(far), float(eps2d), opacities)
            return Projection(means2d=m2d, conics=conics, depths=depths, radii=radii)
        except Exception as exc:  # compilation or launch failure: fall back for good
            _BROKEN = f"{type(exc).__name__}: {exc}"
            log.warning("fused Triton projection unavailable (%s); using the PyTorch analytic "
                        "projection", _BROKEN)
    from .analytic import project_analytic

    return project_analytic(means, covars6, viewmats, calib, width, height, near, far, eps2d,
                            r2_max=r2_max, opacities=opacities)
