"""OPENCV projection of Gaussians, FoV culling and the optimisation parameterisation."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from colmap_vggtgs.camera import Camera, max_radius2
from colmap_vggtgs.geometry import se3_exp
from colmap_vggtgs.render.parameterization import CalibrationParameters, PoseParameters
from colmap_vggtgs.render.projection import project_reference, quat_scale_to_covar6

CAM = Camera(160, 120, 130.0, 125.0, 80.3, 58.7, k1=-0.25, k2=0.08, k3=0.01, p1=0.001, p2=-0.0005)


def _random_pose(rng):
    w = rng.normal(size=3) * 0.2
    t = rng.normal(size=3) * 0.3
    return se3_exp(torch.tensor(np.concatenate([t, w]))).numpy()


def test_centres_match_cv2_project_points():
    rng = np.random.default_rng(1)
    N = 300
    pts = np.stack([rng.uniform(-1.5, 1.5, N), rng.uniform(-1.0, 1.0, N), rng.uniform(2.0, 6.0, N)], 1)
    T = _random_pose(rng)
    world = (pts - T[:3, 3]) @ T[:3, :3]  # so that R x + t = pts
    covs = quat_scale_to_covar6(torch.randn(N, 4, dtype=torch.float64),
                                torch.full((N, 3), -4.0, dtype=torch.float64))
    proj = project_reference(torch.tensor(world), covs, torch.tensor(T)[None],
                             torch.tensor(CAM.params()), CAM.width, CAM.height, far=100.0)
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv_cv, _ = cv2.projectPoints(world.reshape(-1, 1, 3), rvec, T[:3, 3], CAM.K(), CAM.opencv_dist())
    uv_cv = uv_cv.reshape(-1, 2)
    vis = proj.visible[0].numpy()
    assert vis.sum() > 100
    np.testing.assert_allclose(proj.means2d[0].numpy()[vis], uv_cv[vis], atol=1e-6)
    np.testing.assert_allclose(proj.depths[0].numpy()[vis], pts[vis, 2], atol=1e-9)


def test_covariance_matches_finite_difference_of_projection():
    """Sigma2d = J Sigma_c J^T with J the derivative of the distorted pixel map."""
    rng = np.random.default_rng(2)
    p = np.array([0.4, -0.3, 2.0])
    params = torch.tensor(CAM.params())
    from colmap_vggtgs.camera import project_points

    def f(x):
        return project_points(torch.tensor(x)[None], params, 32.0)[0][0].numpy()

    J = np.zeros((2, 3))
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        J[:, i] = (f(p + e) - f(p - e)) / (2 * h)
    A = rng.normal(size=(3, 3)) * 0.05
    S = A @ A.T + 1e-4 * np.eye(3)
    cov6 = torch.tensor([[S[0, 0], S[0, 1], S[0, 2], S[1, 1], S[1, 2], S[2, 2]]])
    proj = project_reference(torch.tensor(p)[None], cov6, torch.eye(4, dtype=torch.float64)[None],
                             params, CAM.width, CAM.height, eps2d=0.0)
    S2 = J @ S @ J.T
    Sinv = np.linalg.inv(S2)
    np.testing.assert_allclose(proj.conics[0, 0].numpy(), [Sinv[0, 0], Sinv[0, 1], Sinv[1, 1]],
                               rtol=1e-5)
    # 0.3 px^2 blur and 3-sigma-ish radii
    proj = project_reference(torch.tensor(p)[None], cov6, torch.eye(4, dtype=torch.float64)[None],
                             params, CAM.width, CAM.height)
    S2b = S2 + 0.3 * np.eye(2)
    r = proj.radii[0, 0].numpy()
    np.testing.assert_array_equal(r, np.ceil(3.33 * np.sqrt(np.diag(S2b))).astype(int))


def test_fov_culling_never_folds_back():
    # Strong barrel distortion: r d(r) peaks and turns back at r^2 ~ 0.33.
    cam = Camera(200, 200, 100.0, 100.0, 99.5, 99.5, k1=-1.0, k2=0.0, k3=0.0)
    r2m = cam.max_radius2()
    assert r2m == pytest.approx(0.98 / 3.0, rel=1e-6)
    # Far off axis (u = 1.1 -> r2 = 1.21): the polynomial folds it back into the image.
    u = np.array([0.2, 0.5, 1.1, 1.05])
    pts = np.stack([u * 3.0, np.zeros_like(u), np.full_like(u, 3.0)], 1)
    from colmap_vggtgs.camera import distort_normalized

    ud, _ = distort_normalized(torch.tensor(u), torch.zeros(4, dtype=torch.float64), -1.0, 0, 0, 0, 0)
    folded_px = 100.0 * ud.numpy() + 99.5
    assert ((0 <= folded_px) & (folded_px < 200)).all()  # without culling all would land inside
    covs = quat_scale_to_covar6(torch.tensor([[1.0, 0, 0, 0]] * 4, dtype=torch.float64),
                                torch.full((4, 3), -5.0, dtype=torch.float64))
    proj = project_reference(torch.tensor(pts), covs, torch.eye(4, dtype=torch.float64)[None],
                             torch.tensor(cam.params()), cam.width, cam.height)
    vis = proj.visible[0].tolist()
    assert vis == [True, True, False, False]
    assert (u[:2] ** 2 < r2m).all() and (u[2:] ** 2 > r2m).all()
    assert proj.radii[0, 2:].abs().sum() == 0
    assert proj.means2d[0, 2:].abs().sum() == 0


def test_points_behind_or_outside_are_culled():
    pts = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 0.001], [50.0, 0.0, 1.0], [0.1, 0.1, 3.0]],
                       dtype=torch.float64)
    covs = quat_scale_to_covar6(torch.tensor([[1.0, 0, 0, 0]] * 4, dtype=torch.float64),
                                torch.full((4, 3), -4.0, dtype=torch.float64))
    cam = CAM.pinhole()
    proj = project_reference(pts, covs, torch.eye(4, dtype=torch.float64)[None],
                             torch.tensor(cam.params()), cam.width, cam.height)
    assert proj.visible[0].tolist() == [False, False, False, True]


def test_calibration_parameters_round_trip_and_bounds():
    cp = CalibrationParameters(CAM, dtype=torch.float64)
    np.testing.assert_allclose(cp().detach().numpy(), CAM.params(), rtol=1e-12, atol=1e-15)
    cam2 = cp.to_camera(CAM.width, CAM.height)
    np.testing.assert_allclose(cam2.params(), CAM.params(), rtol=1e-12, atol=1e-15)
    with torch.no_grad():
        cp.rho_k.fill_(50.0)
        cp.rho_p.fill_(-50.0)
    v = cp().detach()
    assert torch.all(v[4:7] <= 2.0) and torch.all(v[7:] >= -0.05)
    # Bounded chain rule: dL/drho = dL/dk * s (1 - tanh^2 rho)
    cp = CalibrationParameters(CAM, dtype=torch.float64)
    w = torch.arange(1.0, 10.0, dtype=torch.float64)
    (cp() * w).sum().backward()
    rk = cp.rho_k.detach()
    np.testing.assert_allclose(cp.rho_k.grad.numpy(), (w[4:7] * 2.0 * (1 - torch.tanh(rk) ** 2)).numpy(),
                               rtol=1e-12)
    np.testing.assert_allclose(cp.log_f.grad.numpy(), (w[:2] * torch.tensor([CAM.fx, CAM.fy])).numpy(),
                               rtol=1e-12)
    groups = cp.param_groups(1e-3, 1e-2, 1e-4)
    assert [g["name"] for g in groups] == ["log_f", "pp", "rho_k", "rho_p"]
    frozen = CalibrationParameters(CAM, optimize_intrinsics=False, optimize_k3=False)
    assert [g["name"] for g in frozen.param_groups(1, 1, 1)] == ["rho_k", "rho_p"]
    (frozen()[6] * 1.0).backward()
    assert frozen.rho_k.grad is None or frozen.rho_k.grad[2] == 0


def test_pose_parameters_left_increment_and_fixed_first():
    rng = np.random.default_rng(3)
    T0 = torch.tensor(np.stack([_random_pose(rng) for _ in range(3)]))
    pp = PoseParameters(T0)
    xi = torch.tensor(rng.normal(size=(3, 6)) * 0.1)
    with torch.no_grad():
        pp.xi.copy_(xi)
    T = pp()
    assert torch.equal(T[0], T0[0])
    torch.testing.assert_close(T[1], se3_exp(xi[1]) @ T0[1], rtol=0, atol=1e-12)
    T.sum().backward()
    assert torch.all(pp.xi.grad[0] == 0) and pp.xi.grad[1:].abs().sum() > 0
    pp.bake()
    assert torch.all(pp.xi == 0)
    torch.testing.assert_close(pp()[1], (se3_exp(xi[1]) @ T0[1]), rtol=0, atol=1e-9)
    R = pp.T0[1, :3, :3]
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=R.dtype), rtol=0, atol=1e-12)


def test_max_radius2_is_monotonic_limit():
    for k in [(-0.25, 0.08, 0.0), (-0.4, 0.1, -0.01), (0.1, 0.0, 0.0)]:
        r2 = max_radius2(*k)
        s = np.linspace(0, r2, 200)
        deriv = 1 + 3 * k[0] * s + 5 * k[1] * s ** 2 + 7 * k[2] * s ** 3
        assert (deriv > 0).all()
    assert math.isclose(max_radius2(0.0, 0.0, 0.0), 32.0)
