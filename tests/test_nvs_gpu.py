"""The CUDA paths of ``colmap-vggtgs nvs`` against the CPU path (skipped without CUDA).

* gsplat.rasterization renders what this package's renderer renders (same Gaussians, pinhole
  camera): the +0.5 pixel shift of gsplat's K is right;
* 300 iterations of the 3DGS recipe with gsplat on CUDA reach the CPU path's held-out PSNR
  within 1 dB (densification draws different random numbers on the two devices);
* the --ply refinement runs on CUDA (gsplat rasterizer, fused projection) as on the CPU.
"""

from __future__ import annotations

import pytest
import torch

from colmap_vggtgs.splat.trainer import SplatTrainSettings, evaluate_splats, gaussians_from_points, train_splats

from test_nvs import SHORT, W, H, _scene  # noqa: F401  (the same synthetic scene)

pytestmark = pytest.mark.gpu


@pytest.fixture(scope="module")
def scene():
    return _scene()


def test_gsplat_renders_like_the_project_renderer(scene):
    _, train, test, pts, cols = scene
    trained = train_splats(train, gaussians_from_points(pts, cols), SplatTrainSettings(iters=150, **SHORT), "cpu")
    a = evaluate_splats(trained.gaussians, trained.sh_degree, test, "cuda", renderer="gsplat")
    b = evaluate_splats(trained.gaussians, trained.sh_degree, test, "cuda", renderer="project")
    c = evaluate_splats(trained.gaussians, trained.sh_degree, test, "cpu", renderer="project")
    for x, y in ((a, b), (b, c)):
        assert abs(x.psnr - y.psnr) < 0.1, (x.psnr, y.psnr)
        assert abs(x.ssim - y.ssim) < 0.005, (x.ssim, y.ssim)


def test_gsplat_training_matches_the_cpu_path(scene):
    _, train, test, pts, cols = scene
    s = SplatTrainSettings(iters=300, **SHORT)
    gpu = train_splats(train, gaussians_from_points(pts, cols), s, "cuda")
    cpu = train_splats(train, gaussians_from_points(pts, cols), s, "cpu")
    assert gpu.renderer == "gsplat" and cpu.renderer == "project"
    eg = evaluate_splats(gpu.gaussians, gpu.sh_degree, test, "cuda")
    ec = evaluate_splats(cpu.gaussians, cpu.sh_degree, test, "cpu")
    assert eg.psnr > 19.0 and ec.psnr > 19.0, (eg.psnr, ec.psnr)
    assert abs(eg.psnr - ec.psnr) < 1.0, (eg.psnr, ec.psnr)
    assert abs(eg.ssim - ec.ssim) < 0.03, (eg.ssim, ec.ssim)


def test_refinement_on_cuda_matches_cpu():
    from colmap_vggtgs.splat.dataset import SplatView
    from colmap_vggtgs.splat.refine import RefineSettings, refine_map
    from colmap_vggtgs.synthetic import default_camera

    cam = default_camera(W, H)
    _, train, test, pts, cols = _scene(cam)
    wrong = cam.replace(fx=cam.fx * 1.04, fy=cam.fy * 1.04)
    dark = [SplatView(v.name, v.image * 0.5, v.cam_from_world, wrong) for v in train]
    fit = train_splats(dark, gaussians_from_points(pts, cols * 0.5), SplatTrainSettings(iters=80, **SHORT), "cpu")
    settings = RefineSettings(iters=300, geometry_start=20, lr_focal=5e-3, lr_pp=0.05, lr_dist=2e-3, sh_degree=1,
                              densify=False, seed=0)
    res = {dev: refine_map(fit.gaussians, train, test, wrong, settings, dev) for dev in ("cuda", "cpu")}
    assert abs(res["cuda"].before.psnr - res["cpu"].before.psnr) < 0.1
    assert res["cuda"].after.psnr > res["cuda"].before.psnr + 3.0
    assert abs(res["cuda"].after.psnr - res["cpu"].after.psnr) < 1.0, (res["cuda"].after.psnr, res["cpu"].after.psnr)
    assert abs(res["cuda"].camera_after.fx - res["cpu"].camera_after.fx) < 0.01 * cam.fx
