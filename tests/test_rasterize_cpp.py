"""The fused C++ CPU rasterizer against its pure-PyTorch twin: binning, images, alpha and
every gradient (float64 to ~1e-10, float32 to ~1e-5), gradcheck, thread-count invariance,
the renderer hook and the ways of switching the extension off."""

from __future__ import annotations

import logging

import pytest
import torch

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.geometry import se3_exp
from colmap_vggtgs.render import rasterize_cpp as rc
from colmap_vggtgs.render import render
from colmap_vggtgs.render.rasterize_torch import rasterize_torch, tile_intersections
from colmap_vggtgs.types import Gaussians

LEAVES = ("means2d", "conics", "features", "opacities", "background")


@pytest.fixture(scope="module")
def ext():
    """The compiled extension (built on first use); skips the test when it cannot build."""
    if not rc.cpu_extension_available():
        pytest.skip(f"C++ CPU rasterizer unavailable (build failed, no compiler/ninja, or "
                    f"{rc.ENV_VAR}=0)")
    return rc._load()


def rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-300))


def make_inputs(seed=0, C=2, N=240, W=53, H=29, dtype=torch.float64, scale=4.0, D=4):
    """Projected Gaussians that exercise every rule.

    Random means over (and beyond) the image but for its right 17 columns (no box reaches
    past x = 48: pixels and tiles without Gaussians) so that boxes straddle tiles and
    borders; radii ~3 sigma (not opacity-aware: the result depends on the tile size); the first 12
    culled (radius 0, and one with only one radius 0); an opaque stack of 10 Gaussians on
    one pixel centre (alpha clamped to 0.999 there, transmittance stop); a second stack with
    equal depths (ties keep the index order); a random background. (The special Gaussians
    need N >= 40.)
    """
    g = torch.Generator().manual_seed(seed)
    m = torch.rand(C, N, 2, generator=g, dtype=dtype) * torch.tensor([W - 13.0, H + 8.0],
                                                                     dtype=dtype) - 4
    L = torch.randn(C, N, 2, 2, generator=g, dtype=dtype) * 0.3 + torch.eye(2, dtype=dtype) * 0.6
    cov = L @ L.transpose(-1, -2) * scale + 0.3 * torch.eye(2, dtype=dtype)
    inv = torch.linalg.inv(cov)
    conics = torch.stack([inv[..., 0, 0], inv[..., 0, 1], inv[..., 1, 1]], -1)
    radii = torch.ceil(3 * torch.sqrt(torch.diagonal(cov, dim1=-2, dim2=-1))).int().clamp_max(10)
    op = torch.rand(C, N, generator=g, dtype=dtype) * 0.9 + 0.05
    depths = torch.rand(C, N, generator=g, dtype=dtype) + 1
    if N >= 40:
        radii[:, :12] = 0
        radii[:, 12, 1] = 0
        stack = slice(20, 30)
        m[:, stack] = torch.tensor([17.0, 11.0], dtype=dtype)  # exactly on a pixel centre
        op[:, stack] = 1.0
        op[:, 20] = 0.9995  # alpha clamped at the centre
        radii[:, stack] = 5
        depths[:, stack] = torch.linspace(0.5, 0.6, 10, dtype=dtype)
        ties = slice(30, 40)
        m[:, ties] = torch.tensor([6.3, 20.7], dtype=dtype)
        radii[:, ties] = 6
        depths[:, ties] = 0.7
    feats = torch.rand(C, N, D, generator=g, dtype=dtype)
    bg = torch.rand(C, D, generator=g, dtype=dtype)
    return dict(means2d=m, conics=conics, features=feats, opacities=op, background=bg,
                radii=radii, depths=depths, width=W, height=H)


def run(fn, inp, tile_size, dtype=None, **kw):
    """(image, alpha, grads by leaf name) of a random linear loss on image and alpha."""
    dtype = dtype or inp["features"].dtype
    leaves = {k: inp[k].detach().to(dtype).clone().requires_grad_() for k in LEAVES}
    img, alpha = fn(leaves["means2d"], leaves["conics"], leaves["features"], leaves["opacities"],
                    inp["radii"], inp["depths"].to(dtype), inp["width"], inp["height"],
                    leaves["background"], tile_size=tile_size, **kw)
    g = torch.Generator().manual_seed(99)
    w = torch.randn(img.shape, generator=g, dtype=torch.float64).to(dtype)
    wa = torch.randn(alpha.shape, generator=g, dtype=torch.float64).to(dtype)
    ((img * w).sum() + (alpha * wa).sum()).backward()
    return img.detach(), alpha.detach(), {k: v.grad for k, v in leaves.items()}


@pytest.mark.parametrize("tile_size", [4, 16, 5])
def test_binning_matches_tile_intersections(ext, tile_size):
    inp = make_inputs(seed=1)
    # torch.sort's order of odd keys: -0 == +0 (ties keep the index order), NaN last
    inp["depths"][:, 50:54] = torch.tensor([0.0, -0.0, float("nan"), 0.0], dtype=torch.float64)
    inp["depths"][:, 60] = float("nan")
    ref = tile_intersections(inp["means2d"], inp["radii"], inp["depths"], inp["width"],
                             inp["height"], tile_size)
    got = ext.bin(inp["means2d"].contiguous(), inp["radii"].int().contiguous(),
                  inp["depths"].contiguous(), inp["width"], inp["height"], tile_size)
    for r, o in zip(ref, got[:3]):
        assert torch.equal(r, o)
    # gauss_starts / slot_of: each pair has its own slot in its Gaussian's list.
    flat_ids, gauss_starts, slot_of = got[0], got[3], got[4]
    assert torch.equal(torch.sort(slot_of).values, torch.arange(flat_ids.numel()))
    owner = torch.searchsorted(gauss_starts, slot_of, right=True) - 1
    assert torch.equal(owner, flat_ids)


@pytest.mark.parametrize("seed,tile_size,D", [(0, 16, 4), (1, 4, 4), (2, 8, 5), (3, 5, 3),
                                              (4, 32, 2)])
def test_float64_matches_torch_twin(ext, seed, tile_size, D):
    inp = make_inputs(seed=seed, D=D)
    img, alpha, grads = run(rc.rasterize_cpp, inp, tile_size)
    ref_img, ref_alpha, ref_grads = run(rasterize_torch, inp, tile_size, max_elements=4096)
    # The scene exercises what it claims to.
    assert (ref_alpha > 1 - 2e-4).any()  # the transmittance stop
    assert (ref_alpha == 0).any()  # pixels no Gaussian reaches: background only
    assert (img - ref_img).abs().max() < 1e-12
    assert (alpha - ref_alpha).abs().max() < 1e-12
    for k in ("means2d", "conics", "features", "opacities"):
        assert rel_l2(grads[k], ref_grads[k]) < 1e-10, k
        assert (grads[k] - ref_grads[k]).abs().max() < 1e-9 * ref_grads[k].abs().max(), k
    assert (grads["means2d"][:, :12] == 0).all()  # culled Gaussians get no gradient
    # The background gradient includes the pixels of tiles no Gaussian touches, in both
    # backwards of rasterize_torch (the analytic one used to drop them) and in the extension.
    _, _, auto_grads = run(rasterize_torch, inp, tile_size, max_elements=4096,
                           analytic_backward=False)
    assert rel_l2(grads["background"], auto_grads["background"]) < 1e-10
    assert rel_l2(ref_grads["background"], auto_grads["background"]) < 1e-10
    assert rel_l2(grads["opacities"], auto_grads["opacities"]) < 1e-9


def test_clamped_alpha_gets_no_alpha_gradient(ext):
    """One Gaussian at a pixel centre with opacity 1: alpha is clamped to 0.999 there."""
    inp = make_inputs(seed=0, C=1, N=1)
    f64 = dict(dtype=torch.float64)
    inp.update(means2d=torch.tensor([[[3.0, 2.0]]], **f64),
               conics=torch.tensor([[[400.0, 0.0, 400.0]]], **f64),
               opacities=torch.ones(1, 1, **f64), radii=torch.ones(1, 1, 2, dtype=torch.int32),
               depths=torch.ones(1, 1, **f64))
    img, alpha, grads = run(rc.rasterize_cpp, inp, 4)
    assert alpha[0, 2, 3] == pytest.approx(0.999, abs=1e-15)
    assert alpha.sum() == pytest.approx(0.999, abs=1e-12)  # the neighbours are skipped
    for k in ("means2d", "conics", "opacities"):
        assert (grads[k] == 0).all(), k
    assert grads["features"].abs().sum() > 0


def test_float32_accuracy(ext):
    """float32 against the float64 twin (the reference), relative to each output's scale."""
    inp = make_inputs(seed=4)
    img, alpha, grads = run(rc.rasterize_cpp, inp, 16, dtype=torch.float32)
    ref_img, ref_alpha, ref_grads = run(rasterize_torch, inp, 16)
    assert (img.double() - ref_img).abs().max() < 1e-5
    assert (alpha.double() - ref_alpha).abs().max() < 1e-5
    for k in ("means2d", "conics", "features", "opacities"):
        assert rel_l2(grads[k].double(), ref_grads[k]) < 1e-5, k


def test_gradcheck_tiny(ext):
    inp = make_inputs(seed=5, C=1, N=6, W=9, H=7, scale=1.0)
    inp["opacities"] = inp["opacities"].clamp(0.2, 0.9)
    args = [inp[k].clone().requires_grad_() for k in LEAVES]

    def f(m, con, feat, op, bg):
        return rc.rasterize_cpp(m, con, feat, op, inp["radii"], inp["depths"], inp["width"],
                                inp["height"], bg, tile_size=4)

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_results_do_not_depend_on_threads(ext):
    inp = make_inputs(seed=6, N=600)
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = run(rc.rasterize_cpp, inp, 8)
        torch.set_num_threads(3)
        three = run(rc.rasterize_cpp, inp, 8)
    finally:
        torch.set_num_threads(n)
    assert torch.equal(one[0], three[0]) and torch.equal(one[1], three[1])
    for k in LEAVES:
        assert torch.equal(one[2][k], three[2][k]), k


def test_edge_cases(ext):
    # Every Gaussian culled: background and zero alpha, zero gradients except the background.
    inp = make_inputs(seed=7, N=20)
    inp["radii"] = torch.zeros_like(inp["radii"])
    img, alpha, grads = run(rc.rasterize_cpp, inp, 16)
    assert torch.equal(img, inp["background"][:, None, None].expand_as(img))
    assert (alpha == 0).all() and (grads["means2d"] == 0).all()
    assert grads["background"].abs().sum() > 0
    # No Gaussians at all, default background, broadcast opacities
    z = torch.zeros(1, 0, 2, dtype=torch.float64)
    img, alpha = rc.rasterize_cpp(z, torch.zeros(1, 0, 3, dtype=torch.float64),
                                  torch.zeros(1, 0, 3, dtype=torch.float64),
                                  torch.zeros(0, dtype=torch.float64),
                                  torch.zeros(1, 0, 2, dtype=torch.int32),
                                  torch.zeros(1, 0, dtype=torch.float64), 5, 3)
    assert img.shape == (1, 3, 5, 3) and (img == 0).all() and (alpha == 0).all()
    inp = make_inputs(seed=8, C=1)
    op = inp["opacities"][0].clone().requires_grad_()
    img, _ = rc.rasterize_cpp(inp["means2d"], inp["conics"], inp["features"], op, inp["radii"],
                              inp["depths"], inp["width"], inp["height"])
    img.sum().backward()
    assert op.grad.shape == op.shape and op.grad.abs().sum() > 0
    shape_msg = r"conics must have shape \(1, 240, 3\), got \(1, 240, 2\)"
    with pytest.raises(ValueError, match=shape_msg):
        rc.rasterize_cpp(inp["means2d"], inp["conics"][..., :2], inp["features"],
                         inp["opacities"], inp["radii"], inp["depths"], 53, 29)
    with pytest.raises(ValueError, match="float64"):
        rc.rasterize_cpp(inp["means2d"].float(), inp["conics"], inp["features"],
                         inp["opacities"], inp["radii"], inp["depths"], 53, 29)


def _gaussians(N=300, seed=3, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(N, 3, generator=g, dtype=dtype) * torch.tensor([1.2, 0.9, 0.6], dtype=dtype)
    means[:, 2] += 3.0
    return Gaussians(means=means, quats=torch.randn(N, 4, generator=g, dtype=dtype),
                     log_scales=torch.randn(N, 3, generator=g, dtype=dtype) * 0.3 - 2.3,
                     opacity_logits=torch.randn(N, generator=g, dtype=dtype),
                     sh_dc=torch.randn(N, 3, generator=g, dtype=dtype),
                     sh_rest=torch.zeros(N, 0, 3, dtype=dtype))


def test_render_uses_the_extension_and_matches_torch_ops(ext, monkeypatch):
    cam = Camera(40, 30, 34.0, 33.0, 19.6, 14.8, k1=-0.2, k2=0.05)
    calib = torch.tensor(cam.params(), dtype=torch.float64)
    T = se3_exp(torch.tensor([[0.0] * 6, [0.04, 0.0, 0.0, 0.0, 0.03, 0.0]], dtype=torch.float64))
    calls = []
    real = rc.rasterize_cpp
    monkeypatch.setattr(rc, "rasterize_cpp", lambda *a, **k: calls.append(1) or real(*a, **k))
    outs = {}
    for backend in ("torch", "torch-ops"):
        gs = _gaussians()
        gs.means.requires_grad_()
        gs.opacity_logits.requires_grad_()
        out = render(gs, T, calib, cam.width, cam.height, backend=backend,
                     background=torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64))
        (out.rgb.sum() + out.alpha.sum()).backward()
        outs[backend] = (out.rgb.detach(), out.alpha.detach(), gs.means.grad,
                         gs.opacity_logits.grad)
    assert len(calls) == 1  # "torch" went through the extension, "torch-ops" did not
    assert outs["torch"][1].mean() > 0.2
    # tile sizes differ (16 and 4) but radii are opacity-aware: the same image
    for a, b in zip(outs["torch"], outs["torch-ops"]):
        assert (a - b).abs().max() < 1e-10 * max(1.0, float(b.abs().max()))


def test_env_var_disables_the_extension(monkeypatch):
    monkeypatch.setenv(rc.ENV_VAR, "0")
    assert not rc.cpu_extension_available()
    monkeypatch.setattr(rc, "rasterize_cpp", lambda *a, **k: pytest.fail("extension used"))
    cam = Camera(16, 12, 14.0, 14.0, 7.5, 5.5)
    out = render(_gaussians(N=40), torch.eye(4, dtype=torch.float64)[None], torch.tensor(
        cam.params(), dtype=torch.float64), cam.width, cam.height, backend="torch")
    assert out.rgb.shape == (1, 12, 16, 3)


def test_build_failure_warns_once_and_falls_back(monkeypatch, caplog):
    from torch.utils import cpp_extension

    def broken(*args, **kwargs):
        raise RuntimeError("Ninja is required to load C++ extensions")

    monkeypatch.delenv(rc.ENV_VAR, raising=False)
    monkeypatch.setattr(rc, "_state", {"tried": False, "ext": None})
    monkeypatch.setattr(cpp_extension, "load", broken)
    with caplog.at_level(logging.WARNING, logger=rc.__name__):
        assert not rc.cpu_extension_available()
        assert not rc.cpu_extension_available()
    warnings = [r for r in caplog.records if r.name == rc.__name__]
    assert len(warnings) == 1 and "Ninja is required" in warnings[0].getMessage()
    with pytest.raises(RuntimeError, match="could not be built"):
        inp = make_inputs(N=4)
        rc.rasterize_cpp(inp["means2d"], inp["conics"], inp["features"], inp["opacities"],
                         inp["radii"], inp["depths"], 53, 29)
