"""Trajectory metrics: association, ATE after Sim(3)/SE(3) Umeyama alignment, RPE.

The definitions follow evo (``evo_ape tum GT EST -as`` and ``evo_rpe``):

* association: for every timestamp of the *shorter* trajectory, the nearest
  timestamp of the longer one, kept when ``|dt| <= max_dt``;
* ATE: the estimated positions are aligned to the ground truth with Umeyama
  (``gt ~ s R est + t``; SE(3): s = 1) and the RMSE of the position errors is
  reported (evo's APE, translation part);
* RPE at ``delta`` frames (over associated pairs, after applying the alignment's
  scale): ``E_i = (Q_i^-1 Q_{i+d})^-1 (P_i^-1 P_{i+d})`` with Q ground truth and
  P estimate, camera-to-world; translation error ``|t(E_i)|`` (m) and rotation
  error ``angle(R(E_i))`` (degrees), both as RMSE over i.

Poses are camera-to-world ``world_from_cam`` [N, 4, 4] (what TUM files hold).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import EvaluationError
from ..geometry import Sim3, umeyama

ALIGNMENTS = ("sim3", "se3", "none")


def associate(stamps_est: np.ndarray, stamps_gt: np.ndarray, max_dt: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Match timestamps as evo does. Returns index arrays ``(i_est, i_gt)`` of equal length.

    For every timestamp of the shorter list, the nearest of the longer one is
    taken when within ``max_dt`` seconds.
    """
    a = np.asarray(stamps_est, dtype=np.float64).reshape(-1)
    b = np.asarray(stamps_gt, dtype=np.float64).reshape(-1)
    swap = len(b) < len(a)  # iterate over the shorter list
    short, long_ = (b, a) if swap else (a, b)
    if len(short) == 0 or len(long_) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(long_, kind="stable")
    ls = long_[order]
    pos = np.clip(np.searchsorted(ls, short), 1, len(ls) - 1) if len(ls) > 1 else np.zeros(len(short), int)
    if len(ls) > 1:
        left, right = pos - 1, pos
        pick = np.where(np.abs(ls[left] - short) <= np.abs(ls[right] - short), left, right)
    else:
        pick = pos
    j = order[pick]
    ok = np.abs(long_[j] - short) <= max_dt
    i_short = np.nonzero(ok)[0]
    i_long = j[ok]
    return (i_long, i_short) if swap else (i_short, i_long)


@dataclass
class TrajectoryMetrics:
    """ATE/RPE of an estimated trajectory against ground truth (metres, degrees)."""

    ate_rmse_m: float
    ate_mean_m: float
    ate_median_m: float
    ate_max_m: float
    scale: float  # s of gt_from_est (1 for se3 / none)
    alignment: str
    gt_from_est: Sim3
    num_matched: int
    gt_extent_m: float  # largest side of the matched GT positions' bounding box
    rpe_trans_m: float  # RMSE over pairs (delta frames apart)
    rpe_rot_deg: float
    rpe_delta: int
    num_rpe_pairs: int
    errors_m: np.ndarray  # [num_matched] per-pose position errors after alignment

    def to_dict(self) -> dict:
        return {"ate_rmse_m": self.ate_rmse_m, "ate_mean_m": self.ate_mean_m,
                "ate_median_m": self.ate_median_m, "ate_max_m": self.ate_max_m, "scale": self.scale,
                "alignment": self.alignment, "num_frames_matched": self.num_matched,
                "gt_extent_m": self.gt_extent_m, "rpe_trans_m": self.rpe_trans_m,
                "rpe_rot_deg": self.rpe_rot_deg, "rpe_delta": self.rpe_delta,
                "num_rpe_pairs": self.num_rpe_pairs, "gt_from_est": self.gt_from_est.to_dict()}


def align_positions(est_xyz: np.ndarray, gt_xyz: np.ndarray, alignment: str = "sim3") -> Sim3:
    """``gt_from_est`` by Umeyama on [N, 3] positions (sim3: with scale; se3: rigid; none: identity)."""
    if alignment not in ALIGNMENTS:
        raise EvaluationError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
    if alignment == "none":
        return Sim3()
    if len(est_xyz) < 3:
        raise EvaluationError(f"alignment needs at least 3 matched poses, got {len(est_xyz)}")
    return umeyama(est_xyz, gt_xyz, with_scale=(alignment == "sim3"))


def ate(est_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray, alignment: str = "sim3"):
    """ATE of matched pose pairs [N, 4, 4]. Returns ``(rmse, errors [N], gt_from_est)``."""
    pe = np.asarray(est_world_from_cam)[:, :3, 3]
    pg = np.asarray(gt_world_from_cam)[:, :3, 3]
    S = align_positions(pe, pg, alignment)
    err = np.linalg.norm(pg - S.apply(pe), axis=1)
    return float(np.sqrt(np.mean(err ** 2))), err, S


def _rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angles of [..., 3, 3] rotations (atan2 form: accurate near 0, unlike arccos)."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.linalg.norm(w, axis=-1) / 2.0
    return np.degrees(np.arctan2(s, c))


def rpe(est_world_from_cam: np.ndarray, gt_world_from_cam: np.ndarray, delta: int = 1,
        scale: float = 1.0) -> tuple[float, float, int]:
    """RPE (RMSE translation m, RMSE rotation deg, number of pairs) over matched
    pose pairs [N, 4, 4], ``delta`` poses apart; estimate translations scaled by ``scale``."""
    if delta < 1:
        raise EvaluationError(f"RPE delta must be >= 1 frame, got {delta}")
    P = np.array(est_world_from_cam, dtype=np.float64, copy=True)
    P[:, :3, 3] *= scale
    Q = np.asarray(gt_world_from_cam, dtype=np.float64)
    n = len(P) - delta
    if n < 1:
        return float("nan"), float("nan"), 0
    rel_p = np.linalg.inv(P[:-delta]) @ P[delta:]
    rel_q = np.linalg.inv(Q[:-delta]) @ Q[delta:]
    E = np.linalg.inv(rel_q) @ rel_p
    t_err = np.linalg.norm(E[:, :3, 3], axis=1)
    r_err = _rotation_angle_deg(E[:, :3, :3])
    return float(np.sqrt(np.mean(t_err ** 2))), float(np.sqrt(np.mean(r_err ** 2))), int(n)


def evaluate_trajectory(est_stamps: np.ndarray, est_world_from_cam: np.ndarray, gt_stamps: np.ndarray,
                        gt_world_from_cam: np.ndarray, alignment: str = "sim3", delta: int = 1,
                        max_dt: float = 0.02) -> TrajectoryMetrics:
    """Associate, align and measure. Raises :class:`EvaluationError` when fewer
    than 3 poses associate."""
    ie, ig = associate(est_stamps, gt_stamps, max_dt)
    if len(ie) < 3:
        raise EvaluationError(
            f"only {len(ie)} estimated pose(s) have a ground-truth timestamp within {max_dt * 1000:.0f} ms "
            f"(estimate {np.min(est_stamps):.3f}..{np.max(est_stamps):.3f}, ground truth "
            f"{np.min(gt_stamps):.3f}..{np.max(gt_stamps):.3f}); check the timestamps or use "
            "--gt-timestamps index")
    # Keep time order (RPE pairs consecutive matched poses).
    order = np.argsort(np.asarray(est_stamps)[ie], kind="stable")
    ie, ig = ie[order], ig[order]
    P, Q = np.asarray(est_world_from_cam)[ie], np.asarray(gt_world_from_cam)[ig]
    rmse, err, S = ate(P, Q, alignment)
    # RPE uses the alignment's scale; a global rotation/translation does not change relative poses.
    rt, rr, npairs = rpe(P, Q, delta, S.s)
    extent = float(np.ptp(Q[:, :3, 3], axis=0).max())
    return TrajectoryMetrics(
        ate_rmse_m=rmse, ate_mean_m=float(err.mean()), ate_median_m=float(np.median(err)),
        ate_max_m=float(err.max()), scale=float(S.s), alignment=alignment, gt_from_est=S,
        num_matched=int(len(ie)), gt_extent_m=extent, rpe_trans_m=rt, rpe_rot_deg=rr, rpe_delta=int(delta),
        num_rpe_pairs=npairs, errors_m=err)
