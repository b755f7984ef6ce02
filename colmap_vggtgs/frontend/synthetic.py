"""Priors from synthetic ground truth, optionally perturbed like a real network's.

Used by the BA, alignment and pipeline tests in place of VGGT: exact (or controlled)
poses, intrinsics and depth for a :class:`~colmap_vggtgs.synthetic.SyntheticSequence`.

Perturbation model (:class:`PriorPerturbation`), per window:

* K: ``fx, fy`` times ``focal_scale``; ``cx += pp_offset_frac * W``,
  ``cy += pp_offset_frac * H``; the prior has zero distortion (the GT lens distortion
  is what BA must recover);
* window scale: the window-local poses' translations and the depth are multiplied
  by ``window_scale`` (an arbitrary unit, as a network's); depth additionally by
  ``1 + depth_scale_err`` (a depth/pose scale inconsistency) and per pixel by
  ``1 + depth_noise * N(0, 1)`` (clipped at 0.5);
* poses (all but the window's first frame, which stays the identity): a left
  rotation about a random axis by ``N(0, rot_noise_deg)`` degrees and a translation
  offset ``N(0, trans_noise)`` per axis (window units after ``window_scale``); with
  ``pose_noise="fixed"`` exactly ``rot_noise_deg`` degrees and a ``trans_noise`` offset in a
  random direction (every frame off by the stated amount, no outliers).

Noise is drawn from ``numpy.random.default_rng((seed, first frame index))``, so
each window's noise is deterministic and different windows differ.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional, get_args

import numpy as np

from ..errors import FrontendError
from ..types import Frame, WindowPrior
from .base import Frontend, build_prior, check_window, make_window_local


PoseNoise = Literal["gaussian", "fixed"]


@dataclass
class PriorPerturbation:
    """How far a synthetic prior departs from the ground truth (see module docstring)."""

    focal_scale: float = 1.0  # fx, fy multiplied by this (e.g. 1.08)
    pp_offset_frac: float = 0.0  # principal point offset as a fraction of W (x) and H (y), e.g. 0.03
    rot_noise_deg: float = 0.0  # std of the per-frame rotation error (degrees)
    trans_noise: float = 0.0  # std of the per-axis translation error (window units)
    depth_scale_err: float = 0.0  # depth multiplied by 1 + this relative to the poses (e.g. 0.05)
    depth_noise: float = 0.0  # per-pixel relative depth noise std
    window_scale: float = 1.0  # unit of the window (translations and depth multiplied by it)
    pose_noise: PoseNoise = "gaussian"  # "gaussian": the std above; "fixed": every frame off by exactly that much
    seed: int = 0

    def __post_init__(self) -> None:
        if self.focal_scale <= 0 or self.window_scale <= 0:
            raise ValueError("focal_scale and window_scale must be > 0")
        if min(self.rot_noise_deg, self.trans_noise, self.depth_noise) < 0:
            raise ValueError("noise levels must be >= 0")
        if self.pose_noise not in get_args(PoseNoise):
            raise ValueError(f"pose_noise must be 'gaussian' or 'fixed', got {self.pose_noise!r}")
        if self.depth_scale_err <= -1:
            raise ValueError("depth_scale_err must be > -1")


def _random_rotation(rng: np.random.Generator, std_deg: float, fixed: bool = False) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(std_deg if fixed else rng.normal() * std_deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


class GroundTruthFrontend(Frontend):
    """Frontend that reads poses, K and depth of a synthetic sequence.

    ``sequence``: a SyntheticSequence (``images``, ``depth``, ``cam_from_world``,
    ``camera``); frames are looked up by ``Frame.index``. The window images passed to
    :meth:`infer` must be at the sequence's resolution.
    """

    name = "synthetic"

    def __init__(self, sequence, perturb: Optional[PriorPerturbation] = None):
        self.sequence = sequence
        self.perturb = perturb or PriorPerturbation()

    def infer(self, frames: list[Frame], images: np.ndarray) -> WindowPrior:
        S, H, W = check_window(frames, images)
        seq = self.sequence
        if (H, W) != seq.depth.shape[1:]:
            raise FrontendError(f"synthetic frontend: window images are {W}x{H}, the sequence "
                                f"is {seq.depth.shape[2]}x{seq.depth.shape[1]}")
        idx = np.array([f.index for f in frames])
        if idx.min() < 0 or idx.max() >= len(seq.depth):
            raise FrontendError(f"synthetic frontend: frame index out of range 0..{len(seq.depth) - 1}")
        p = self.perturb
        rng = np.random.default_rng((p.seed, int(idx[0])))

        T = make_window_local(seq.cam_from_world[idx])
        T[:, :3, 3] *= p.window_scale
        for i in range(1, S):
            if p.rot_noise_deg > 0:
                dR = _random_rotation(rng, p.rot_noise_deg, fixed=p.pose_noise == "fixed")
                T[i, :3, :3] = dR @ T[i, :3, :3]
                T[i, :3, 3] = dR @ T[i, :3, 3]
            if p.trans_noise > 0:
                d = rng.normal(size=3)
                T[i, :3, 3] += (d / np.linalg.norm(d) if p.pose_noise == "fixed" else d) * p.trans_noise

        cam = seq.camera
        K = np.array([[cam.fx * p.focal_scale, 0, cam.cx + p.pp_offset_frac * W],
                      [0, cam.fy * p.focal_scale, cam.cy + p.pp_offset_frac * H],
                      [0, 0, 1]], dtype=np.float64)
        K = np.repeat(K[None], S, axis=0)

        depth = seq.depth[idx].astype(np.float64) * p.window_scale * (1.0 + p.depth_scale_err)
        if p.depth_noise > 0:
            depth *= np.clip(1.0 + p.depth_noise * rng.normal(size=depth.shape), 0.5, None)
        valid = seq.depth[idx] > 0
        depth = np.where(valid, depth, 0.0).astype(np.float32)
        confidence = np.where(valid, 1.0, 1e-6).astype(np.float32)
        return build_prior(frames, images, T, K, depth, confidence, valid, source=self.name)
