"""GPU checks of the fused Triton projection and the gsplat backend (run on the GPU machine)."""

from __future__ import annotations

import pytest
import torch

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.geometry import se3_exp
from colmap_vggtgs.render import project, render
from colmap_vggtgs.render.parameterization import CalibrationParameters, PoseParameters
from colmap_vggtgs.render.projection import quat_scale_to_covar6
from colmap_vggtgs.render.rasterize_torch import rasterize_torch
from colmap_vggtgs.types import Gaussians

pytestmark = pytest.mark.gpu
DEV = torch.device("cuda")
CAM = Camera(320, 240, 260.0, 255.0, 160.3, 119.6, k1=-0.32, k2=0.09, k3=-0.01, p1=0.0015, p2=-0.0008)


def rel_l2(a, b):
    return float((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-300))


def scene(N, C, seed=0, spread=1.0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(N, 3, generator=g, dtype=torch.float64) * torch.tensor([1.6, 1.2, 0.8]) * spread
    means[:, 2] += 3.0
    quats = torch.randn(N, 4, generator=g, dtype=torch.float64)
    log_scales = torch.randn(N, 3, generator=g, dtype=torch.float64) * 0.3 - 3.0
    xi = torch.randn(C, 6, generator=g, dtype=torch.float64) * 0.05
    xi[0] = 0
    # float32-representable values, so both precisions start from identical inputs
    f = lambda t: t.float().double()  # noqa: E731
    return f(means), f(quats), f(log_scales), f(se3_exp(xi))


def kernel_vs_reference_errors(N=20000, C=8, spread=1.0, device=DEV, cam=CAM):
    """Relative L2 of float32 fused-kernel gradients against the float64 reference.

    Both projections see the same float32-representable inputs (means, covariances,
    cam_from_world, calibration); their gradients are chained in float64 through the
    bounded calibration parameterisation, the SE(3) increments and the quaternion/scale
    covariance (paper: "including reparameterization and FoV clipping").
    """
    from colmap_vggtgs.render import triton_projection as tp

    means, quats, log_scales, T = scene(N, C, spread=spread)
    g = torch.Generator().manual_seed(1)
    xi0 = torch.randn(C, 6, generator=g, dtype=torch.float64) * 0.01
    w = [torch.randn(C, N, 2, generator=g, dtype=torch.float64).float(),
         torch.randn(C, N, 3, generator=g, dtype=torch.float64).float() * 50,
         torch.randn(C, N, generator=g, dtype=torch.float64).float()]
    opac = torch.rand(N, generator=g, dtype=torch.float64).float()
    # float64 parameterisation -> float32-representable physical inputs
    q = quats.to(device).requires_grad_()
    s = log_scales.to(device).requires_grad_()
    cp = CalibrationParameters(cam, dtype=torch.float64, device=device)
    pp = PoseParameters(T.to(device))
    with torch.no_grad():
        pp.xi.copy_(xi0.to(device))
    cov = quat_scale_to_covar6(q, s)
    Tp = pp()
    calib = cp()
    phys = [means.to(device), cov.detach().float().double(), Tp.detach().float().double(),
            calib.detach().float().double()]
    r2 = torch.full((C,), cam.max_radius2(), dtype=torch.float64, device=device)
    res = {}
    for impl, dt in (("reference", torch.float64), ("triton", torch.float32)):
        x = [t.to(dt).clone().requires_grad_() for t in phys]
        fn = project_reference_fn if impl == "reference" else tp.project_triton
        proj = fn(x[0], x[1], x[2], x[3], cam.width, cam.height, r2_max=r2.to(dt),
                  opacities=opac.to(device, dt))
        loss = sum((o * wi.to(device, dt)).sum() for o, wi in zip((proj.means2d, proj.conics, proj.depths), w))
        loss.backward()
        g_q, g_s, g_xi, g_f, g_pp, g_rk, g_rp = torch.autograd.grad(
            [cov, Tp, calib], [q, s, pp.xi, cp.log_f, cp.pp, cp.rho_k, cp.rho_p],
            [x[1].grad.double(), x[2].grad.double(), x[3].grad.double()], retain_graph=True)
        res[impl] = dict(means2d=proj.means2d.detach(), conics=proj.conics.detach(), radii=proj.radii,
                         means=x[0].grad, quats=g_q, log_scales=g_s, xi=g_xi,
                         calib=torch.cat([g_f, g_pp, g_rk, g_rp]), log_f=g_f, pp=g_pp, rho_k=g_rk, rho_p=g_rp)
    ref, out = res["reference"], res["triton"]
    vis = (ref["radii"] > 0).all(-1)
    pc = torch.einsum("cij,nj->cni", phys[2][:, :3, :3], phys[0]) + phys[2][:, None, :3, 3]
    beyond = (pc[..., 0] ** 2 + pc[..., 1] ** 2) / pc[..., 2].clamp_min(1e-6) ** 2 > r2[:, None]
    info = dict(visible=vis.double().mean().item(), beyond_fov=beyond.double().mean().item(),
                beyond_and_visible=int((vis & beyond).sum()),
                radii_mismatch=(out["radii"] != ref["radii"]).any(-1).double().mean().item(),
                broken=tp._BROKEN)
    errs = {k: rel_l2(out[k], ref[k]) for k in ref if k != "radii"}
    return errs, info


def project_reference_fn(*args, **kw):
    from colmap_vggtgs.render.projection import project_reference

    return project_reference(*args, **kw)


@pytest.mark.parametrize("spread", [1.0, 2.5])  # 2.5: many Gaussians beyond the FoV limit
def test_fused_kernel_float32_gradients_vs_float64_reference(spread):
    from colmap_vggtgs.render import triton_projection as tp

    assert tp.triton_enabled(), "Triton kernel disabled or unavailable on this GPU machine"
    errs, info = kernel_vs_reference_errors(spread=spread)
    print("float32 fused kernel vs float64 reference, relative L2:", errs, info)
    assert info["broken"] is None, info["broken"]
    assert 0.2 < info["visible"] < 0.99
    assert info["beyond_and_visible"] == 0  # never folded back
    if spread > 2:
        assert info["beyond_fov"] > 0.05  # FoV clipping is exercised
    assert info["radii_mismatch"] < 1e-3
    for k, e in errs.items():
        assert e < 4.1e-7, (k, e)


def _gaussians(N, seed=3, device=DEV):
    means, quats, log_scales, _ = scene(N, 1, seed=seed, spread=1.2)
    g = torch.Generator().manual_seed(seed)
    return Gaussians(means.float().to(device), quats.float().to(device), (log_scales + 0.4).float().to(device),
                     torch.randn(N, generator=g).to(device), torch.randn(N, 3, generator=g).to(device),
                     torch.zeros(N, 0, 3, device=device))


def test_gsplat_backend_matches_cpu_rasterizer():
    gs = _gaussians(3000)
    C = 3
    _, _, _, T = scene(10, C, seed=5)
    T = T.float().to(DEV)
    calib = torch.tensor(CAM.params(), dtype=torch.float32, device=DEV)
    bg = torch.tensor([0.1, 0.3, 0.5], device=DEV)
    out_g = render(gs, T, calib, CAM.width, CAM.height, backend="gsplat", background=bg)
    out_t = render(gs, T, calib, CAM.width, CAM.height, backend="torch", background=bg)
    assert out_g.alpha.mean() > 0.3
    assert (out_g.rgb - out_t.rgb).abs().max() < 1e-4
    assert (out_g.alpha - out_t.alpha).abs().max() < 1e-4
    cov = out_g.alpha > 0.5
    assert ((out_g.depth - out_t.depth).abs()[cov] / out_t.depth[cov]).max() < 1e-4
    # and the CPU copy of the scene gives the same image. That path also projects differently
    # (float32 torch analytic projection instead of the fused kernel's float64 registers), so a
    # Gaussian sitting on the 1/255 alpha cut or the transmittance stop may flip in a few pixels
    # (seen on an H200: 4e-4 at one pixel); the bulk must agree as tightly as above.
    gs_cpu = gs.to("cpu")
    out_c = render(gs_cpu, T.cpu(), calib.cpu(), CAM.width, CAM.height, background=bg.cpu())
    diff = (out_g.rgb.cpu() - out_c.rgb).abs()
    assert diff.mean() < 1e-6
    assert torch.quantile(diff.flatten(), 0.999) < 1e-4
    assert diff.max() < 2e-3


def test_gsplat_backend_gradients_match_torch_rasterizer():
    gs = _gaussians(2000, seed=8)
    C = 2
    _, _, _, T = scene(10, C, seed=6)
    proj = project(gs.means, quat_scale_to_covar6(gs.quats, gs.log_scales), T.float().to(DEV),
                   torch.tensor(CAM.params(), dtype=torch.float32, device=DEV), CAM.width, CAM.height,
                   opacities=torch.sigmoid(gs.opacity_logits))
    g = torch.Generator().manual_seed(2)
    feats = torch.rand(C, 2000, 4, generator=g).to(DEV)
    op = torch.sigmoid(gs.opacity_logits)[None].expand(C, -1).contiguous()
    w = torch.randn(C, CAM.height, CAM.width, 4, generator=g).to(DEV)
    from colmap_vggtgs.render.rasterize_gsplat import rasterize_gsplat

    res = []
    for fn in (rasterize_gsplat, rasterize_torch):
        leaves = [t.detach().clone().requires_grad_() for t in (proj.means2d, proj.conics, feats, op)]
        img, alpha = fn(*leaves, proj.radii, proj.depths, CAM.width, CAM.height)
        ((img * w).sum() + (alpha * w[..., 0]).sum()).backward()
        res.append((img.detach(), [t.grad for t in leaves]))
    assert (res[0][0] - res[1][0]).abs().max() < 1e-4
    for a, b in zip(res[0][1], res[1][1]):
        assert rel_l2(a, b) < 1e-3


def test_fused_kernel_matches_gsplat_projection_for_pinhole():
    from gsplat import fully_fused_projection

    cam = CAM.pinhole()
    gs = _gaussians(5000, seed=4)
    _, _, _, T = scene(10, 4, seed=7)
    T = T.float().to(DEV)
    covs = quat_scale_to_covar6(gs.quats, gs.log_scales)
    op = torch.sigmoid(gs.opacity_logits)
    ours = project(gs.means, covs, T, torch.tensor(cam.params(), dtype=torch.float32, device=DEV),
                   cam.width, cam.height, projection="triton", opacities=op)
    K = torch.tensor(cam.K(), dtype=torch.float32, device=DEV)
    K[0, 2] += 0.5  # gsplat's pixel centres sit at +0.5
    K[1, 2] += 0.5
    radii, m2d, depths, conics, _ = fully_fused_projection(gs.means, covs, None, None, T, K[None].expand(4, 3, 3),
                                                          cam.width, cam.height, opacities=op)
    # gsplat clamps the Jacobian outside 1.3 x FoV: compare Gaussians well inside the image
    ok = (radii > 0).all(-1) & (ours.radii > 0).all(-1)
    inner = ok & (m2d[..., 0] > 0.2 * cam.width) & (m2d[..., 0] < 0.8 * cam.width)
    inner &= (m2d[..., 1] > 0.2 * cam.height) & (m2d[..., 1] < 0.8 * cam.height)
    assert inner.sum() > 1000
    assert (ours.means2d[inner] + 0.5 - m2d[inner]).abs().max() < 1e-3
    assert rel_l2(ours.conics[inner], conics[inner]) < 1e-5
    assert ((ours.radii[inner] - radii[inner]).abs() <= 1).all()


def test_cuda_render_gradients_reach_every_parameter():
    gs = _gaussians(4000, seed=9)
    for t in (gs.means, gs.quats, gs.log_scales, gs.opacity_logits, gs.sh_dc):
        t.requires_grad_()
    cp = CalibrationParameters(CAM, device=DEV)
    _, _, _, T = scene(10, 3, seed=10)
    pp = PoseParameters(T.float().to(DEV))
    with torch.no_grad():
        pp.xi.add_(0.01)
    out = render(gs, pp(), cp(), CAM.width, CAM.height)
    target = torch.rand_like(out.rgb)
    ((out.rgb - target).abs().mean() + 0.1 * out.depth.mean()).backward()
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh_dc"):
        gr = getattr(gs, name).grad
        assert gr is not None and torch.isfinite(gr).all() and gr.abs().sum() > 0, name
    for p in (cp.log_f, cp.pp, cp.rho_k, cp.rho_p):
        assert torch.isfinite(p.grad).all() and (p.grad.abs() > 0).all()
    assert (pp.xi.grad[1:].abs().sum(-1) > 0).all() and (pp.xi.grad[0] == 0).all()


if __name__ == "__main__":  # CPU check of the test logic: TRITON_INTERPRET=1 python tests/test_render_gpu.py
    import sys

    for sp in (1.0, 2.5):
        print(kernel_vs_reference_errors(N=int(sys.argv[1]) if len(sys.argv) > 1 else 500, C=3,
                                         spread=sp, device=torch.device("cpu")))
