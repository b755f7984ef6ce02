"""Loop closure: the bridge transform between a query submap and a retrieved one, and its
Gaussian-native verification.

Paper, "Loop Closure with Gaussian-Native Verification". Retrieval (``retrieval.py``) gives a
query frame of the current submap q and a frame of an earlier submap m. A *bridge* gives the
inter-submap Sim(3) ``m_from_q``:

* VGGT frontend (:func:`vggt_bridge`): joint prior inference on the query window plus the
  retrieved frame; the prior's depths tie its frame to both submaps (camera-tied, as for
  consecutive submaps), and m_from_q = m_from_prior (q_from_prior)^-1.
* COLMAP frontend (:func:`colmap_bridge`): RootSIFT matches between the retrieved frame and
  the query frame; the retrieved keypoints are lifted to 3D with submap m's rendered depth,
  PnP + RANSAC (undistorted points, the query submap's calibration) places the query camera in
  m, and the rendered-depth ratios give the scale.

:func:`verify_loop` runs GNA in "verify" mode on the bridge and accepts the loop only if GNA
succeeds, L* <= tau_L, |log(s*/s0)| <= tau_s and the bridge's rotation is within
``max_rotation_deg`` of the sequential chain's. An accepted loop keeps the *bridge* transform
(not the GNA-refined one) as its pose-graph measurement.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np

from ..config import GNASettings, LoopSettings
from ..errors import AlignmentError, FrontendError
from ..geometry import Sim3, rotation_angle_deg, se3_inverse
from ..types import Frame, SubmapResult, WindowPrior
from .gna import GNAResult, gna_refine
from .camera_tied import camera_tied_from_views
from .pose_graph import Edge
from .retrieval import LoopCandidate, root_sift

log = logging.getLogger(__name__)


@dataclass
class BridgeResult:
    """An inter-submap Sim(3) from a loop bridge."""

    matched_from_query: Optional[Sim3]  # x_m = s R x_q + t (None when the bridge failed)
    source: str  # "vggt" | "colmap"
    query_frame: int  # local index in the query submap
    matched_frame: int  # local index in the matched submap
    num_matches: int = 0  # COLMAP bridge: putative matches
    num_inliers: int = 0  # COLMAP bridge: PnP inliers; VGGT bridge: depth pixels used
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.matched_from_query is not None


@dataclass
class LoopResult:
    """Everything about one loop candidate, for the pose graph and the report."""

    candidate: LoopCandidate
    bridge: BridgeResult
    gna: Optional[GNAResult]
    rotation_diff_deg: float  # angle between the bridge's and the sequential chain's rotation
    delta_s: float  # |log(s*/s0)| from GNA (nan when GNA did not run)
    loss: float  # L* from GNA
    accepted: bool
    reason: str  # why accepted / rejected
    edge: Optional[Edge] = None  # the pose-graph edge (bridge transform) when accepted
    checks: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        c = self.candidate
        return {"query_submap": c.query_submap, "query_frame": c.query_frame,
                "matched_submap": c.matched_submap, "matched_frame": c.matched_frame,
                "distance": c.distance, "bridge": self.bridge.source, "bridge_ok": self.bridge.ok,
                "bridge_inliers": self.bridge.num_inliers, "rotation_diff_deg": self.rotation_diff_deg,
                "delta_s": self.delta_s, "loss": self.loss, "accepted": self.accepted, "reason": self.reason,
                "gna": None if self.gna is None else self.gna.to_dict(), "checks": self.checks}


# ---------------------------------------------------------------------------
# Bridges
# ---------------------------------------------------------------------------
def _sample_depth(depth: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Nearest-pixel depth [N] at OpenCV pixel positions pts [N, 2] (0 outside)."""
    H, W = depth.shape
    x = np.round(pts[:, 0]).astype(np.int64)
    y = np.round(pts[:, 1]).astype(np.int64)
    ok = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    out = np.zeros(len(pts))
    out[ok] = depth[y[ok], x[ok]]
    return np.where(np.isfinite(out), out, 0.0)


def match_features(img_a: np.ndarray, img_b: np.ndarray, max_features: int = 2000,
                   ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Mutual-nearest RootSIFT matches with Lowe's ratio test between two RGB images.

    Returns pixel positions (OpenCV convention) [M, 2] in a and [M, 2] in b.
    """
    import cv2

    pa, da = root_sift(img_a, max_features)
    pb, db = root_sift(img_b, max_features)
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    bf = cv2.BFMatcher(cv2.NORM_L2)
    ab = bf.knnMatch(da, db, k=2)
    ba = bf.match(db, da)
    back = {m.queryIdx: m.trainIdx for m in ba}
    ia, ib = [], []
    for pair in ab:
        if len(pair) < 2:
            continue
        m, n = pair
        if m.distance < ratio * n.distance and back.get(m.trainIdx) == m.queryIdx:
            ia.append(m.queryIdx)
            ib.append(m.trainIdx)
    return pa[ia], pb[ib]


def colmap_bridge(query: SubmapResult, query_image: np.ndarray, query_frame: int,
                  matched: SubmapResult, matched_image: np.ndarray, matched_frame: int,
                  *, min_inliers: int = 30, reprojection_px: float = 3.0, max_features: int = 2000) -> BridgeResult:
    """Loop bridge from feature matching and absolute pose (the COLMAP frontend's bridge).

    ``query_image`` [H, W, 3]: the query submap's keyframe ``query_frame``;
    ``matched_image`` [H, W, 3]: the retrieved keyframe ``matched_frame`` of ``matched``.
    Both at the submaps' working resolution. Retrieved keypoints are lifted with
    ``matched.depth``; PnP uses the query keypoints undistorted by ``query.camera``.
    Returns the ``matched_from_query`` Sim(3), or a failed BridgeResult with the reason.
    """
    import cv2

    res = BridgeResult(None, "colmap", int(query_frame), int(matched_frame))
    pm, pq = match_features(matched_image, query_image, max_features)
    res.num_matches = len(pm)
    z = _sample_depth(np.asarray(matched.depth[matched_frame], np.float64), pm)
    ok = z > 0
    if ok.sum() < min_inliers:
        res.message = f"{int(ok.sum())} matches with depth (need {min_inliers})"
        return res
    pm, pq, z = pm[ok], pq[ok], z[ok]
    xy_m = matched.camera.unproject(pm)
    X_cam = np.concatenate([xy_m * z[:, None], z[:, None]], 1)
    world_from_cam = se3_inverse(np.asarray(matched.cam_from_world[matched_frame], np.float64))
    X_m = X_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    xy_q = query.camera.unproject(pq)
    f = 0.5 * (query.camera.fx + query.camera.fy)
    okp, rvec, tvec, inl = cv2.solvePnPRansac(
        X_m.astype(np.float64), xy_q.astype(np.float64), np.eye(3), None,
        reprojectionError=reprojection_px / f, iterationsCount=2000, confidence=0.999,
        flags=cv2.SOLVEPNP_EPNP)
    if not okp or inl is None or len(inl) < min_inliers:
        res.message = f"PnP found {0 if inl is None else len(inl)} inliers (need {min_inliers})"
        return res
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X_m[inl], xy_q[inl], np.eye(3), None, rvec, tvec)
    res.num_inliers = len(inl)
    R_qm = cv2.Rodrigues(rvec)[0]
    t_qm = tvec.ravel()
    # scale q_from_m from the query frame's rendered depth at the inlier keypoints
    z_m = (X_m[inl] @ R_qm.T + t_qm)[:, 2]
    z_q = _sample_depth(np.asarray(query.depth[query_frame], np.float64), pq[inl])
    okz = (z_q > 0) & (z_m > 0)
    if okz.sum() < max(5, min_inliers // 3):
        res.message = f"only {int(okz.sum())} PnP inliers have depth in the query frame"
        return res
    s = float(np.exp(np.median(np.log(z_q[okz]) - np.log(z_m[okz]))))
    T_q = np.asarray(query.cam_from_world[query_frame], np.float64)
    R_qQ, t_qQ = T_q[:3, :3], T_q[:3, 3]
    q_from_m = Sim3(s, R_qQ.T @ R_qm, R_qQ.T @ (s * t_qm - t_qQ))
    res.matched_from_query = q_from_m.inverse()
    res.message = f"{len(inl)}/{len(pm)} PnP inliers, scale {s:.4f}"
    return res


FrontendInfer = Callable[[list, np.ndarray], WindowPrior]


def vggt_bridge(infer: FrontendInfer, query_frames: Sequence[Frame], query_images: np.ndarray,
                query: SubmapResult, query_frame: int, retrieved: Frame, retrieved_image: np.ndarray,
                matched: SubmapResult, matched_frame: int) -> BridgeResult:
    """Loop bridge from joint prior inference on the query window plus the retrieved frame.

    ``infer(frames, images) -> WindowPrior`` is a frontend's ``infer`` (VGGT in the pipeline).
    ``query_frames`` / ``query_images`` [S, H, W, 3]: the query submap's keyframes;
    ``retrieved`` / ``retrieved_image`` [H, W, 3]: submap ``matched``'s keyframe ``matched_frame``.
    The prior's frame is tied to the query submap through ``query_frame`` and to the matched
    submap through the retrieved frame (rotation from the poses, scale from depth ratios,
    camera centres coincide). Returns ``matched_from_query``.
    """
    res = BridgeResult(None, "vggt", int(query_frame), int(matched_frame))
    frames = list(query_frames) + [retrieved]
    images = np.concatenate([np.asarray(query_images), np.asarray(retrieved_image)[None]], 0)
    try:
        prior = infer(frames, images)
    except FrontendError as e:
        res.message = f"joint inference failed: {e}"
        return res
    pos = {fi: k for k, fi in enumerate(prior.frame_indices)}
    q_idx = query.frame_indices[query_frame]
    if q_idx not in pos or retrieved.index not in pos:
        res.message = "the joint prior dropped the query or the retrieved frame"
        return res
    pq, pr = pos[q_idx], pos[retrieved.index]

    def prior_depth(k):
        d = np.asarray(prior.depth[k], np.float64).copy()
        if prior.valid is not None:
            d[~np.asarray(prior.valid[k], bool)] = 0.0
        return d

    try:
        q_from_p, _ = camera_tied_from_views(query.cam_from_world[query_frame], query.depth[query_frame],
                                             prior.cam_from_world[pq], prior_depth(pq))
        m_from_p, _ = camera_tied_from_views(matched.cam_from_world[matched_frame], matched.depth[matched_frame],
                                             prior.cam_from_world[pr], prior_depth(pr))
    except AlignmentError as e:
        res.message = f"cannot tie the joint prior to the submaps: {e}"
        return res
    res.matched_from_query = m_from_p @ q_from_p.inverse()
    res.num_inliers = int((prior_depth(pr) > 0).sum())
    res.message = "joint inference"
    return res


# ---------------------------------------------------------------------------
# Verification
# ---------------------------------------------------------------------------
def verify_loop(candidate: LoopCandidate, bridge: BridgeResult, matched: SubmapResult, query: SubmapResult,
                chain_matched_from_query: Optional[Sim3], gna_settings: GNASettings,
                loop_settings: LoopSettings) -> LoopResult:
    """Accept or reject a bridged loop candidate.

    ``matched`` (the reference, A) and ``query`` (the source, B) are the two submaps;
    ``chain_matched_from_query``: G_m^-1 G_q from the current (sequential) world_from_submap
    estimates, for the rotation-consistency check (None skips it).
    GNA runs in "verify" mode from the bridge (anchor views: the retrieved and the query
    frame). Accepted iff GNA succeeds, L* <= tau_L, |log(s*/s0)| <= tau_s and the rotation
    difference <= max_rotation_deg. The accepted edge carries the bridge transform.
    """
    nan = float("nan")
    if not bridge.ok:
        return LoopResult(candidate, bridge, None, nan, nan, nan, False, f"bridge failed: {bridge.message}")
    T = bridge.matched_from_query
    rot = nan
    if chain_matched_from_query is not None:
        rot = float(rotation_angle_deg(T.R.T @ chain_matched_from_query.R))
    gna = gna_refine(matched, query, T, T.s, gna_settings, "verify",
                     anchor_ref=bridge.matched_frame, anchor_src=bridge.query_frame)
    ds = gna.delta_log_scale if np.isfinite(gna.s_star) else nan
    checks = {"gna_success": bool(gna.success),
              "loss_ok": bool(np.isfinite(gna.loss) and gna.loss <= loop_settings.tau_L),
              "scale_ok": bool(np.isfinite(ds) and ds <= loop_settings.tau_s),
              "rotation_ok": bool(not np.isfinite(rot) or rot <= loop_settings.max_rotation_deg)}
    accepted = all(checks.values())
    if accepted:
        reason = (f"accepted: L*={gna.loss:.3f} <= {loop_settings.tau_L:g}, |log(s*/s0)|={ds:.3f} <= "
                  f"{loop_settings.tau_s:g}, rotation diff {rot:.1f} deg")
    else:
        failed = [k for k, v in checks.items() if not v]
        reason = (f"rejected ({', '.join(failed)}): L*={gna.loss:.3f}, |log(s*/s0)|={ds:.3f}, "
                  f"rotation diff {rot:.1f} deg" + (f"; {gna.message}" if gna.message else ""))
    edge = Edge(candidate.matched_submap, candidate.query_submap, T, kind="loop") if accepted else None
    log.info("loop %d <-> %d: %s", candidate.query_submap, candidate.matched_submap, reason)
    return LoopResult(candidate, bridge, gna, rot, ds, gna.loss, accepted, reason, edge, checks)
