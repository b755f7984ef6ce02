"""Joint refinement of a finished Gaussian map with its poses and shared OPENCV camera.

:func:`refine_map` takes the merged map (``OUT/gaussians.ply``, world frame of ``OUT/sparse/0``),
the run's posed images split into training and held-out views, and the exported shared camera,
and optimises on the training views, through this package's renderer
(:func:`colmap_vggtgs.render.render`: the OPENCV model with analytic calibration Jacobians, on
the original distorted images):

* the Gaussians as the 3DGS trainer does (:func:`.trainer.train_splats`: its losses, learning
  rates and densification; the SH degree raised from the map's to ``sh_degree``, no opacity
  reset, the mean learning rate decaying over the refinement);
* optionally the training poses: left-multiplicative SE(3) increments on ``cam_from_world``,
  rotation in radians and translation in units of the scene scale, the first training pose
  fixed (it holds the gauge, with the held-out poses);
* optionally the shared camera (log focal, principal point, bounded distortion,
  :class:`colmap_vggtgs.render.parameterization.CalibrationParameters`; k3 stays 0 for an
  OPENCV camera, which has none).

Poses and camera wait ``geometry_start`` iterations (a map whose colours are not yet refit
would pull them), then follow with learning rates that decay to ``geometry_lr_final_factor``.
The held-out views are never trained on; they are rendered with their exported poses (held) and
the refined camera before and after (PSNR / SSIM). The export stage can call :func:`refine_map`
with its in-memory views; ``colmap-vggtgs nvs OUT --ply`` calls it on a finished run.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import torch

from ..camera import Camera
from ..errors import ConfigError, InputError
from ..types import Gaussians
from .dataset import SplatView, camera_extent
from .trainer import SplatEvaluation, SplatTrainSettings, ViewGeometry, evaluate_splats, train_splats

log = logging.getLogger(__name__)


@dataclass
class RefineSettings:
    """Settings of :func:`refine_map`."""

    iters: int = 3000  # 0: only measure the map
    align_colors: bool = True  # first fit a per-channel gain and offset of the map's colours (see align_colors)
    sh_degree: int = 3  # SH degree reached (raised every gaussians.sh_degree_interval iterations)
    densify: bool = True  # DefaultStrategy clone / split / prune during the first half
    optimize_poses: bool = True
    optimize_camera: bool = True
    optimize_distortion: bool = True  # with optimize_camera
    geometry_start: int = 200  # iterations before poses and camera move
    lr_rotation: float = 1e-4  # rad per Adam step
    lr_translation: float = 1e-4  # scene-scale units per Adam step
    lr_focal: float = 1e-4  # on log focal
    lr_pp: float = 1e-2  # px
    lr_dist: float = 1e-4  # on the bounded distortion's rho
    geometry_lr_final_factor: float = 0.1  # poses' and camera's learning rates decay to this fraction
    s_k: float = 2.0  # distortion bounds, as the BA's
    s_p: float = 0.05
    projection: str = "auto"  # auto (triton on CUDA, else analytic) | analytic | reference
    max_gaussians: int = 0  # stop densifying beyond this many (0: no cap)
    seed: int = 0
    gaussians: SplatTrainSettings = field(default_factory=SplatTrainSettings)  # 3DGS learning rates etc.

    def validate(self) -> None:
        if self.iters < 0:
            raise ConfigError(f"refinement iterations must be >= 0, got {self.iters}")
        if not 0 <= self.sh_degree <= 3:
            raise ConfigError(f"sh_degree must be 0..3, got {self.sh_degree}")
        if self.projection not in ("auto", "analytic", "reference", "triton"):
            raise ConfigError(f"projection must be auto, analytic, reference or triton, got {self.projection!r}")
        if not 0 < self.geometry_lr_final_factor <= 1:
            raise ConfigError("geometry_lr_final_factor must be in (0, 1]")

    def splat_settings(self, start_degree: int) -> SplatTrainSettings:
        """The trainer's settings for this refinement (renderer 'project', densify in the first half).

        ``start_degree``: the map's SH degree, where the SH schedule starts."""
        g = self.gaussians
        interval = g.sh_degree_interval
        return dataclasses.replace(
            g, iters=max(self.iters, 1), sh_degree=max(self.sh_degree, start_degree), renderer="project",
            # densify over the first half, at least ~10 rounds: 3000 iterations -> 300..1500 every 100
            projection=self.projection, densify=self.densify, refine_stop=self.iters // 2 + 1,
            refine_start=min(g.refine_start, self.iters // 10), reset_every=0,
            refine_every=max(1, min(g.refine_every, self.iters // 20)),
            lr_means_decay_steps=max(self.iters, 1), max_gaussians=self.max_gaussians, seed=self.seed,
            sh_degree_interval=interval, sh_start=start_degree)


@dataclass
class RefineResult:
    """What :func:`refine_map` measured and produced."""

    before: SplatEvaluation  # held-out views, the map as given
    after: Optional[SplatEvaluation]  # held-out views after the refinement (None: iters 0)
    after_color_alignment: Optional[SplatEvaluation]  # held-out views after the colour fit alone (None: off)
    color_gain: list[float]  # [3] applied per channel (1 when off)
    color_offset: list[float]  # [3]
    gaussians: Gaussians  # refined (the input when iters 0), world frame, CPU
    sh_degree: int
    camera_before: Camera  # at the model's image size
    camera_after: Camera
    cam_from_world_after: dict[str, np.ndarray]  # training views' refined poses [4, 4]
    rotation_change_deg: float  # mean over the training views
    translation_change: float  # mean, world units
    num_gaussians_before: int
    train_seconds: float
    iters: int
    device: str
    num_train_views: int
    num_test_views: int


class JointGeometry(ViewGeometry):
    """Training poses (SE(3) increments, the first fixed) and one shared calibration, optimised
    with their own Adam inside :func:`.trainer.train_splats` (its ``geometry``)."""

    def __init__(self, views: Sequence[SplatView], camera: Camera, settings: RefineSettings, scene_scale: float,
                 device: torch.device, opencv_k3: bool) -> None:
        from ..render.parameterization import CalibrationParameters

        super().__init__(views, device)
        self.settings = settings
        self.scene_scale = float(scene_scale)
        V = len(views)
        self.T0 = torch.as_tensor(np.stack([v.cam_from_world for v in views]), dtype=torch.float64, device=device)
        self.d_rot = torch.nn.Parameter(torch.zeros(V, 3, dtype=torch.float64, device=device),
                                        requires_grad=settings.optimize_poses)
        self.d_trans = torch.nn.Parameter(torch.zeros(V, 3, dtype=torch.float64, device=device),
                                          requires_grad=settings.optimize_poses)
        self.free = torch.ones(V, 1, dtype=torch.float64, device=device)
        self.free[0] = 0.0  # the first training pose holds the gauge
        cam = camera
        if opencv_k3 and cam.k3 != 0:
            raise InputError(f"an OPENCV camera has no k3, got k3 = {cam.k3}")
        self.calib_params = CalibrationParameters(
            cam, s_k=settings.s_k, s_p=settings.s_p, optimize_intrinsics=settings.optimize_camera,
            optimize_distortion=settings.optimize_camera and settings.optimize_distortion,
            optimize_k3=not opencv_k3, device=device)
        groups = []
        if settings.optimize_poses and V > 1:
            groups += [{"params": [self.d_rot], "lr": settings.lr_rotation, "name": "rot"},
                       {"params": [self.d_trans], "lr": settings.lr_translation, "name": "trans"}]
        groups += self.calib_params.param_groups(settings.lr_focal, settings.lr_pp, settings.lr_dist)
        self.optimizer = torch.optim.Adam(groups, eps=1e-15) if groups else None
        self.base_lr = [g["lr"] for g in groups]

    def pose(self, i: int) -> torch.Tensor:
        from ..geometry import se3_exp

        xi = torch.cat([self.d_trans[i] * self.scene_scale, self.d_rot[i]]) * self.free[i]
        return se3_exp(xi[None]) @ self.T0[i:i + 1]

    def cam_from_world(self, i: int) -> torch.Tensor:
        return self.pose(i).float()

    def calib(self, i: int) -> torch.Tensor:
        return self.calib_params()[None]

    def step(self, step: int) -> None:
        if self.optimizer is None:
            return
        if step >= self.settings.geometry_start:
            span = max(self.settings.iters - self.settings.geometry_start, 1)
            f = self.settings.geometry_lr_final_factor ** min((step - self.settings.geometry_start) / span, 1.0)
            for g, lr in zip(self.optimizer.param_groups, self.base_lr):
                g["lr"] = lr * f
            self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)

    @torch.no_grad()
    def poses(self) -> np.ndarray:
        """[V, 4, 4] float64 refined cam_from_world."""
        return torch.cat([self.pose(i) for i in range(self.T0.shape[0])]).cpu().numpy()


def sh_degree_of(gaussians: Gaussians) -> int:
    """The SH degree of a map from its number of higher coefficients (0, 3, 8, 15)."""
    K = int(gaussians.sh_rest.shape[1]) if gaussians.sh_rest.ndim == 3 else 0
    for d in range(4):
        if (d + 1) ** 2 - 1 == K:
            return d
    raise InputError(f"{K} higher SH coefficients per channel is no SH degree (expected 0, 3, 8 or 15)")


def refine_map(gaussians: Gaussians, train: Sequence[SplatView], test: Sequence[SplatView], camera: Camera,
               settings: RefineSettings, device, *, camera_model: str = "OPENCV",
               progress: bool = False) -> RefineResult:
    """Measure ``gaussians`` at the held-out ``test`` views, refine jointly on ``train``, measure again.

    Args:
        gaussians: the map (world frame of the views' poses).
        train, test: views at one image size whose cameras are ``camera`` scaled to that size.
        camera: the shared camera at the model's size (OpenCV pixel convention).
        settings: see :class:`RefineSettings`.
        device: where to optimise.
        camera_model: the COLMAP model the camera is exported as ("OPENCV" keeps k3 at 0).

    Returns:
        :class:`RefineResult`; the refined camera is at ``camera``'s size.
    """
    settings.validate()
    device = torch.device(device)
    if not train or not test:
        raise InputError(f"need training and held-out views, got {len(train)} and {len(test)}")
    size = train[0].size
    if any(v.size != size for v in list(train) + list(test)):
        raise InputError("all views must have the same image size")
    cam_small = camera.scaled(*size)
    degree = sh_degree_of(gaussians)
    before = evaluate_splats(gaussians, degree, test, device, renderer="project", projection=settings.projection,
                             calib_override=cam_small.params())
    log.info("map as given: %d Gaussians (SH %d), held-out PSNR %.2f dB, SSIM %.4f over %d views", len(gaussians),
             degree, before.psnr, before.ssim, len(test))
    aligned_ev, gain, offset = None, [1.0] * 3, [0.0] * 3
    if settings.align_colors:
        gaussians, gain, offset = align_colors(gaussians, degree, train, cam_small, device,
                                               projection=settings.projection)
        aligned_ev = evaluate_splats(gaussians, degree, test, device, renderer="project",
                                     projection=settings.projection, calib_override=cam_small.params())
        log.info("colour alignment: gain %s, offset %s; held-out PSNR %.2f -> %.2f dB",
                 np.round(gain, 3).tolist(), np.round(offset, 3).tolist(), before.psnr, aligned_ev.psnr)
    common = dict(before=before, after_color_alignment=aligned_ev, color_gain=gain, color_offset=offset,
                  camera_before=camera, num_gaussians_before=len(gaussians), device=str(device),
                  num_train_views=len(train), num_test_views=len(test))
    if settings.iters == 0:
        return RefineResult(after=None, gaussians=gaussians, sh_degree=degree, camera_after=camera,
                            cam_from_world_after={v.name: v.cam_from_world for v in train}, rotation_change_deg=0.0,
                            translation_change=0.0, train_seconds=0.0, iters=0, **common)
    scene_scale = camera_extent([v.cam_from_world for v in train])
    geometry = JointGeometry(train, cam_small, settings, scene_scale, device, opencv_k3=camera_model == "OPENCV")
    splat = settings.splat_settings(degree)
    trained = train_splats(train, gaussians, splat, device, geometry=geometry,
                           scene_scale=scene_scale, progress=progress, desc="refine")
    cam_after_small = geometry.calib_params.to_camera(*size)
    cam_after = cam_after_small.scaled(camera.width, camera.height)
    after = evaluate_splats(trained.gaussians, trained.sh_degree, test, device, renderer="project",
                            projection=settings.projection, calib_override=cam_after_small.params())
    T_after = geometry.poses()
    T_before = np.stack([v.cam_from_world for v in train])
    dR = np.einsum("nij,nkj->nik", T_after[:, :3, :3], T_before[:, :3, :3])
    rot = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    c_b = -np.einsum("nji,nj->ni", T_before[:, :3, :3], T_before[:, :3, 3])
    c_a = -np.einsum("nji,nj->ni", T_after[:, :3, :3], T_after[:, :3, 3])
    log.info("refined: %d Gaussians, held-out PSNR %.2f -> %.2f dB, SSIM %.4f -> %.4f; poses moved %.3f deg, "
             "%.4g units on average; fx %.2f -> %.2f", len(trained.gaussians), before.psnr, after.psnr, before.ssim,
             after.ssim, rot.mean(), np.linalg.norm(c_a - c_b, axis=1).mean(), camera.fx, cam_after.fx)
    return RefineResult(after=after, gaussians=trained.gaussians, sh_degree=trained.sh_degree, camera_after=cam_after,
                        cam_from_world_after={v.name: T_after[i] for i, v in enumerate(train)},
                        rotation_change_deg=float(rot.mean()),
                        translation_change=float(np.linalg.norm(c_a - c_b, axis=1).mean()),
                        train_seconds=trained.train_seconds, iters=settings.iters, **common)


COVERED_ALPHA = 0.9  # pixels the map covers this opaquely enter the colour fit


@torch.no_grad()
def align_colors(gaussians: Gaussians, sh_degree: int, views: Sequence[SplatView], camera: Camera, device, *,
                 projection: str = "auto", max_views: int = 32) -> tuple[Gaussians, list[float], list[float]]:
    """Fit ``observed = gain * rendered + offset`` per colour channel (matching means and standard
    deviations over the pixels the map covers, alpha >= 0.9, in up to ``max_views`` evenly spread
    views) and fold it into the Gaussians' SH coefficients (DC: ``rgb' = gain rgb + offset``;
    higher orders scale by gain).

    Why: the submap BA fits the map to exposure-compensated images ``exp(a) I + b`` with every
    frame's (a, b) free, so a map's colours can sit in another photometric gauge than the images
    (on the 2-core CPU run of Strecha fountain-P11, exp(a) ~ 0.5). Returns (gaussians, gain [3],
    offset [3]); the input is not modified.
    """
    from ..render import render
    from .trainer import SH_C0, gaussians_from_params, params_from_gaussians

    device = torch.device(device)
    step = max(1, len(views) // max_views)
    params = {k: v.to(device) for k, v in params_from_gaussians(gaussians, sh_degree, "cpu").items()}
    calib = torch.as_tensor(camera.params(), dtype=torch.float32, device=device)[None]
    sx = torch.zeros(3, dtype=torch.float64)
    sy, sxx, syy, n = sx.clone(), sx.clone(), sx.clone(), 0
    for v in list(views)[::step]:
        T = torch.as_tensor(v.cam_from_world, dtype=torch.float32, device=device)[None]
        out = render(gaussians_from_params(params), T, calib, *v.size, sh_degree=sh_degree, projection=projection)
        m = out.alpha[0] >= COVERED_ALPHA
        x = out.rgb[0][m].double().cpu()  # [M, 3]
        y = v.image.to(device)[m].double().cpu()
        sx += x.sum(0)
        sy += y.sum(0)
        sxx += (x * x).sum(0)
        syy += (y * y).sum(0)
        n += x.shape[0]
    if n < 100:
        log.warning("colour alignment skipped: the map covers only %d pixels opaquely", n)
        return gaussians, [1.0] * 3, [0.0] * 3
    # moments, not least squares: a rough map's noise would shrink a regression slope toward 0
    var_x = (sxx / n - (sx / n) ** 2).clamp_min(1e-8)
    var_y = (syy / n - (sy / n) ** 2).clamp_min(1e-8)
    gain = torch.sqrt(var_y / var_x).clamp(0.2, 5.0)  # beyond these it is no exposure difference
    offset = sy / n - gain * sx / n
    g = gaussians.detach()
    gf, of = gain.float(), offset.float()
    g.sh_dc = ((gf * (0.5 + SH_C0 * g.sh_dc) + of) - 0.5) / SH_C0
    g.sh_rest = g.sh_rest * gf
    return g, gain.tolist(), offset.tolist()
