"""Camera-tied initialisation of the Sim(3) between two submaps that share an image.

Paper, "Gaussian-Native Alignment (GNA) for Submaps", camera-tied initialisation:
the shared image's two poses give the rotation R from the source frame B to the
reference frame A, identity-pixel depth correspondences give the initial scale s0,
and the two camera centres c_A, c_B give the translation t0 = c_A - s0 R c_B.
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np

from ..errors import AlignmentError
from ..geometry import Sim3
from ..types import SubmapResult

log = logging.getLogger(__name__)

MIN_SHARED_PIXELS = 50  # pixels with depth in both views that a depth-ratio scale needs


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """[3] centre (in the pose's world frame) of a [4, 4] cam_from_world."""
    T = np.asarray(cam_from_world, dtype=np.float64)
    return -T[:3, :3].T @ T[:3, 3]


def _log_depth_ratios(depth_a: np.ndarray, depth_b: np.ndarray) -> np.ndarray:
    """log(depth_a / depth_b) over the pixels valid (> 0, finite) in both [H, W] maps;
    ``depth_b`` is resampled (nearest) to ``depth_a``'s grid when the sizes differ."""
    da = np.asarray(depth_a, dtype=np.float64)
    db = np.asarray(depth_b, dtype=np.float64)
    if da.ndim != 2 or db.ndim != 2:
        raise AlignmentError(f"expected two [H, W] depth maps, got {da.shape} and {db.shape}")
    if da.shape != db.shape:
        import cv2

        db = cv2.resize(db, (da.shape[1], da.shape[0]), interpolation=cv2.INTER_NEAREST)
    valid = np.isfinite(da) & np.isfinite(db) & (da > 0) & (db > 0)
    return np.log(da[valid]) - np.log(db[valid])


def _median_scale(log_ratios: np.ndarray, min_pixels: int) -> tuple[float, int]:
    """exp(median) of per-pixel log depth ratios, and their number (>= ``min_pixels``)."""
    n = int(log_ratios.size)
    if n < min_pixels:
        raise AlignmentError(
            f"only {n} pixels have depth in both views (need {min_pixels}); "
            "the shared image is not covered by both submaps' Gaussians")
    return float(np.exp(np.median(log_ratios))), n


def depth_ratio_scale(depth_a: np.ndarray, depth_b: np.ndarray,
                      min_pixels: int = MIN_SHARED_PIXELS) -> tuple[float, int]:
    """Robust scale ``s`` with depth_a ~ s depth_b over pixels valid (> 0) in both.

    ``depth_a``, ``depth_b``: [H, W] z-depth of the same image in two frames (any units).
    Returns the median of the per-pixel ratios (taken in log space, so it is symmetric:
    swapping a and b gives 1/s) and the number of pixels used. When the two maps have
    different sizes, ``depth_b`` is resampled (nearest) to ``depth_a``'s grid.
    """
    return _median_scale(_log_depth_ratios(depth_a, depth_b), min_pixels)


def camera_tied_from_views(cam_from_a: np.ndarray, depth_a: np.ndarray,
                           cam_from_b: np.ndarray, depth_b: np.ndarray) -> tuple[Sim3, float]:
    """``a_from_b`` Sim(3) from one image seen in two frames a and b.

    ``cam_from_a``, ``cam_from_b``: [4, 4] the image's rigid pose in frame a resp. b;
    ``depth_a``, ``depth_b``: [H, W] its z-depth in a's resp. b's units (0 = unknown).
    Rotation R = R_a^T R_b, s0 = median depth ratio, t0 = c_a - s0 R c_b.
    Returns (a_from_b, s0).
    """
    return camera_tied_from_shared_views([cam_from_a], [depth_a], [cam_from_b], [depth_b])


def camera_tied_from_shared_views(cams_a: Sequence[np.ndarray], depths_a: Sequence[np.ndarray],
                                  cams_b: Sequence[np.ndarray], depths_b: Sequence[np.ndarray]
                                  ) -> tuple[Sim3, float]:
    """``a_from_b`` Sim(3) from several images each seen in both frames a and b.

    The camera-tied rule pooled over the shared images: R is the chordal mean of the
    per-image rotations R_a,i^T R_b,i (with one image, R_a^T R_b itself), s0 the median depth
    ratio over all their pixels (:func:`depth_ratio_scale`), and t0 the mean of
    c_a,i - s0 R c_b,i, so the shared camera centres coincide in the least-squares sense.
    Returns (a_from_b, s0).
    """
    if not cams_a or len(cams_a) != len(cams_b):
        raise AlignmentError(f"need the same number (>= 1) of shared images in both frames, "
                             f"got {len(cams_a)} and {len(cams_b)}")
    Ta = [np.asarray(T, dtype=np.float64) for T in cams_a]
    Tb = [np.asarray(T, dtype=np.float64) for T in cams_b]
    rots = [a[:3, :3].T @ b[:3, :3] for a, b in zip(Ta, Tb)]
    if len(rots) == 1:
        R = rots[0]
    else:  # the rotation nearest (Frobenius) to the mean of the per-image rotations
        U, _, Vt = np.linalg.svd(np.mean(rots, axis=0))
        R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    s0, _ = _median_scale(np.concatenate([_log_depth_ratios(a, b) for a, b in zip(depths_a, depths_b)]),
                          MIN_SHARED_PIXELS)
    t0 = np.mean([camera_center(a) - s0 * R @ camera_center(b) for a, b in zip(Ta, Tb)], axis=0)
    return Sim3(s0, R, t0), s0


def shared_frames(ref: SubmapResult, src: SubmapResult) -> list[tuple[int, int]]:
    """(local index in ref, local index in src) of every keyframe both submaps contain,
    in ref's order (with overlap O = 1: ref's last and src's first keyframe)."""
    pos_src = {fi: k for k, fi in enumerate(src.frame_indices)}
    return [(k, pos_src[fi]) for k, fi in enumerate(ref.frame_indices) if fi in pos_src]


def find_shared_frames(ref: SubmapResult, src: SubmapResult) -> tuple[int, int]:
    """Local indices (in ref, in src) of the keyframe both submaps contain.

    With overlap O = 1 this is ref's last and src's first keyframe; when several are
    shared the latest in ref is taken.
    """
    pairs = shared_frames(ref, src)
    if not pairs:
        raise AlignmentError(f"submaps {ref.index} and {src.index} share no keyframe "
                             f"(ref frames {ref.frame_indices[:3]}..., src frames {src.frame_indices[:3]}...)")
    return pairs[-1]


def camera_tied_init(ref: SubmapResult, src: SubmapResult, shared_ref: int | None = None,
                     shared_src: int | None = None) -> tuple[Sim3, float]:
    """Camera-tied ``ref_from_src`` Sim(3) of two submaps sharing keyframes.

    ``shared_ref`` / ``shared_src``: one shared keyframe's local index in ``ref`` / ``src``.
    When both are None, every keyframe the two submaps share is used
    (:func:`camera_tied_from_shared_views`; with overlap O = 1 that is the one overlap
    keyframe). Uses the BA poses ``cam_from_world`` (submap frames) and rendered depths
    ``SubmapResult.depth`` [S, H, W] of those images.
    Returns (ref_from_src, s0): x_ref = s0 R x_src + t0 with t0 = c_ref - s0 R c_src,
    so the shared camera centres coincide.
    """
    if shared_ref is None and shared_src is None:
        pairs = shared_frames(ref, src) or [find_shared_frames(ref, src)]  # the latter raises
    elif shared_ref is None or shared_src is None:
        a, b = find_shared_frames(ref, src)
        pairs = [(a if shared_ref is None else shared_ref, b if shared_src is None else shared_src)]
    else:
        pairs = [(shared_ref, shared_src)]
    sim, s0 = camera_tied_from_shared_views([ref.cam_from_world[a] for a, _ in pairs],
                                            [ref.depth[a] for a, _ in pairs],
                                            [src.cam_from_world[b] for _, b in pairs],
                                            [src.depth[b] for _, b in pairs])
    log.debug("camera-tied init submap %d <- %d from %d shared keyframe(s): s0 = %.4f",
              ref.index, src.index, len(pairs), s0)
    return sim, s0
