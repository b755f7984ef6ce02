"""Dataclasses that the stages exchange.

Frames are identified by ``name``: their path relative to the input folder
(``frame_000123.png`` style names for video frames). Poses are ``cam_from_world``
[4, 4] float64 rigid transforms in OpenCV camera axes; within a submap "world"
is the submap's local frame (its first keyframe is the identity).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .camera import Camera
from .geometry import quat_wxyz_to_rotmat, rotmat_to_quat_wxyz


@dataclass(frozen=True)
class Frame:
    """One input frame."""

    index: int  # position in the input sequence (0-based, after stride)
    name: str  # path relative to the input folder (COLMAP image name)
    path: Optional[Path]  # file on disk (None for video frames)
    timestamp: float  # seconds (TUM) or the frame index when unknown
    video_index: Optional[int] = None  # frame number inside the video container


@dataclass
class WindowPrior:
    """A frontend's prior for one window of keyframes, at the working resolution.

    S = number of frames in the window; H, W = working resolution.
    """

    frame_indices: list[int]  # [S] indices into the input frame list
    names: list[str]  # [S] frame names
    images: np.ndarray  # [S, H, W, 3] float32 RGB in [0, 1]
    cam_from_world: np.ndarray  # [S, 4, 4] float64, window-local (first frame identity)
    K: np.ndarray  # [S, 3, 3] float64 per-frame intrinsics (OpenCV pixel convention)
    depth: np.ndarray  # [S, H, W] float32 z-depth (window units), 0 where unknown
    confidence: Optional[np.ndarray]  # [S, H, W] float32 (>0), None when unavailable
    valid: np.ndarray  # [S, H, W] bool, pixels whose depth is usable
    camera: Camera  # shared initial camera (K averaged, zero distortion)
    source: str = "unknown"  # which frontend produced it


@dataclass
class Gaussians:
    """A set of 3D Gaussians (the original 3DGS parameterisation).

    N Gaussians; K = (sh_degree + 1)^2 - 1 higher-order SH coefficients.
    """

    means: torch.Tensor  # [N, 3] metres (frame of the owner: submap or world)
    quats: torch.Tensor  # [N, 4] wxyz, unnormalised
    log_scales: torch.Tensor  # [N, 3] log standard deviations
    opacity_logits: torch.Tensor  # [N] logit of opacity
    sh_dc: torch.Tensor  # [N, 3] SH degree-0 coefficients
    sh_rest: torch.Tensor  # [N, K, 3] higher SH coefficients (K may be 0)
    observations: Optional[torch.Tensor] = None  # [N] how many training views saw each (for GNA)

    def __len__(self) -> int:
        return int(self.means.shape[0])

    def to(self, device) -> "Gaussians":
        f = lambda t: None if t is None else t.to(device)  # noqa: E731
        return Gaussians(f(self.means), f(self.quats), f(self.log_scales), f(self.opacity_logits),
                         f(self.sh_dc), f(self.sh_rest), f(self.observations))

    def detach(self) -> "Gaussians":
        f = lambda t: None if t is None else t.detach().clone()  # noqa: E731
        return Gaussians(f(self.means), f(self.quats), f(self.log_scales), f(self.opacity_logits),
                         f(self.sh_dc), f(self.sh_rest), f(self.observations))

    def subset(self, mask_or_index) -> "Gaussians":
        f = lambda t: None if t is None else t[mask_or_index]  # noqa: E731
        return Gaussians(f(self.means), f(self.quats), f(self.log_scales), f(self.opacity_logits),
                         f(self.sh_dc), f(self.sh_rest), f(self.observations))

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    def covariances(self) -> torch.Tensor:
        """[N, 3, 3] world covariances R S^2 R^T."""
        R = quat_wxyz_to_rotmat(self.quats)
        s2 = torch.exp(2 * self.log_scales)
        return R @ (s2[..., None] * R.transpose(-1, -2))

    def transformed(self, s: float, R: np.ndarray, t: np.ndarray) -> "Gaussians":
        """Apply x -> s R x + t: means move, rotations compose, log-scales add log s."""
        Rt = torch.as_tensor(R, dtype=self.means.dtype, device=self.means.device)
        tt = torch.as_tensor(t, dtype=self.means.dtype, device=self.means.device)
        means = s * self.means @ Rt.T + tt
        Rg = Rt @ quat_wxyz_to_rotmat(self.quats)
        quats = rotmat_to_quat_wxyz(Rg)
        return Gaussians(means, quats, self.log_scales + float(np.log(s)), self.opacity_logits.clone(),
                         self.sh_dc.clone(), self.sh_rest.clone(),
                         None if self.observations is None else self.observations.clone())

    @staticmethod
    def concatenate(parts: list["Gaussians"]) -> "Gaussians":
        obs = None
        if all(p.observations is not None for p in parts):
            obs = torch.cat([p.observations for p in parts])
        return Gaussians(*(torch.cat([getattr(p, n) for p in parts]) for n in
                           ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")),
                         observations=obs)

    def state_dict(self) -> dict[str, torch.Tensor]:
        d = {n: getattr(self, n).detach().cpu() for n in
             ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")}
        if self.observations is not None:
            d["observations"] = self.observations.detach().cpu()
        return d

    @classmethod
    def from_state_dict(cls, d: dict[str, torch.Tensor]) -> "Gaussians":
        return cls(d["means"], d["quats"], d["log_scales"], d["opacity_logits"], d["sh_dc"],
                   d["sh_rest"], d.get("observations"))


@dataclass
class SubmapResult:
    """The outcome of one submap's joint bundle adjustment (in the submap frame)."""

    index: int  # submap number (0-based)
    frame_indices: list[int]  # [S] keyframe indices into the input frame list
    names: list[str]  # [S]
    cam_from_world: np.ndarray  # [S, 4, 4] refined, submap frame (first frame identity)
    camera: Camera  # refined shared calibration (working resolution)
    gaussians: Gaussians  # in the submap frame
    exposure: np.ndarray  # [S, 2] (a, b): I' = exp(a) I + b
    depth: np.ndarray  # [S, H, W] float32 rendered expected depth after BA (0 = no coverage)
    prior_camera: Camera  # the frontend's initial calibration (for reports)
    loss_history: list[float] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    status: str = "ok"  # ok | degenerate (reported, still usable) | failed
    message: str = ""
