"""Lie groups, Sim(3) and Umeyama against independent computations."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from colmap_vggtgs.geometry import (Sim3, quat_wxyz_to_rotmat, rotmat_to_quat_wxyz, se3_exp, se3_inverse,
                                    so3_exp, so3_log, umeyama)


def test_so3_exp_matches_scipy_and_log_inverts():
    w = torch.randn(50, 3, dtype=torch.float64)
    w = w / w.norm(dim=1, keepdim=True) * torch.linspace(0.0, 3.1, 50, dtype=torch.float64)[:, None]
    R = so3_exp(w).numpy()
    R_ref = Rotation.from_rotvec(w.numpy()).as_matrix()
    assert np.abs(R - R_ref).max() < 1e-12
    assert (so3_log(torch.as_tensor(R)) - w).abs().max() < 1e-9


def test_so3_small_angles_and_pi():
    w = torch.tensor([[1e-9, -2e-9, 0.0], [np.pi - 1e-7, 0.0, 0.0]], dtype=torch.float64)
    R = so3_exp(w)
    assert torch.allclose(so3_log(R), w, atol=1e-6)


def test_se3_exp_translation_part_and_inverse():
    xi = torch.randn(20, 6, dtype=torch.float64)
    T = se3_exp(xi)
    # Closed form check against the matrix exponential of the twist.
    for k in range(3):
        M = np.zeros((4, 4))
        v, w = xi[k, :3].numpy(), xi[k, 3:].numpy()
        M[:3, :3] = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        M[:3, 3] = v
        from scipy.linalg import expm

        assert np.abs(expm(M) - T[k].numpy()).max() < 1e-10
    eye = se3_inverse(T) @ T
    assert torch.allclose(eye, torch.eye(4, dtype=torch.float64).expand_as(eye), atol=1e-12)


def test_quaternion_round_trip_matches_scipy_wxyz():
    R = Rotation.random(30, random_state=1).as_matrix()
    q = rotmat_to_quat_wxyz(R)
    q_ref = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
    q_ref *= np.sign(q_ref[:, :1])
    assert np.abs(q - q_ref).max() < 1e-12
    assert np.abs(quat_wxyz_to_rotmat(q) - R).max() < 1e-12


def test_umeyama_recovers_known_sim3_and_composition():
    rng = np.random.default_rng(3)
    G = Sim3(2.5, Rotation.random(random_state=2).as_matrix(), rng.normal(size=3))
    P = rng.normal(size=(40, 3))
    est = umeyama(P, G.apply(P))
    assert est.s == pytest.approx(2.5, rel=1e-12)
    assert np.abs(est.R - G.R).max() < 1e-12 and np.abs(est.t - G.t).max() < 1e-12
    H = Sim3(0.5, Rotation.random(random_state=4).as_matrix(), rng.normal(size=3))
    assert np.abs((G @ H).apply(P) - G.apply(H.apply(P))).max() < 1e-12
    assert np.abs(G.inverse().apply(G.apply(P)) - P).max() < 1e-12
    se3 = umeyama(P, G.apply(P), with_scale=False)
    assert se3.s == 1.0


def test_transform_cam_from_world_moves_camera_with_the_points():
    rng = np.random.default_rng(0)
    G = Sim3(1.7, Rotation.random(random_state=5).as_matrix(), rng.normal(size=3))  # world_from_sub
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=6).as_matrix()
    T[:3, 3] = rng.normal(size=3)  # cam_from_sub
    X = rng.normal(size=(10, 3))
    x_cam = X @ T[:3, :3].T + T[:3, 3]
    Tw = G.transform_cam_from_world(T)
    x_cam_w = G.apply(X) @ Tw[:3, :3].T + Tw[:3, 3]
    # Same rays, depth scaled by s.
    assert np.abs(x_cam_w - G.s * x_cam).max() < 1e-12
