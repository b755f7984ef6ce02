"""Gaussian-native alignment (GNA): covariance-aware refinement of the log-scale between submaps.

Paper, "Gaussian-Native Alignment (GNA) for Submaps". Reference submap A, source submap B,
an initial ``ref_from_src`` Sim(3) (camera-tied for consecutive submaps, the bridge for loops)
with rotation R held fixed. Only u = log s changes; the source moves about the pivot (the
source anchor camera's centre c_B, which the initial transform maps to c_A)::

    mu_j'(u)    = c_A + e^u R (mu_j - c_B)
    Sigma_j'(u) = e^{2u} R Sigma_j R^T

Implementation choices (the paper leaves them open; documented in ``GNASettings``):

* Selection: opacity >= ``min_opacity``; largest axis <= the ``scale_quantile`` quantile;
  visible in the opposite submap's anchor view (projects, through the initial transform, into
  a pixel whose rendered depth is > 0); then a deterministic random subsample to
  ``max_gaussians``.
* Normalisation: every length is divided by the reference scene scale r = median distance of
  the selected reference centres to their centroid (covariances by r^2), so eps and tau are in
  units of the scene radius and the objective is comparable across scenes (``tau_L``).
* Optimisation: per bandwidth stage the k nearest neighbours are computed at the current u
  (scipy cKDTree) and held fixed; the 1-D objective is minimised by bounded Brent
  (``scipy.optimize.minimize_scalar``) inside the global bound. A stage is repeated with
  refreshed neighbourhoods (at most ``refresh_rounds`` times, until u moves less than
  ``u_tol``) because each fixed-neighbourhood solve is one ICP-like step.
* The "normalised objective" used for the keep-if-improved test and reported as L* is
  L_GNA at the final bandwidth with neighbourhoods recomputed at the evaluated u.
* Loop verification ("GNA succeeds") needs the geometry and the appearance to agree: at s*,
  a share of the Gaussians has a counterpart (best squared Mahalanobis distance within
  ``inlier_mahalanobis``), and the colours of those counterpart pairs correlate (weighted
  Pearson correlation of the SH DC luminance, which an affine exposure change leaves alone).
  Geometry alone does not separate another scene of similar layout: its surfaces coincide
  with the reference's along the bridge's anchor view.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch
from scipy.optimize import minimize_scalar
from scipy.spatial import cKDTree

from ..config import GNASettings
from ..geometry import Sim3
from ..render import SH_C0
from ..types import SubmapResult
from .camera_tied import camera_center, camera_tied_init, find_shared_frames

log = logging.getLogger(__name__)


@dataclass
class GNAStage:
    tau: float  # bandwidth (normalised units)
    u_start: float
    u_end: float
    loss_end: float  # fixed-neighbourhood objective at u_end
    rounds: int


@dataclass
class GNAResult:
    """Outcome of one GNA run (sequential refinement or loop verification)."""

    ref_from_src: Sim3  # the transform with the kept scale (s_star, or s0 when not improved)
    s0: float  # initial scale
    s_star: float  # optimised scale (reported even when not kept)
    loss: float  # L* = normalised objective at s_star (final bandwidth)
    loss_init: float  # normalised objective at s0
    success: bool  # enough Gaussians selected on both sides and finite objective
    improved: bool  # loss < loss_init
    kept_scale: float  # scale of ref_from_src (s_star if improved or mode == "verify", else s0)
    mode: str = "sequential"
    n_ref: int = 0  # selected reference Gaussians
    n_src: int = 0  # selected source Gaussians
    reference_scale: float = 0.0  # r (reference submap units)
    spacing_ref: float = 0.0  # m_A (reference units)
    spacing_src: float = 0.0  # m_B (source units)
    inlier_fraction: float = 0.0  # share of Gaussians with a counterpart at s_star (min of both directions)
    inlier_fraction_init: float = 0.0  # ... at s0
    color_correlation: float = float("nan")  # luminance correlation of the counterpart pairs at s_star
    stages: list[GNAStage] = field(default_factory=list)
    message: str = ""

    @property
    def delta_log_scale(self) -> float:
        """|log(s*/s0)|: the scale correction (a loop-acceptance criterion)."""
        return abs(math.log(self.s_star / self.s0))

    def to_dict(self) -> dict:
        return {"s0": self.s0, "s_star": self.s_star, "loss": self.loss, "loss_init": self.loss_init,
                "success": self.success, "improved": self.improved, "kept_scale": self.kept_scale,
                "mode": self.mode, "n_ref": self.n_ref, "n_src": self.n_src,
                "reference_scale": self.reference_scale, "spacing_ref": self.spacing_ref,
                "spacing_src": self.spacing_src, "inlier_fraction": self.inlier_fraction,
                "inlier_fraction_init": self.inlier_fraction_init,
                "color_correlation": None if math.isnan(self.color_correlation) else self.color_correlation,
                "message": self.message,
                "ref_from_src": self.ref_from_src.to_dict()}


# ---------------------------------------------------------------------------
# Selection
# ---------------------------------------------------------------------------
def _visible_in_view(points_world: np.ndarray, cam_from_world: np.ndarray, submap: SubmapResult,
                     view: int) -> np.ndarray:
    """[N] bool: points (in ``submap``'s frame) projecting into supported pixels of its view."""
    cam = submap.camera
    T = np.asarray(cam_from_world, dtype=np.float64)
    pc = points_world @ np.ascontiguousarray(T[:3, :3].T) + T[:3, 3]  # contiguous: 4x faster matmul
    uv, ok = cam.project(pc)
    depth = np.asarray(submap.depth[view])
    H, W = depth.shape
    if (W, H) != (cam.width, cam.height):  # depth stored at another size: rescale pixels
        uv = (uv + 0.5) * np.array([W / cam.width, H / cam.height]) - 0.5
    finite = np.isfinite(uv).all(1)  # points behind the camera or beyond the lens' field of view
    # clipped first: a point near the image plane projects beyond the int64 range
    uv = np.clip(np.where(finite[:, None], uv, -1.0), -1.0, float(max(W, H)) + 1.0)
    x = np.round(uv[:, 0]).astype(np.int64)
    y = np.round(uv[:, 1]).astype(np.int64)
    ok &= (x >= 0) & (x < W) & (y >= 0) & (y < H) & finite
    out = np.zeros(len(points_world), dtype=bool)
    idx = np.nonzero(ok)[0]
    out[idx] = depth[y[idx], x[idx]] > 0
    return out


@dataclass
class _Selected:
    means: np.ndarray  # [M, 3] own frame
    covs: np.ndarray  # [M, 3, 3] own frame
    weights: np.ndarray  # [M]
    luma: np.ndarray  # [M] luminance of the SH DC colour


def _select(submap: SubmapResult, to_other: Sim3, other: SubmapResult, other_view: int,
            settings: GNASettings, seed: int) -> _Selected:
    g = submap.gaussians
    means = g.means.detach().double().cpu().numpy()
    alpha = g.opacities.detach().double().cpu().numpy()
    extent = torch.exp(g.log_scales.detach().double()).amax(-1).cpu().numpy()
    keep = alpha >= settings.min_opacity
    if keep.any():
        keep &= extent <= np.quantile(extent[keep], settings.scale_quantile)
    keep &= np.isfinite(means).all(1)
    idx = np.nonzero(keep)[0]
    if len(idx):
        vis = _visible_in_view(to_other.apply(means[idx]), other.cam_from_world[other_view], other, other_view)
        idx = idx[vis]
    if len(idx) > settings.max_gaussians:
        rng = np.random.default_rng(seed)
        idx = np.sort(rng.choice(idx, settings.max_gaussians, replace=False))
    covs = g.covariances().detach().double().cpu().numpy()[idx]
    if g.observations is not None:
        n = g.observations.detach().double().cpu().numpy()[idx]
    else:
        n = np.zeros(len(idx))
    w = np.maximum(alpha[idx] ** 2 / (1.0 + np.log1p(np.maximum(n, 0.0))), 1e-6)
    rgb = g.sh_dc.detach().double().cpu().numpy()[idx] * SH_C0 + 0.5  # degree-0 SH colour
    return _Selected(means[idx], covs, w, rgb @ _LUMA)


def median_nn_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance of [N, 3] points (N >= 2)."""
    if len(points) < 2:
        return float("nan")
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(d[:, 1]))


# ---------------------------------------------------------------------------
# Objective
# ---------------------------------------------------------------------------
_SYM = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_LUMA = np.array([0.299, 0.587, 0.114])
_MIN_PAIRS = 20  # fewer counterpart pairs than this: no colour correlation (nan)


def _weighted_correlation(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> float:
    """Weighted Pearson correlation of [M] x and y (nan for fewer than _MIN_PAIRS or no spread)."""
    if len(x) < _MIN_PAIRS:
        return float("nan")
    w = w / w.sum()
    dx, dy = x - (w * x).sum(), y - (w * y).sum()
    vx, vy = (w * dx * dx).sum(), (w * dy * dy).sum()
    if not (vx > 1e-12 and vy > 1e-12):
        return float("nan")
    return float((w * dx * dy).sum() / math.sqrt(vx * vy))


def _sym6(C: np.ndarray) -> np.ndarray:
    """[..., 3, 3] symmetric -> [..., 6] (xx, xy, xz, yy, yz, zz)."""
    return np.stack([C[..., i, j] for i, j in _SYM], -1)


def _maha_logdet(S: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d^T S^-1 d and log|S| for symmetric positive-definite S given as [..., 6] (closed form:
    batched LAPACK calls on millions of tiny matrices would dominate the run time)."""
    a, b, c, e, f, i = (S[..., k] for k in range(6))
    A = e * i - f * f
    B = c * f - b * i
    C = b * f - c * e
    E = a * i - c * c
    F = b * c - a * f
    I = a * e - b * b
    det = a * A + b * B + c * C
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    q = A * x * x + E * y * y + I * z * z + 2 * (B * x * y + C * x * z + F * y * z)
    return q / det, np.log(det)


def _logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    m = x.max(axis, keepdims=True)
    return (m + np.log(np.exp(x - m).sum(axis, keepdims=True))).squeeze(axis)


class _Objective:
    """L_GNA(u) on normalised, selected Gaussians (numpy float64).

    Within a bandwidth stage the neighbourhoods are fixed, so everything except the
    source's scale factor e^u is gathered once per refresh (``refresh``)."""

    def __init__(self, ref: _Selected, src: _Selected, R: np.ndarray, c_a: np.ndarray, c_b: np.ndarray,
                 r: float, settings: GNASettings, log_spacing_ratio: float):
        self.settings = settings
        self.mu_a = ref.means / r  # [Na, 3] normalised reference frame
        self.cov_a = _sym6(ref.covs / r ** 2)  # [Na, 6]
        self.w_a = ref.weights
        self.c_a = c_a / r
        self.p_b = ((src.means - c_b) / r) @ R.T  # [Nb, 3] R (mu - c_B) / r
        self.q_b = _sym6(R @ (src.covs / r ** 2) @ R.T)  # [Nb, 6]
        self.w_b = src.weights
        self.luma_a, self.luma_b = ref.luma, src.luma
        self.log_ratio = log_spacing_ratio
        self._eye6 = np.array([1.0, 0, 0, 1.0, 0, 1.0])
        self._ba = None
        self._ab = None

    def src_means(self, u: float) -> np.ndarray:
        return self.c_a + math.exp(u) * self.p_b

    def refresh(self, u: float) -> None:
        """Recompute the k nearest neighbours (both directions) at scale e^u."""
        k_ab = min(self.settings.k_neighbors, len(self.p_b))
        k_ba = min(self.settings.k_neighbors, len(self.mu_a))
        mb = self.src_means(u)
        _, i_ba = cKDTree(self.mu_a).query(mb, k=k_ba)  # [Nb, k] into A
        _, i_ab = cKDTree(mb).query(self.mu_a, k=k_ab)  # [Na, k] into B
        i_ba = np.asarray(i_ba).reshape(len(mb), k_ba)
        i_ab = np.asarray(i_ab).reshape(len(self.mu_a), k_ab)
        self._nn = (i_ba, i_ab)
        # B -> A: d = (mu_A[nn] - c_A) - e^u p_B ; S = Cov_A[nn] + e^2u Q_B + c I
        wn = self.w_a[i_ba]
        self._ba = (self.mu_a[i_ba] - self.c_a, self.p_b[:, None, :], self.cov_a[i_ba], self.q_b[:, None, :],
                    np.log(wn), np.log(wn.sum(1)), self.w_b)
        # A -> B: d = e^u p_B[nn] - (mu_A - c_A) ; S = Cov_A + e^2u Q_B[nn] + c I
        wn = self.w_b[i_ab]
        self._ab = ((self.mu_a - self.c_a)[:, None, :], self.p_b[i_ab], self.cov_a[:, None, :], self.q_b[i_ab],
                    np.log(wn), np.log(wn.sum(1)), self.w_a)

    def _direction(self, terms, s: float, tau: float, with_inliers: bool = False):
        fixed_d, scaled_d, fixed_c, scaled_c, log_wn, log_wsum, w_q = terms
        st = self.settings
        d = fixed_d - s * scaled_d
        S = fixed_c + (s * s) * scaled_c + (st.eps + tau ** 2) * self._eye6
        maha, logdet = _maha_logdet(S, d)
        kappa = -0.5 * (maha + st.lambda_det * logdet)  # [Nq, k]
        lse = _logsumexp(kappa + log_wn, axis=1) - log_wsum
        score = float((w_q * lse).sum() / w_q.sum())
        if not with_inliers:
            return score
        best = maha.argmin(1)
        inl = maha[np.arange(len(best)), best] <= st.inlier_mahalanobis
        return score, float((w_q * inl).sum() / w_q.sum()), best, inl

    def __call__(self, u: float, tau: float) -> float:
        s = math.exp(u)
        l_ba = self._direction(self._ba, s, tau)
        l_ab = self._direction(self._ab, s, tau)
        return -l_ba - l_ab + self.settings.lambda_sp * (u - self.log_ratio) ** 2

    def normalised(self, u: float) -> tuple[float, float, float]:
        """(objective, inlier fraction, colour correlation) at the final bandwidth with
        neighbourhoods recomputed at u.

        The inlier fraction is the weighted share of selected Gaussians (the smaller of the two
        directions) whose best neighbour lies within ``inlier_mahalanobis`` (squared Mahalanobis
        distance under S_ij). The colour correlation is the smaller of the two directions'
        weighted correlations of luminance between each inlier and its best neighbour."""
        self.refresh(u)
        tau = float(self.settings.tau_schedule[-1])
        s = math.exp(u)
        i_ba, i_ab = self._nn
        l_ba, f_ba, best, inl = self._direction(self._ba, s, tau, True)
        c_ba = _weighted_correlation(self.luma_b[inl], self.luma_a[i_ba[inl, best[inl]]], self.w_b[inl])
        l_ab, f_ab, best, inl = self._direction(self._ab, s, tau, True)
        c_ab = _weighted_correlation(self.luma_a[inl], self.luma_b[i_ab[inl, best[inl]]], self.w_a[inl])
        corr = float("nan") if math.isnan(c_ba) or math.isnan(c_ab) else min(c_ba, c_ab)
        return -l_ba - l_ab + self.settings.lambda_sp * (u - self.log_ratio) ** 2, min(f_ba, f_ab), corr


# ---------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------
def gna_refine(ref: SubmapResult, src: SubmapResult, init: Sim3, s0: Optional[float],
               settings: GNASettings, mode: str = "sequential", *, anchor_ref: Optional[int] = None,
               anchor_src: Optional[int] = None) -> GNAResult:
    """Refine the log-scale of ``init`` (``ref_from_src``) by Gaussian-native alignment.

    ``ref`` (A) and ``src`` (B): submaps with Gaussians in their own frames.
    ``init``: ref_from_src Sim(3), x_A = s R x_B + t; its rotation stays fixed.
    ``s0``: the initial scale (defaults to ``init.s``).
    ``mode``: "sequential" bounds u to log s0 +- ``settings.max_log_scale_step`` and keeps the
    new scale only if it lowers the normalised objective; "verify" (loop verification) searches
    +- ``settings.verify_max_log_scale`` and always reports s*.
    ``anchor_ref`` / ``anchor_src``: local indices of the anchor views (default: ref's last and
    src's first keyframe, the shared overlap keyframe). The pivot is src's anchor camera centre.
    Returns a :class:`GNAResult`; never raises for lack of overlap (success=False instead).
    Runs in numpy float64 on the CPU (a few thousand Gaussians a side: ~1 s).
    """
    if mode not in ("sequential", "verify"):
        raise ValueError(f"mode must be 'sequential' or 'verify', got {mode!r}")
    s0 = float(init.s if s0 is None else s0)
    anchor_ref = len(ref.frame_indices) - 1 if anchor_ref is None else int(anchor_ref)
    anchor_src = 0 if anchor_src is None else int(anchor_src)
    c_b = camera_center(src.cam_from_world[anchor_src])
    init0 = Sim3(s0, init.R, init.apply(c_b) - s0 * init.R @ c_b)  # same pivot, scale s0
    c_a = init0.apply(c_b)
    u0 = math.log(s0)

    def transform(u: float) -> Sim3:
        s = math.exp(u)
        return Sim3(s, init.R, c_a - s * init.R @ c_b)

    sel_b = _select(src, init0, ref, anchor_ref, settings, seed=1)
    sel_a = _select(ref, init0.inverse(), src, anchor_src, settings, seed=2)
    result = GNAResult(ref_from_src=init0, s0=s0, s_star=s0, loss=float("nan"), loss_init=float("nan"),
                       success=False, improved=False, kept_scale=s0, mode=mode,
                       n_ref=len(sel_a.means), n_src=len(sel_b.means))
    if min(len(sel_a.means), len(sel_b.means)) < settings.min_selected:
        result.message = (f"too few Gaussians in the overlap: {len(sel_a.means)} reference, "
                          f"{len(sel_b.means)} source (need {settings.min_selected})")
        log.info("GNA %d <- %d: %s", ref.index, src.index, result.message)
        return result

    r = float(np.median(np.linalg.norm(sel_a.means - sel_a.means.mean(0), axis=1)))
    m_a, m_b = median_nn_spacing(sel_a.means), median_nn_spacing(sel_b.means)
    result.reference_scale, result.spacing_ref, result.spacing_src = r, m_a, m_b
    if not (r > 0 and m_a > 0 and m_b > 0):
        result.message = f"degenerate Gaussian sets (scene scale {r:.3g}, spacings {m_a:.3g}, {m_b:.3g})"
        return result
    obj = _Objective(sel_a, sel_b, init.R, c_a, c_b, r, settings, math.log(m_a / m_b))

    bound = settings.max_log_scale_step if mode == "sequential" else settings.verify_max_log_scale
    lo, hi = u0 - bound, u0 + bound
    u = u0
    for tau in settings.tau_schedule:
        stage = GNAStage(float(tau), u, u, float("nan"), 0)
        for _ in range(settings.refresh_rounds):
            obj.refresh(u)
            res = minimize_scalar(lambda x: obj(x, float(tau)), bounds=(lo, hi), method="bounded",
                                  options={"xatol": settings.u_tol * 0.1,
                                           "maxiter": settings.iterations_per_stage})
            u_new = float(res.x)
            # bounded Brent finds a local minimum; never accept one worse than staying put
            f_new, f_old = float(res.fun), obj(u, float(tau))
            if not (f_new <= f_old):
                u_new, f_new = u, f_old
            stage.rounds += 1
            moved = abs(u_new - u)
            u, stage.loss_end = u_new, f_new
            if moved < settings.u_tol:
                break
        stage.u_end = u
        result.stages.append(stage)

    loss_star, inliers, corr = obj.normalised(u)
    loss_init, inliers_init, _ = obj.normalised(u0)
    result.s_star, result.loss, result.loss_init = math.exp(u), loss_star, loss_init
    result.inlier_fraction, result.inlier_fraction_init = inliers, inliers_init
    result.color_correlation = corr
    # Inlier fraction and colour correlation are loop-verification tests (they reject other
    # scenes, see the module docstring). Sequential
    # submaps are the same scene by construction and start from the camera-tied transform:
    # there the paper's rule alone applies (keep s* when it lowers the normalised objective);
    # requiring the tests there too was worse on real data (docs/experiments.md).
    result.success = bool(np.isfinite(loss_star) and np.isfinite(loss_init)
                          and (mode == "sequential" or (inliers >= settings.min_inlier_fraction
                                                        and corr >= settings.min_color_correlation)))
    result.improved = bool(result.success and loss_star < loss_init)
    keep = result.improved or (mode == "verify" and result.success)
    result.kept_scale = math.exp(u) if keep else s0
    result.ref_from_src = transform(math.log(result.kept_scale))
    if not (np.isfinite(loss_star) and np.isfinite(loss_init)):
        result.message = "objective not finite"
    elif not result.success:
        result.message = (f"only {inliers:.0%} of the Gaussians found a counterpart "
                          f"(need {settings.min_inlier_fraction:.0%})" if inliers < settings.min_inlier_fraction
                          else f"the counterparts' colours correlate {corr:.2f} "
                               f"(need {settings.min_color_correlation:.2f})")
    log.info("GNA %s %d <- %d: s0 %.4f -> s* %.4f (L %.3f -> %.3f, %d/%d Gaussians, %.0f%% with a counterpart, "
             "colour correlation %.2f)%s", mode, ref.index, src.index, s0, result.s_star, loss_init, loss_star,
             result.n_ref, result.n_src, 100 * inliers, corr,
             "" if keep else " kept s0")
    return result


def align_consecutive(ref: SubmapResult, src: SubmapResult, settings: GNASettings) -> GNAResult:
    """Sequential constraint ref_from_src between consecutive submaps: camera-tied init on the
    shared keyframes, then (when ``settings.enabled``) GNA scale refinement."""
    a, b = find_shared_frames(ref, src)  # the latest shared keyframe anchors GNA's selection
    init, s0 = camera_tied_init(ref, src)  # from every shared keyframe
    if not settings.enabled:
        return GNAResult(ref_from_src=init, s0=s0, s_star=s0, loss=float("nan"), loss_init=float("nan"),
                         success=False, improved=False, kept_scale=s0, message="GNA disabled")
    return gna_refine(ref, src, init, s0, settings, "sequential", anchor_ref=a, anchor_src=b)
