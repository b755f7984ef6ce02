"""Window priors cut from one sparse model, and the windows themselves grouped by covisibility.

With a photo collection the poses and the camera come from one global SfM
(:func:`~colmap_vggtgs.sfm.photos.map_photos`). Its photos are split into windows of photos that
see the same points (:func:`covisible_windows`), and each window's prior is cut from the model
(:class:`ModelPriors`): poses window-local (first photo the identity, median sparse depth 1),
the model's camera with its distortion at the working resolution, and the sparse depth of the
model's points at their keypoints. The transform that puts each submap back into the model's
world is known exactly (:meth:`ModelPriors.world_from_submap`), so the submaps need no alignment.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Sequence

import numpy as np

from ..errors import FrontendError
from ..frontend.base import Frontend, build_prior
from ..geometry import Sim3
from ..types import Frame, WindowPrior
from .model import SparseModel

log = logging.getLogger(__name__)

PRIOR_SOURCE = "sfm"  # a prior whose poses a global SfM has adjusted (the Gaussian BA holds them)


def covisible_windows(model: SparseModel, size: int, min_size: int = 2) -> list[list[int]]:
    """The registered frames split into windows of at most ``size`` frames that share points.

    Greedy: a window starts at the remaining frame that observes the most points and grows by
    the remaining frame sharing the most points with it. A window left with fewer than
    ``min_size`` frames joins the window it shares most with. Frames in each window sorted.
    """
    frames = model.registered
    if len(frames) <= size:
        return [frames] if frames else []
    rec = model.reconstruction
    img_of = model.image_of_frame()
    pts = {fi: {int(p.point3D_id) for p in rec.images[img_of[fi]].points2D if p.has_point3D()} for fi in frames}
    idx = {fi: k for k, fi in enumerate(frames)}
    shared = np.zeros((len(frames), len(frames)))
    for a in frames:
        for b in frames:
            if idx[b] > idx[a]:
                shared[idx[a], idx[b]] = shared[idx[b], idx[a]] = len(pts[a] & pts[b])
    remaining = set(frames)
    windows: list[list[int]] = []
    while remaining:
        seed = max(sorted(remaining), key=lambda fi: len(pts[fi]))
        group = [seed]
        remaining.discard(seed)
        while len(group) < size and remaining:
            cand = sorted(remaining)
            gain = [shared[idx[c], [idx[g] for g in group]].sum() for c in cand]
            nxt = cand[int(np.argmax(gain))]
            group.append(nxt)
            remaining.discard(nxt)
        windows.append(sorted(group))
    small = [w for w in windows if len(w) < min_size]
    windows = [w for w in windows if len(w) >= min_size]
    for w in small:
        if not windows:
            windows.append(w)
            continue
        best = max(range(len(windows)), key=lambda k: shared[[idx[f] for f in w]][:, [idx[g] for g in windows[k]]].sum())
        windows[best] = sorted(windows[best] + w)
    return windows


def sparse_depth(shape: tuple[int, int], xy: np.ndarray, z: np.ndarray, conf: np.ndarray, splat: int = 3
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Depth and confidence maps [H, W] from sparse samples: each sample's depth ``z`` [P] is
    written at its pixel ``xy`` [P, 2] (OpenCV convention) over a ``splat x splat``
    neighbourhood; where splats overlap the nearest depth wins. Unset pixels: depth inf, conf 0."""
    H, W = shape
    depth = np.full((H, W), np.inf, np.float32)
    confidence = np.zeros((H, W), np.float32)
    ok = z > 0
    if not ok.any():
        return depth, confidence
    xy, z, conf = xy[ok], z[ok].astype(np.float32), conf[ok].astype(np.float32)
    r = splat // 2
    off = np.arange(-r, r + 1)
    dy, dx = (a.ravel() for a in np.meshgrid(off, off, indexing="ij"))
    px = (np.round(xy[:, 0]).astype(int)[:, None] + dx[None]).ravel()
    py = (np.round(xy[:, 1]).astype(int)[:, None] + dy[None]).ravel()
    zz = np.repeat(z, len(dx))
    cc = np.repeat(conf, len(dx))
    inside = (px >= 0) & (px < W) & (py >= 0) & (py < H)
    px, py, zz, cc = px[inside], py[inside], zz[inside], cc[inside]
    np.minimum.at(depth, (py, px), zz)
    win = zz == depth[py, px]
    confidence[py[win], px[win]] = cc[win]
    return depth, confidence


class ModelPriors(Frontend):
    """A frontend whose priors are cut from one :class:`SparseModel` (see the module doc).

    ``working_size``: (W, H) of the window images the scheduler passes in; ``splat``: each
    observation's depth is written over a splat x splat neighbourhood (1: its pixel alone, one
    Gaussian per measured keypoint at most; a photo SfM observes thousands per photo)."""

    name = PRIOR_SOURCE

    def __init__(self, model: SparseModel, working_size: tuple[int, int], splat: int = 1) -> None:
        self.model = model
        self.working_size = (int(working_size[0]), int(working_size[1]))
        self.splat = int(splat)
        self._poses = model.cam_from_world()

    def infer(self, frames: list[Frame], images: np.ndarray) -> WindowPrior:
        images = np.asarray(images)
        S, H, W = images.shape[:3]
        if (W, H) != self.working_size:
            raise FrontendError(f"sfm priors: window images are {W}x{H}, expected {self.working_size}")
        missing = [f.name for f in frames if f.index not in self._poses]
        if missing:
            raise FrontendError(f"sfm priors: frames without a pose in the model: {', '.join(missing[:5])}")
        sx, sy = W / self.model.image_size[0], H / self.model.image_size[1]
        cam = self.model.camera.scaled(W, H)
        T = np.stack([self._poses[f.index] for f in frames])
        depth = np.zeros((S, H, W), np.float32)
        conf = np.zeros((S, H, W), np.float32)
        for j, f in enumerate(frames):
            xy, ids, z, err = self.model.observations(f.index)
            # pixel-area convention: centres scale about -0.5
            xy_w = np.stack([(xy[:, 0] + 0.5) * sx - 0.5, (xy[:, 1] + 0.5) * sy - 0.5], 1) if len(xy) else xy
            c = np.sqrt(self.model.track_lengths(ids)) / (1.0 + np.maximum(err, 0.0)) if len(ids) else err
            d, cf = sparse_depth((H, W), xy_w, z, c, self.splat)
            depth[j], conf[j] = d, cf
        valid = np.isfinite(depth)
        if not valid.any():
            raise FrontendError("sfm priors: the window's photos observe no triangulated point")
        unit = self.unit([f.index for f in frames])
        depth = np.where(valid, depth / unit, 0.0).astype(np.float32)
        T_unit = T.copy()
        T_unit[:, :3, 3] /= unit
        K = np.broadcast_to(cam.K(), (S, 3, 3)).copy()
        prior = build_prior(frames, images, T_unit, K, depth, np.where(valid, conf, 1e-6), valid,
                            source=PRIOR_SOURCE)
        return dataclasses.replace(prior, camera=cam)  # the model's distortion, not zero

    def unit(self, frame_indices: Sequence[int]) -> float:
        """The window's unit of length: the median camera depth of its photos' observations."""
        z = np.concatenate([self.model.observations(int(fi))[2] for fi in frame_indices])
        z = z[z > 0]
        if not len(z):
            raise FrontendError("sfm priors: the window's photos observe no triangulated point")
        return float(np.median(z))

    def world_from_submap(self, frame_indices: Sequence[int]) -> Sim3:
        """x_world = s R x_submap + t for the submap whose window starts at ``frame_indices[0]``:
        the submap frame is that photo's camera frame in window units."""
        T0 = self._poses[int(frame_indices[0])]
        unit = self.unit(frame_indices)
        R0, t0 = T0[:3, :3], T0[:3, 3]
        return Sim3(unit, R0.T, -R0.T @ t0)
