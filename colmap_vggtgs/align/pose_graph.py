"""Sim(3) pose graph over the submap transforms ``world_from_submap`` (Ceres through pyceres).

Paper, "Loop Closure with Gaussian-Native Verification": nodes are the local-to-global submap
transforms G_i in Sim(3), constrained by sequential and accepted loop measurements of
G_i^{-1} G_j, with a strong prior anchoring the first node; only the G_i change.

Lie algebra: a tangent vector is xi = (rho [3], phi [3], sigma [1]) with the generator
[[hat(phi) + sigma I, rho], [0, 0]], so Exp gives x -> e^sigma R(phi) x + V rho.

Solver: each node carries a 7-vector increment delta_i (a Ceres parameter block) on the right,
G_i = Ghat_i Exp(delta_i). One Ceres solve optimises all increments with exact residuals and
analytic Jacobians from the Sim(3) adjoint and series approximations of the right Jacobians
(J_r^-1(r) ~ I + ad_r/2 + ad_r^2/12, J_r(delta) ~ I - ad_delta/2 + ad_delta^2/6); then the
increments are folded into Ghat and reset (re-linearisation), repeated until they vanish.
The residuals are exact, so consistent edges are met exactly whatever the Jacobian error.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import PoseGraphSettings
from ..errors import OptimizationError
from ..geometry import Sim3
from ..types import Gaussians

log = logging.getLogger(__name__)


@dataclass
class Edge:
    """A relative measurement between submaps i and j: ``i_from_j`` ~ G_i^{-1} G_j.

    For a sequential GNA constraint ref = i, src = j (``ref_from_src``); for a loop, i is the
    retrieved (older) submap and j the query submap.
    """

    i: int
    j: int
    i_from_j: Sim3
    kind: str = "sequential"  # sequential | loop (loops get the robust loss)
    weight: float = 1.0  # scales the information (residual by sqrt(weight))


# ---------------------------------------------------------------------------
# Sim(3) Lie group helpers (numpy, float64)
# ---------------------------------------------------------------------------
def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)
_GL_X, _GL_W = 0.5 * (_GL_X + 1.0), 0.5 * _GL_W  # nodes and weights on [0, 1]


def _V(phi: np.ndarray, sigma: float) -> np.ndarray:
    """V = int_0^1 e^{sigma t} exp(t hat(phi)) dt by 24-point Gauss-Legendre quadrature.

    The integrand is entire, so the quadrature is exact to rounding for |sigma| + |phi| up to
    ~8 and needs none of the closed form's special cases at sigma, |phi| -> 0."""
    K = _skew(phi)
    KK = K @ K
    th = float(np.linalg.norm(phi))
    t = _GL_X * th
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(t > 1e-8, np.sin(t) / np.where(t > 0, t, 1.0), 1.0) * _GL_X  # sin(t th)/th
        b = np.where(t > 1e-6, (1 - np.cos(t)) / np.where(t > 0, t * t, 1.0), 0.5) * _GL_X ** 2
    e = _GL_W * np.exp(sigma * _GL_X)
    return e.sum() * np.eye(3) + (e * a).sum() * K + (e * b).sum() * KK


def sim3_exp(xi: np.ndarray) -> Sim3:
    """[7] (rho, phi, sigma) -> Sim3."""
    xi = np.asarray(xi, dtype=np.float64)
    rho, phi, sigma = xi[:3], xi[3:6], float(xi[6])
    R = Rotation.from_rotvec(phi).as_matrix()
    return Sim3(np.exp(sigma), R, _V(phi, sigma) @ rho)


def sim3_log(T: Sim3) -> np.ndarray:
    """Sim3 -> [7] (rho, phi, sigma); inverse of :func:`sim3_exp` for rotation angles < pi."""
    phi = Rotation.from_matrix(T.R).as_rotvec()
    sigma = float(np.log(T.s))
    rho = np.linalg.solve(_V(phi, sigma), T.t)
    return np.concatenate([rho, phi, [sigma]])


def sim3_adjoint(T: Sim3) -> np.ndarray:
    """[7, 7] Ad_T with T Exp(xi) T^-1 = Exp(Ad_T xi)."""
    A = np.zeros((7, 7))
    A[:3, :3] = T.s * T.R
    A[:3, 3:6] = _skew(T.t) @ T.R
    A[:3, 6] = -T.t
    A[3:6, 3:6] = T.R
    A[6, 6] = 1.0
    return A


def sim3_ad(xi: np.ndarray) -> np.ndarray:
    """[7, 7] small adjoint ad_xi (the Lie bracket [xi, .])."""
    rho, phi, sigma = xi[:3], xi[3:6], float(xi[6])
    a = np.zeros((7, 7))
    a[:3, :3] = _skew(phi) + sigma * np.eye(3)
    a[:3, 3:6] = _skew(rho)
    a[:3, 6] = -rho
    a[3:6, 3:6] = _skew(phi)
    return a


def _jr_inv(r: np.ndarray) -> np.ndarray:
    a = sim3_ad(r)
    return np.eye(7) + 0.5 * a + (a @ a) / 12.0


def _jr(d: np.ndarray) -> np.ndarray:
    a = sim3_ad(d)
    return np.eye(7) - 0.5 * a + (a @ a) / 6.0


# ---------------------------------------------------------------------------
# Cost functions
# ---------------------------------------------------------------------------
def _make_costs():
    import pyceres

    class RelativeSim3Cost(pyceres.CostFunction):
        """r = L Log(T_ij^-1 G_i^-1 G_j) with G = Ghat Exp(delta); blocks (delta_i, delta_j)."""

        def __init__(self, G_i: Sim3, G_j: Sim3, i_from_j: Sim3, sqrt_info: np.ndarray):
            pyceres.CostFunction.__init__(self)
            self.set_num_residuals(7)
            self.set_parameter_block_sizes([7, 7])
            self.G_i, self.G_j = G_i, G_j
            self.T_inv = i_from_j.inverse()
            self.L = sqrt_info

        def Evaluate(self, parameters, residuals, jacobians):
            d_i = np.asarray(parameters[0], dtype=np.float64)
            d_j = np.asarray(parameters[1], dtype=np.float64)
            X_i = self.G_i @ sim3_exp(d_i)
            X_j = self.G_j @ sim3_exp(d_j)
            r = sim3_log(self.T_inv @ X_i.inverse() @ X_j)
            residuals[:] = self.L @ r
            if jacobians is not None:
                Jinv = _jr_inv(r)
                if jacobians[0] is not None:
                    J = -self.L @ Jinv @ sim3_adjoint(X_j.inverse() @ X_i) @ _jr(d_i)
                    jacobians[0][:] = J.ravel()
                if jacobians[1] is not None:
                    J = self.L @ Jinv @ _jr(d_j)
                    jacobians[1][:] = J.ravel()
            return True

    class PriorSim3Cost(pyceres.CostFunction):
        """r = L Log(P^-1 G) with G = Ghat Exp(delta): holds one node at P."""

        def __init__(self, G: Sim3, prior: Sim3, sqrt_info: np.ndarray):
            pyceres.CostFunction.__init__(self)
            self.set_num_residuals(7)
            self.set_parameter_block_sizes([7])
            self.G, self.P_inv, self.L = G, prior.inverse(), sqrt_info

        def Evaluate(self, parameters, residuals, jacobians):
            d = np.asarray(parameters[0], dtype=np.float64)
            r = sim3_log(self.P_inv @ self.G @ sim3_exp(d))
            residuals[:] = self.L @ r
            if jacobians is not None and jacobians[0] is not None:
                jacobians[0][:] = (self.L @ _jr_inv(r) @ _jr(d)).ravel()
            return True

    return RelativeSim3Cost, PriorSim3Cost


_COSTS = None


def _costs():
    global _COSTS
    if _COSTS is None:
        _COSTS = _make_costs()
    return _COSTS


def _sqrt_info(settings: PoseGraphSettings, weight: float) -> np.ndarray:
    diag = np.array([settings.translation_weight] * 3 + [settings.rotation_weight] * 3 + [settings.scale_weight])
    return np.diag(np.sqrt(weight * diag))


# ---------------------------------------------------------------------------
# Entry points
# ---------------------------------------------------------------------------
def chain_from_edges(num_nodes: int, edges: Sequence[Edge], first: Sim3 | None = None) -> list[Sim3]:
    """world_from_submap by composing the sequential edges i -> i+1 from ``first`` (identity)."""
    nodes: list[Sim3 | None] = [None] * num_nodes
    nodes[0] = first or Sim3.identity()
    seq = {(e.i, e.j): e for e in edges if e.kind == "sequential"}
    for k in range(1, num_nodes):
        if (k - 1, k) in seq:
            nodes[k] = nodes[k - 1] @ seq[(k - 1, k)].i_from_j
        elif (k, k - 1) in seq:
            nodes[k] = nodes[k - 1] @ seq[(k, k - 1)].i_from_j.inverse()
        else:
            raise OptimizationError(f"no sequential edge between submaps {k - 1} and {k}")
    return nodes  # type: ignore[return-value]


def edge_residual(nodes: Sequence[Sim3], edge: Edge) -> np.ndarray:
    """[7] Log(T_ij^-1 G_i^-1 G_j) of one edge under the given nodes."""
    return sim3_log(edge.i_from_j.inverse() @ nodes[edge.i].inverse() @ nodes[edge.j])


def optimize_pose_graph(nodes: Sequence[Sim3], edges: Sequence[Edge],
                        settings: PoseGraphSettings) -> list[Sim3]:
    """Optimise ``world_from_submap`` transforms under relative Sim(3) measurements.

    ``nodes``: [M] initial world_from_submap (x_world = s R x_submap + t); node 0 is held at its
    initial value by a prior of weight ``settings.prior_weight``.
    ``edges``: measurements ``i_from_j`` of G_i^{-1} G_j; loop edges get a robust loss
    (``settings.loop_loss`` with scale ``settings.loop_huber``).
    Returns the optimised [M] world_from_submap. Raises OptimizationError if Ceres fails.
    """
    import pyceres

    RelativeSim3Cost, PriorSim3Cost = _costs()
    G = [Sim3(n.s, n.R.copy(), n.t.copy()) for n in nodes]
    if not G:
        return []
    for e in edges:
        if not (0 <= e.i < len(G) and 0 <= e.j < len(G)) or e.i == e.j:
            raise OptimizationError(f"edge ({e.i}, {e.j}) does not connect two of the {len(G)} nodes")
    prior = Sim3(G[0].s, G[0].R.copy(), G[0].t.copy())
    if not edges:
        return G
    options = pyceres.SolverOptions()
    options.linear_solver_type = pyceres.LinearSolverType.DENSE_QR
    options.max_num_iterations = settings.max_iterations
    options.function_tolerance = 1e-16
    options.gradient_tolerance = 1e-16
    options.parameter_tolerance = 1e-14
    options.minimizer_progress_to_stdout = False
    options.logging_type = pyceres.LoggingType.SILENT
    for outer in range(settings.outer_iterations):
        deltas = [np.zeros(7) for _ in G]
        problem = pyceres.Problem()
        keep = []  # Python-side owners of the cost and loss objects
        c = PriorSim3Cost(G[0], prior, _sqrt_info(settings, settings.prior_weight))
        keep.append(c)
        problem.add_residual_block(c, None, [deltas[0]])
        for e in edges:
            c = RelativeSim3Cost(G[e.i], G[e.j], e.i_from_j, _sqrt_info(settings, e.weight))
            loss = None
            if e.kind == "loop":
                loss = (pyceres.CauchyLoss(settings.loop_huber) if settings.loop_loss == "cauchy"
                        else pyceres.HuberLoss(settings.loop_huber))
                keep.append(loss)
            keep.append(c)
            problem.add_residual_block(c, loss, [deltas[e.i], deltas[e.j]])
        summary = pyceres.SolverSummary()
        pyceres.solve(options, problem, summary)
        if not summary.IsSolutionUsable():
            raise OptimizationError(f"pose graph: Ceres failed ({summary.BriefReport()})")
        step = max(float(np.abs(d).max()) for d in deltas)
        G = [g @ sim3_exp(d) for g, d in zip(G, deltas)]
        log.debug("pose graph outer %d: %s; max increment %.2e", outer, summary.BriefReport(), step)
        if step < 1e-12:
            break
    if edges:
        res = [float(np.linalg.norm(edge_residual(G, e))) for e in edges]
        log.info("pose graph: %d nodes, %d edges (%d loops), max edge residual %.3g", len(G), len(edges),
                 sum(e.kind == "loop" for e in edges), max(res))
    return G


def global_gaussians(gaussians: Gaussians, world_from_submap: Sim3) -> Gaussians:
    """The submap's Gaussians in the world frame: means s R mu + t, covariances s^2 R Sigma R^T
    (rotations compose, log-scales add log s). Accepts a Gaussians or a SubmapResult."""
    g = getattr(gaussians, "gaussians", gaussians)
    T = world_from_submap
    return g.transformed(T.s, T.R, T.t)
