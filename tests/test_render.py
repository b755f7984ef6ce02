"""Renderer on the CPU: reference projection gradients, analytic Jacobians, rasterizer."""

from __future__ import annotations

import pytest
import torch

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.geometry import se3_exp
from colmap_vggtgs.render import render
from colmap_vggtgs.render.analytic import project_analytic
from colmap_vggtgs.render.parameterization import CalibrationParameters, PoseParameters
from colmap_vggtgs.render.projection import project_reference, quat_scale_to_covar6
from colmap_vggtgs.render.rasterize_torch import rasterize_torch
from colmap_vggtgs.types import Gaussians

CAM = Camera(64, 48, 52.0, 50.0, 31.7, 23.2, k1=-0.25, k2=0.08, k3=0.02, p1=0.001, p2=-0.0005)


def rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-300))


def make_scene(N=200, C=3, dtype=torch.float64, seed=0, spread=1.0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(N, 3, generator=g, dtype=dtype) * torch.tensor([1.2, 0.9, 0.6], dtype=dtype) * spread
    means[:, 2] += 3.0
    quats = torch.randn(N, 4, generator=g, dtype=dtype)
    log_scales = torch.randn(N, 3, generator=g, dtype=dtype) * 0.3 - 2.5
    xi = torch.randn(C, 6, generator=g, dtype=dtype) * 0.05
    xi[0] = 0
    T = se3_exp(xi)
    return means, quats, log_scales, T


def brute_force(m2d, con, feats, op, radii, depths, W, H, bg):
    """Per-pixel sequential front-to-back compositor (gsplat's rules), differentiable."""
    C, N, D = feats.shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=feats.dtype), torch.arange(W, dtype=feats.dtype),
                            indexing="ij")
    outs, alphas = [], []
    for c in range(C):
        order = torch.sort(depths[c].detach(), stable=True).indices
        Tr = torch.ones(H, W, dtype=feats.dtype)
        acc = torch.zeros(H, W, D, dtype=feats.dtype)
        done = torch.zeros(H, W, dtype=torch.bool)
        for n in order.tolist():
            if not bool((radii[c, n] > 0).all()):
                continue
            dx = m2d[c, n, 0] - xs
            dy = m2d[c, n, 1] - ys
            a, b, cc = con[c, n]
            sig = 0.5 * (a * dx * dx + cc * dy * dy) + b * dx * dy
            al = torch.clamp_max(op[c, n] * torch.exp(-sig), 0.999)
            ok = (sig >= 0) & (al >= 1 / 255) & ~done
            nt = Tr * (1 - al)
            stop = ok & (nt <= 1e-4)
            done = done | stop
            ok = ok & ~stop
            acc = acc + torch.where(ok[..., None], (al * Tr)[..., None] * feats[c, n], 0.0)
            Tr = torch.where(ok, nt, Tr)
        outs.append(acc + Tr[..., None] * bg[c])
        alphas.append(1 - Tr)
    return torch.stack(outs), torch.stack(alphas)


def test_reference_projection_gradcheck():
    means, quats, log_scales, T = make_scene(N=6, C=2, spread=0.5)
    covs = quat_scale_to_covar6(quats, log_scales).detach()
    calib = torch.tensor(CAM.params())
    proj = project_reference(means, covs, T, calib, CAM.width, CAM.height)
    assert proj.visible.all()

    def f(m, cv, V, k):
        p = project_reference(m, cv, V, k, CAM.width, CAM.height, r2_max=torch.full((2,), 32.0,
                                                                                    dtype=torch.float64))
        return p.means2d, p.conics, p.depths

    inputs = [t.clone().requires_grad_() for t in (means, covs, T, calib)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("seed", [0, 1])
def test_analytic_jacobians_match_autograd(seed):
    """Hand-derived backward (means, quats/scales via covariance, pose xi, bounded calib)."""
    N, C = 300, 4
    means, quats, log_scales, T = make_scene(N=N, C=C, seed=seed, spread=1.6)
    cam = CAM.replace(k1=-0.3 + 0.1 * seed, k2=0.05, k3=-0.01, p1=0.002, p2=-0.001)
    g = torch.Generator().manual_seed(100 + seed)
    w_m2d = torch.randn(C, N, 2, generator=g, dtype=torch.float64)
    w_con = torch.randn(C, N, 3, generator=g, dtype=torch.float64)
    w_dep = torch.randn(C, N, generator=g, dtype=torch.float64)
    grads = {}
    for impl in ("reference", "analytic"):
        m = means.clone().requires_grad_()
        q = quats.clone().requires_grad_()
        s = log_scales.clone().requires_grad_()
        cp = CalibrationParameters(cam, dtype=torch.float64)
        pp = PoseParameters(T)
        with torch.no_grad():
            pp.xi.copy_(torch.randn(C, 6, generator=torch.Generator().manual_seed(7), dtype=torch.float64) * 0.02)
        fn = project_reference if impl == "reference" else project_analytic
        proj = fn(m, quat_scale_to_covar6(q, s), pp(), cp(), cam.width, cam.height)
        loss = (proj.means2d * w_m2d).sum() + (proj.conics * w_con * 50).sum() + (proj.depths * w_dep).sum()
        loss.backward()
        grads[impl] = dict(means=m.grad, quats=q.grad, log_scales=s.grad, xi=pp.xi.grad,
                           log_f=cp.log_f.grad, pp=cp.pp.grad, rho_k=cp.rho_k.grad, rho_p=cp.rho_p.grad)
        grads[impl + "_vis"] = proj.visible
    vis = grads["reference_vis"]
    assert torch.equal(vis, grads["analytic_vis"])
    assert 0.2 < vis.double().mean() < 0.98  # some culling happens (FoV and image bounds)
    for k, ref in grads["reference"].items():
        err = rel_l2(grads["analytic"][k], ref)
        assert err < 1e-9, f"{k}: relative L2 {err:.3e}"


def test_rasterizer_matches_brute_force_and_gradients():
    N = 200
    means, quats, log_scales, T = make_scene(N=N, C=2, seed=3)
    cam = CAM
    covs = quat_scale_to_covar6(quats, log_scales + 0.8)
    g = torch.Generator().manual_seed(5)
    op = torch.rand(N, generator=g, dtype=torch.float64) ** 0.3 * 0.999
    proj = project_reference(means, covs, T, torch.tensor(cam.params()), cam.width, cam.height,
                             opacities=op)
    feats = torch.rand(2, N, 4, generator=g, dtype=torch.float64)
    bg = torch.rand(2, 4, generator=g, dtype=torch.float64)
    leaves = [t.detach().clone().requires_grad_() for t in (proj.means2d, proj.conics, feats,
                                                           op[None].expand(2, -1))]
    w = torch.randn(2, cam.height, cam.width, 4, generator=g, dtype=torch.float64)
    results = []
    for fn in ("brute", (4, True), (16, True), (16, False)):
        for t in leaves:
            t.grad = None
        args = (leaves[0], leaves[1], leaves[2], leaves[3], proj.radii, proj.depths, cam.width, cam.height, bg)
        if fn == "brute":
            img, alpha = brute_force(*args)
        else:  # analytic backward and the autograd twin, small chunks
            img, alpha = rasterize_torch(*args, tile_size=fn[0], max_elements=4096, analytic_backward=fn[1])
        ((img * w).sum() + (alpha * w[..., 0]).sum()).backward()
        results.append((img.detach(), alpha.detach(), [t.grad.clone() for t in leaves]))
    ref_img, ref_alpha, ref_grads = results[0]
    assert ref_alpha.mean() > 0.5
    assert (ref_alpha > 1 - 2e-4).any()  # some pixels hit the transmittance floor
    for img, alpha, grads in results[1:]:
        assert (img - ref_img).abs().max() < 1e-10
        assert (alpha - ref_alpha).abs().max() < 1e-10
        for gr, gref in zip(grads, ref_grads):
            assert rel_l2(gr, gref) < 1e-9


def _scene_gaussians(N=400, dtype=torch.float32, sh_rest=3):
    means, quats, log_scales, _ = make_scene(N=N, C=1, dtype=torch.float64, seed=11, spread=1.8)
    g = torch.Generator().manual_seed(12)
    return Gaussians(
        means=means.to(dtype).requires_grad_(), quats=quats.to(dtype).requires_grad_(),
        log_scales=(log_scales + 0.3).to(dtype).requires_grad_(),
        opacity_logits=torch.randn(N, generator=g).to(dtype).requires_grad_(),
        sh_dc=torch.randn(N, 3, generator=g).to(dtype).requires_grad_(),
        sh_rest=(0.1 * torch.randn(N, sh_rest, 3, generator=g)).to(dtype).requires_grad_())


@pytest.mark.parametrize("projection", ["reference", "analytic"])
def test_gradients_reach_every_parameter(projection):
    gs = _scene_gaussians()
    cp = CalibrationParameters(CAM)
    T = se3_exp(torch.tensor([[0.0] * 6, [0.05, 0.0, 0.0, 0.0, 0.03, 0.0], [0.0, 0.04, 0.0, 0.02, 0.0, 0.0]]))
    pp = PoseParameters(T.float())
    target = torch.rand(3, CAM.height, CAM.width, 3, generator=torch.Generator().manual_seed(1))
    out = render(gs, pp(), cp(), CAM.width, CAM.height, sh_degree=1, projection=projection,
                 background=torch.tensor([0.1, 0.2, 0.3]))
    assert out.rgb.shape == (3, CAM.height, CAM.width, 3)
    assert out.depth.shape == out.alpha.shape == (3, CAM.height, CAM.width)
    assert out.radii.dtype == torch.int32 and out.radii.shape == (3, 400, 2)
    assert out.visible.shape == (3, 400) and out.visible.any()
    covered = out.alpha > 0.5
    assert covered.float().mean() > 0.3
    assert ((out.depth[covered] > 0.5) & (out.depth[covered] < 10)).all()
    loss = (out.rgb - target).abs().mean() + 0.1 * out.depth.mean() + out.alpha.mean()
    loss.backward()
    assert out.means2d.grad is not None and out.means2d.grad.abs().sum() > 0
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest"):
        gr = getattr(gs, name).grad
        assert gr is not None and torch.isfinite(gr).all() and gr.abs().sum() > 0, name
    calib = cp()
    calib.retain_grad()
    out = render(gs, pp(), calib, CAM.width, CAM.height, sh_degree=1, projection=projection)
    (out.rgb - target).abs().mean().backward()
    assert torch.all(calib.grad.abs() > 0), calib.grad
    assert torch.all(pp.xi.grad[0] == 0) and torch.all(pp.xi.grad[1:].abs().sum(-1) > 0)
    assert torch.isfinite(cp.rho_k.grad).all() and torch.all(cp.rho_k.grad.abs() > 0)


def test_render_backgrounds_and_empty_views():
    gs = _scene_gaussians(N=50)
    T = torch.eye(4)[None].repeat(2, 1, 1)
    T[1, 2, 3] = -20.0  # everything behind the second camera
    bg = torch.tensor([0.2, 0.4, 0.6])
    out = render(gs, T, torch.tensor(CAM.params(), dtype=torch.float32), CAM.width, CAM.height,
                 background=bg)
    assert not out.visible[1].any()
    assert torch.allclose(out.rgb[1], bg.expand_as(out.rgb[1]))
    assert out.alpha[1].abs().max() == 0 and out.depth[1].abs().max() == 0


def _triton_interpreter_errors(fp64: bool) -> dict:
    """Run in a subprocess with TRITON_INTERPRET=1 (Triton decides at import time)."""
    from colmap_vggtgs.render import triton_projection as tp

    tp.COMPUTE_FLOAT64 = fp64
    if not tp.triton_enabled():
        return {"skip": "Triton interpreter unavailable"}
    N, C = 150, 3
    means, quats, log_scales, T = make_scene(N=N, C=C, seed=4, spread=1.6)
    g = torch.Generator().manual_seed(9)
    op = torch.rand(N, generator=g, dtype=torch.float64)
    w = [torch.randn(C, N, 2, generator=g, dtype=torch.float64),
         torch.randn(C, N, 3, generator=g, dtype=torch.float64) * 50,
         torch.randn(C, N, generator=g, dtype=torch.float64)]
    res = {}
    for impl, dt in (("reference", torch.float64), ("triton64", torch.float64), ("triton32", torch.float32)):
        m = means.detach().clone().to(dt).requires_grad_()
        q = quats.detach().clone().to(dt).requires_grad_()
        s = log_scales.detach().clone().to(dt).requires_grad_()
        cp = CalibrationParameters(CAM, dtype=dt)
        pp = PoseParameters(T.to(dt))
        with torch.no_grad():
            pp.xi.copy_(torch.randn(C, 6, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 0.02)
        fn = project_reference if impl == "reference" else tp.project_triton
        proj = fn(m, quat_scale_to_covar6(q, s), pp(), cp(), CAM.width, CAM.height, opacities=op.to(dt))
        if tp._BROKEN is not None:
            return {"broken": tp._BROKEN}
        loss = sum((o * wi.to(dt)).sum() for o, wi in zip((proj.means2d, proj.conics, proj.depths), w))
        loss.backward()
        res[impl] = dict(m2d=proj.means2d.detach(), conics=proj.conics.detach(), radii=proj.radii,
                         means=m.grad, quats=q.grad, log_scales=s.grad, xi=pp.xi.grad,
                         calib=torch.cat([cp.log_f.grad, cp.pp.grad, cp.rho_k.grad, cp.rho_p.grad]))
    ref = res["reference"]
    out = {"visible": float((ref["radii"] > 0).all(-1).double().mean()),
           "radii_equal": bool(torch.equal(res["triton64"]["radii"], ref["radii"])
                               and torch.equal(res["triton32"]["radii"], ref["radii"]))}
    for impl in ("triton64", "triton32"):
        out[impl] = {k: rel_l2(res[impl][k].double(), v) for k, v in ref.items() if k != "radii"}
    return out


@pytest.mark.parametrize("fp64", [True, False])
def test_triton_kernel_under_interpreter(fp64):
    """The fused kernel's own code, run by Triton's CPU interpreter, against the reference."""
    import json
    import os
    import subprocess
    import sys

    pytest.importorskip("triton")
    env = dict(os.environ, TRITON_INTERPRET="1")
    proc = subprocess.run([sys.executable, __file__, "triton-interpreter", str(int(fp64))], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if "skip" in out:
        pytest.skip(out["skip"])
    assert "broken" not in out, out
    assert 0.2 < out["visible"] < 0.98
    assert out["radii_equal"]
    for k, err in out["triton64"].items():
        assert err < 1e-12, (k, err)
    # float32 tensors: float64 registers (default) or plain float32 arithmetic
    tol = 4.1e-7 if fp64 else 2e-5
    for k in ("m2d", "conics", "means", "log_scales", "calib"):
        assert out["triton32"][k] < tol, (k, out["triton32"][k])


def test_triton_flag_and_fallback(monkeypatch):
    """COLMAP_VGGTGS_TRITON=0 disables the kernel; a failing kernel falls back to the analytic twin."""
    from colmap_vggtgs.render import triton_projection as tp

    monkeypatch.setenv("COLMAP_VGGTGS_TRITON", "0")
    assert not tp.triton_enabled()
    monkeypatch.setenv("COLMAP_VGGTGS_TRITON", "1")
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    monkeypatch.setattr(tp, "_BROKEN", None)
    if not tp.HAVE_TRITON:
        pytest.skip("triton not installed")

    def boom(*a, **k):
        raise RuntimeError("simulated build failure")

    monkeypatch.setattr(tp.TritonProjectGaussians, "apply", boom)
    means, quats, log_scales, T = make_scene(N=20, C=2)
    covs = quat_scale_to_covar6(quats, log_scales)
    calib = torch.tensor(CAM.params())
    out = tp.project_triton(means, covs, T, calib, CAM.width, CAM.height)
    ref = project_reference(means, covs, T, calib, CAM.width, CAM.height)
    assert tp._BROKEN and "simulated" in tp._BROKEN
    assert not tp.triton_enabled()
    torch.testing.assert_close(out.means2d, ref.means2d, rtol=0, atol=1e-12)


def test_triton_backward_failure_falls_back(monkeypatch):
    """A backward kernel that fails to build is replaced by the analytic torch backward."""
    from colmap_vggtgs.render import triton_projection as tp

    if not tp.HAVE_TRITON:
        pytest.skip("triton not installed")
    monkeypatch.setattr(tp, "_BROKEN", None)

    class Boom:
        def __getitem__(self, grid):
            def launch(*a, **k):
                raise RuntimeError("simulated backward build failure")
            return launch

    monkeypatch.setattr(tp, "_proj_bwd_kernel", Boom())
    monkeypatch.setattr(tp, "_proj_fwd_kernel", Boom())
    means, quats, log_scales, T = make_scene(N=30, C=2)
    covs = quat_scale_to_covar6(quats, log_scales)
    calib = torch.tensor(CAM.params())
    r2 = torch.full((2,), 32.0, dtype=torch.float64)
    # forward of the Function itself with a stub kernel is not runnable; call backward directly
    ctx = type("Ctx", (), {})()
    ctx.saved_tensors = (means, covs, T, calib[None].expand(2, 9).contiguous(), r2, torch.zeros(1, dtype=torch.float64))
    ctx.cfg = (CAM.width, CAM.height, 0.01, 1e4, 0.3, False, 128)
    g = torch.Generator().manual_seed(0)
    gm2d = torch.randn(2, 30, 2, generator=g, dtype=torch.float64)
    grads = tp.TritonProjectGaussians.backward(ctx, gm2d, None, None, None)
    assert tp._BROKEN and "simulated" in tp._BROKEN
    m = means.clone().requires_grad_()
    proj = project_reference(m, covs, T, calib, CAM.width, CAM.height, r2_max=r2)
    (proj.means2d * gm2d).sum().backward()
    assert rel_l2(grads[0], m.grad) < 1e-10


if __name__ == "__main__":
    import json
    import sys

    if sys.argv[1] == "triton-interpreter":
        print(json.dumps(_triton_interpreter_errors(bool(int(sys.argv[2])))))
