"""Sim(3) pose graph: Lie-group helpers, analytic Jacobians, exact chains, loop redistribution."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from colmap_vggtgs.align.pose_graph import (
    Edge, _costs, chain_from_edges, edge_residual, global_gaussians, optimize_pose_graph,
    sim3_adjoint, sim3_exp, sim3_log)
from colmap_vggtgs.config import PoseGraphSettings
from colmap_vggtgs.geometry import Sim3, se3_inverse, umeyama
from colmap_vggtgs.types import Gaussians


def _rand_sim3(rng, rot=0.3, trans=1.0, scale=0.2) -> Sim3:
    return Sim3(np.exp(rng.normal() * scale), Rotation.from_rotvec(rng.normal(size=3) * rot).as_matrix(),
                rng.normal(size=3) * trans)


def test_exp_log_roundtrip_and_adjoint():
    rng = np.random.default_rng(0)
    for scale in (1e-9, 1e-3, 0.5, 1.5):
        xi = rng.normal(size=7) * scale
        assert np.allclose(sim3_log(sim3_exp(xi)), xi, atol=1e-12)
    T = _rand_sim3(rng)
    xi = rng.normal(size=7) * 0.2
    lhs = (T @ sim3_exp(xi) @ T.inverse()).matrix()
    assert np.allclose(lhs, sim3_exp(sim3_adjoint(T) @ xi).matrix(), atol=1e-12)
    # Exp acts as x -> e^sigma R x + V rho: the group element is a similarity with s = e^sigma
    assert sim3_exp(xi).s == pytest.approx(np.exp(xi[6]), rel=1e-12)


def _numeric_jacobians(cost, params, h=1e-6):
    out = []
    for b in range(len(params)):
        J = np.zeros((7, len(params[b])))
        for k in range(len(params[b])):
            rp = np.zeros(7)
            rm = np.zeros(7)
            pp = [p.copy() for p in params]
            pm = [p.copy() for p in params]
            pp[b][k] += h
            pm[b][k] -= h
            cost.Evaluate(pp, rp, None)
            cost.Evaluate(pm, rm, None)
            J[:, k] = (rp - rm) / (2 * h)
        out.append(J)
    return out


def _analytic(cost, params):
    r = np.zeros(7)
    jac = [np.zeros(7 * len(p)) for p in params]
    assert cost.Evaluate(params, r, jac)
    return [j.reshape(7, -1) for j in jac]


@pytest.mark.parametrize("err_scale,delta_scale,tol", [(0.0, 0.0, 1e-7), (0.02, 0.0, 1e-4), (0.02, 0.01, 2e-4)])
def test_relative_cost_jacobians_match_finite_differences(err_scale, delta_scale, tol):
    """Analytic Jacobians (adjoint + series right Jacobians) against central differences:
    exact at a zero residual, and accurate to O(|r|^2) near it."""
    rng = np.random.default_rng(1)
    RelativeSim3Cost, PriorSim3Cost = _costs()
    G_i, G_j = _rand_sim3(rng), _rand_sim3(rng)
    meas = G_i.inverse() @ G_j @ sim3_exp(rng.normal(size=7) * err_scale)
    L = np.diag(rng.uniform(0.5, 2.0, 7))
    cost = RelativeSim3Cost(G_i, G_j, meas, L)
    params = [rng.normal(size=7) * delta_scale, rng.normal(size=7) * delta_scale]
    Ja = _analytic(cost, params)
    Jn = _numeric_jacobians(cost, params)
    for a, n in zip(Ja, Jn):
        assert np.abs(a - n).max() <= tol * max(1.0, np.abs(n).max()), np.abs(a - n).max()
    prior = PriorSim3Cost(G_i, G_i @ sim3_exp(rng.normal(size=7) * err_scale), L)
    p = [rng.normal(size=7) * delta_scale]
    assert np.abs(_analytic(prior, p)[0] - _numeric_jacobians(prior, p)[0]).max() <= tol * 2


def test_recovers_known_chain_exactly():
    rng = np.random.default_rng(2)
    gt = [_rand_sim3(rng)]
    for _ in range(7):
        gt.append(gt[-1] @ _rand_sim3(rng))
    edges = [Edge(k, k + 1, gt[k].inverse() @ gt[k + 1]) for k in range(7)]
    edges.append(Edge(1, 7, gt[1].inverse() @ gt[7], kind="loop"))
    init = [gt[0]] + [g @ sim3_exp(rng.normal(size=7) * 0.3) for g in gt[1:]]
    out = optimize_pose_graph(init, edges, PoseGraphSettings())
    for a, b in zip(out, gt):
        assert np.abs(a.matrix() - b.matrix()).max() < 1e-9
    # chain composition of the sequential edges gives the same answer
    chain = chain_from_edges(8, edges, first=gt[0])
    assert max(np.abs(a.matrix() - b.matrix()).max() for a, b in zip(chain, gt)) < 1e-9
    # the first node is anchored even when its initial value disagrees with nothing
    assert np.abs(out[0].matrix() - gt[0].matrix()).max() < 1e-12


def _keyframe_centres(cams_sub, nodes):
    """World camera centres [M, 3] of every submap's keyframes."""
    out = []
    for cams, G in zip(cams_sub, nodes):
        world = G.transform_cam_from_world(cams)
        out.append(se3_inverse(world)[:, :3, 3])
    return np.concatenate(out)


def _ate(est, gt):
    T = umeyama(est, gt, with_scale=True)
    return float(np.sqrt(((T.apply(est) - gt) ** 2).sum(1).mean()))


def test_loop_edge_halves_ate_of_drifting_loop_trajectory():
    """Looped trajectory; submaps from GT with random local scales; sequential edges carry a
    systematic scale + yaw drift; one loop edge (from GT) between the last and the first submap."""
    from colmap_vggtgs.synthetic import make_trajectory

    rng = np.random.default_rng(3)
    cam_from_world = make_trajectory("loop", 61)  # frame 60 = frame 0
    windows = [list(range(k, min(k + 7, 61))) for k in range(0, 60, 6)]  # overlap of one frame
    gt_nodes, cams_sub = [], []
    for w in windows:
        s_local = np.exp(rng.normal() * 0.3)  # each submap has its own (VGGT-like) scale
        sub_from_world = Sim3(s_local, cam_from_world[w[0]][:3, :3], s_local * cam_from_world[w[0]][:3, 3])
        gt_nodes.append(sub_from_world.inverse())
        cams_sub.append(sub_from_world.transform_cam_from_world(cam_from_world[w]))
    n = len(windows)
    drift = Sim3(1.04, Rotation.from_euler("y", 2.0, degrees=True).as_matrix(), np.zeros(3))
    edges = []
    for k in range(n - 1):
        meas = gt_nodes[k].inverse() @ gt_nodes[k + 1]
        edges.append(Edge(k, k + 1, meas @ drift @ sim3_exp(rng.normal(size=7) * 1e-3)))
    gt_c = _keyframe_centres(cams_sub, gt_nodes)
    open_loop = chain_from_edges(n, edges)
    ate_open = _ate(_keyframe_centres(cams_sub, open_loop), gt_c)
    loop = Edge(0, n - 1, gt_nodes[0].inverse() @ gt_nodes[n - 1], kind="loop")
    closed = optimize_pose_graph(open_loop, edges + [loop], PoseGraphSettings())
    ate_closed = _ate(_keyframe_centres(cams_sub, closed), gt_c)
    assert ate_open > 0.05  # the drift is real
    assert ate_closed < 0.5 * ate_open, (ate_open, ate_closed)
    # the loop residual is driven (nearly) to zero and the error is spread over the chain
    assert np.linalg.norm(edge_residual(closed, loop)) < 0.3 * np.linalg.norm(edge_residual(open_loop, loop))


def test_global_gaussians_transform_means_and_covariances():
    rng = np.random.default_rng(4)
    N = 20
    g = Gaussians(torch.randn(N, 3, dtype=torch.float64), torch.randn(N, 4, dtype=torch.float64),
                  torch.randn(N, 3, dtype=torch.float64) * 0.3 - 2, torch.zeros(N, dtype=torch.float64),
                  torch.zeros(N, 3, dtype=torch.float64), torch.zeros(N, 0, 3, dtype=torch.float64))
    T = _rand_sim3(rng)
    w = global_gaussians(g, T)
    mu = g.means.numpy()
    assert np.allclose(w.means.numpy(), T.apply(mu), atol=1e-12)
    assert np.allclose(w.covariances().numpy(), T.apply_cov(g.covariances().numpy()), atol=1e-10)
