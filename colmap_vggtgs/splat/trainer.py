"""3D Gaussian Splatting training as the original 3DGS does it, on CUDA or on the CPU.

:func:`train_splats` optimises Gaussians against posed training views:

* initialisation (:func:`gaussians_from_points`): one Gaussian per 3D point, isotropic with the
  scale of the root mean squared distance to its 3 nearest neighbours, identity rotation,
  opacity 0.1, DC colour from the point colour, higher SH coefficients zero (3DGS
  ``create_from_pcd``);
* loss ``(1 - 0.2) L1 + 0.2 (1 - SSIM)`` on one random training view per iteration (a new
  random order each pass over the views), black background;
* Adam (eps 1e-15) with the 3DGS learning rates: means 1.6e-4 x scene scale decaying
  exponentially to 1/100 of it over 30 000 iterations (``position_lr_max_steps``: a shorter run
  stops part-way down the schedule, as 3DGS's 7k results do), log-scales 5e-3, quaternions
  1e-3, opacity logits 5e-2, SH DC 2.5e-3, higher SH 2.5e-3 / 20;
* SH degree raised by one every 1000 iterations up to 3;
* densification with gsplat's :class:`gsplat.strategy.DefaultStrategy` (clone / split on the
  view-space gradient, prune transparent and, after the first opacity reset, too large
  Gaussians; from iteration 500 to 15 000, every 100), with the scene scale of 3DGS (1.1 x the
  training cameras' radius, :func:`.dataset.camera_extent`).
* opacity reset to 0.01 every 3000 iterations (while densifying). gsplat 1.5.3's
  ``DefaultStrategy.step_post_backward`` tests ``step % reset_every == 0 & step > 0``, which
  Python reads as a chained comparison that is never true, so the reset is done here.

Renderers (``SplatTrainSettings.renderer``):

* ``"gsplat"``: :func:`gsplat.rasterization` (CUDA, pinhole cameras), the library that users
  train with;
* ``"project"``: this package's :func:`colmap_vggtgs.render.render` (OPENCV distortion, the
  analytic calibration Jacobians; gsplat's rasterizer on CUDA tensors, the CPU rasterizer
  elsewhere): the CPU path, and the joint refinement of :mod:`.refine`;
* ``"auto"``: gsplat on CUDA, project elsewhere.

DefaultStrategy is pure PyTorch; it runs on the CPU too, fed with the renderer's 2D means and
radii. Parameters use gsplat's names (``means``, ``scales`` (log), ``quats`` (wxyz),
``opacities`` (logits), ``sh0`` [N, 1, 3], ``shN`` [N, K, 3]).
"""

from __future__ import annotations

import logging
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import Optional, Sequence

import numpy as np
import torch

from ..errors import ConfigError, InputError, OptimizationError
from ..types import Gaussians
from .dataset import SplatView, camera_extent
from .metrics import psnr, ssim

log = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814  # Y_0^0: RGB = 0.5 + SH_C0 * dc
PARAM_NAMES = ("means", "scales", "quats", "opacities", "sh0", "shN")
LOG_EVERY = 500  # iterations between loss lines in the debug log
CHECK_EVERY = 100  # iterations between checks that the loss is finite


@dataclass
class SplatTrainSettings:
    """Training settings; defaults are the original 3DGS's (``arguments/__init__.py``)."""

    iters: int = 7000
    sh_degree: int = 3  # highest SH degree
    sh_degree_interval: int = 1000  # iterations per SH degree step
    sh_start: int = 0  # SH degree at iteration 0 (a refined map starts at its own)
    lambda_dssim: float = 0.2
    lr_means: float = 1.6e-4  # times the scene scale
    lr_means_final_factor: float = 0.01  # position_lr_final / position_lr_init
    lr_means_decay_steps: int = 30_000  # position_lr_max_steps
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacities: float = 5e-2
    lr_sh0: float = 2.5e-3
    lr_shN: float = 2.5e-3 / 20
    init_opacity: float = 0.1
    densify: bool = True
    refine_start: int = 500  # densify_from_iter
    refine_stop: int = 15_000  # densify_until_iter
    refine_every: int = 100  # densification_interval
    reset_every: int = 3000  # opacity_reset_interval (0: never)
    grow_grad2d: float = 2e-4  # densify_grad_threshold
    grow_scale3d: float = 0.01  # percent_dense
    prune_opa: float = 0.005
    prune_scale3d: float = 0.1
    max_gaussians: int = 0  # stop growing beyond this many (0: no cap)
    near: float = 0.01  # near plane (world units)
    far: float = 1e10
    renderer: str = "auto"  # auto | gsplat | project
    projection: str = "auto"  # the project renderer's projection (auto | analytic | reference | triton)
    seed: int = 0

    def validate(self) -> None:
        def check(ok: bool, msg: str) -> None:
            if not ok:
                raise ConfigError(msg)

        check(self.iters >= 1, f"iters must be >= 1, got {self.iters}")
        check(0 <= self.sh_degree <= 3, f"sh_degree must be 0..3, got {self.sh_degree}")
        check(self.sh_degree_interval >= 1, "sh_degree_interval must be >= 1")
        check(0 <= self.sh_start <= 3, f"sh_start must be 0..3, got {self.sh_start}")
        check(0 <= self.lambda_dssim <= 1, f"lambda_dssim must be in [0, 1], got {self.lambda_dssim}")
        check(self.renderer in ("auto", "gsplat", "project"),
              f"renderer must be auto, gsplat or project, got {self.renderer!r}")
        check(0 < self.init_opacity < 1, "init_opacity must be in (0, 1)")
        check(self.refine_every >= 1, "refine_every must be >= 1")
        check(self.lr_means_decay_steps >= 1, "lr_means_decay_steps must be >= 1")
        check(0 < self.lr_means_final_factor <= 1, "lr_means_final_factor must be in (0, 1]")
        check(0 < self.near < self.far, "need 0 < near < far")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TrainedSplats:
    """The outcome of :func:`train_splats`."""

    gaussians: Gaussians  # N Gaussians, world frame of the views, detached on the CPU
    sh_degree: int  # SH degree reached (used for rendering)
    iters: int
    train_seconds: float  # wall time of the optimisation loop (initialisation and evaluation excluded)
    device: str
    renderer: str  # "gsplat" or "project"
    num_init: int  # Gaussians at initialisation
    scene_scale: float
    loss_history: list[float] = field(default_factory=list)  # mean loss of every LOG_EVERY iterations

    @property
    def num_gaussians(self) -> int:
        return len(self.gaussians)


@dataclass
class ViewMetrics:
    name: str
    psnr: float
    ssim: float


@dataclass
class SplatEvaluation:
    """PSNR / SSIM of a set of views (means over the views, 3DGS's way)."""

    views: list[ViewMetrics]

    @property
    def psnr(self) -> float:
        return float(np.mean([v.psnr for v in self.views])) if self.views else float("nan")

    @property
    def ssim(self) -> float:
        return float(np.mean([v.ssim for v in self.views])) if self.views else float("nan")

    def subset(self, names: Sequence[str]) -> "SplatEvaluation":
        keep = set(names)
        return SplatEvaluation([v for v in self.views if v.name in keep])


# ---------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------
def num_sh_rest(degree: int) -> int:
    return (degree + 1) ** 2 - 1


def gaussians_from_points(points: np.ndarray, colors: np.ndarray, *, sh_degree: int = 3,
                          init_opacity: float = 0.1) -> Gaussians:
    """3DGS's initialisation from a point cloud: points [P, 3] world, colours [P, 3] in [0, 1].

    Scale: sqrt of the mean squared distance to the 3 nearest other points (floored at
    sqrt(1e-7), as 3DGS's ``distCUDA2``), isotropic; identity rotation (wxyz); opacity
    ``init_opacity``; DC from the colour; ``(sh_degree + 1)^2 - 1`` zero higher coefficients.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cols = np.asarray(colors, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise InputError("cannot initialise Gaussians from an empty point cloud (the model has no points3D)")
    if len(cols) != len(pts):
        raise ValueError(f"{len(pts)} points but {len(cols)} colours")
    k = min(4, len(pts))
    if k > 1:
        d, _ = cKDTree(pts).query(pts, k=k)
        dist2 = np.maximum((d[:, 1:] ** 2).mean(1), 1e-7)
    else:
        dist2 = np.full(len(pts), 1e-2)  # a single point: 10 cm in the model's units
    n = len(pts)
    f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0
    return Gaussians(means=f32(pts), quats=quats, log_scales=f32(np.log(np.sqrt(dist2)))[:, None].repeat(1, 3),
                     opacity_logits=torch.full((n,), math.log(init_opacity / (1 - init_opacity))),
                     sh_dc=f32((cols - 0.5) / SH_C0), sh_rest=torch.zeros(n, num_sh_rest(sh_degree), 3))


def params_from_gaussians(g: Gaussians, sh_degree: int, device) -> dict[str, torch.nn.Parameter]:
    """gsplat-named parameters on ``device``; ``sh_rest`` is zero-padded (or cut) to the degree."""
    K = num_sh_rest(sh_degree)
    rest = g.sh_rest.detach().float().reshape(len(g), -1, 3)
    if rest.shape[1] < K:
        rest = torch.cat([rest, torch.zeros(len(g), K - rest.shape[1], 3)], 1)
    tensors = {"means": g.means, "scales": g.log_scales, "quats": g.quats, "opacities": g.opacity_logits.reshape(-1),
               "sh0": g.sh_dc.reshape(-1, 1, 3), "shN": rest[:, :K]}
    return {k: torch.nn.Parameter(v.detach().float().to(device).contiguous()) for k, v in tensors.items()}


def gaussians_from_params(params: dict[str, torch.Tensor]) -> Gaussians:
    """The :class:`Gaussians` view of gsplat-named parameters (shares their tensors)."""
    return Gaussians(means=params["means"], quats=params["quats"], log_scales=params["scales"],
                     opacity_logits=params["opacities"], sh_dc=params["sh0"][:, 0], sh_rest=params["shN"])


# ---------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------
def resolve_renderer(renderer: str, device: torch.device) -> str:
    if renderer == "auto":
        return "gsplat" if device.type == "cuda" else "project"
    if renderer == "gsplat" and device.type != "cuda":
        raise InputError("the gsplat renderer needs a CUDA device; use --device cuda or the project renderer")
    return renderer


def _K_gsplat(calib: torch.Tensor) -> torch.Tensor:
    """[C, 9] physical calibration (OpenCV pixels) -> [C, 3, 3] K in gsplat's convention (pixel
    (i, j) is sampled at (j + 0.5, i + 0.5), so the principal point moves by +0.5)."""
    C = calib.shape[0]
    K = torch.zeros(C, 3, 3, dtype=calib.dtype, device=calib.device)
    K[:, 0, 0] = calib[:, 0]
    K[:, 1, 1] = calib[:, 1]
    K[:, 0, 2] = calib[:, 2] + 0.5
    K[:, 1, 2] = calib[:, 3] + 0.5
    K[:, 2, 2] = 1.0
    return K


def render_params(params: dict[str, torch.Tensor], cam_from_world: torch.Tensor, calib: torch.Tensor,
                  width: int, height: int, sh_degree: int, renderer: str, *, near: float = 0.01,
                  far: float = 1e10, projection: str = "auto") -> tuple[torch.Tensor, dict]:
    """Render C views: cam_from_world [C, 4, 4], calib [C, 9] (fx, fy, cx, cy, k1, k2, k3, p1, p2;
    OpenCV pixels). Returns (rgb [C, H, W, 3], info for DefaultStrategy: ``means2d`` [C, N, 2]
    with its gradient retained, ``radii`` [C, N, 2], ``width``, ``height``, ``n_cameras``).
    The gsplat renderer ignores distortion (its callers check that there is none)."""
    if renderer == "gsplat":
        from gsplat import rasterization

        colors = torch.cat([params["sh0"], params["shN"]], 1)
        rgb, _, info = rasterization(
            params["means"], params["quats"], torch.exp(params["scales"]), torch.sigmoid(params["opacities"]),
            colors, cam_from_world.float(), _K_gsplat(calib.float()), width, height, near_plane=near,
            far_plane=far, sh_degree=sh_degree, packed=False, rasterize_mode="classic")
        return rgb, info
    from ..render import render

    out = render(gaussians_from_params(params), cam_from_world, calib, width, height, sh_degree=sh_degree,
                 near=near, far=min(far, 1e30), projection=projection)
    info = {"means2d": out.means2d, "radii": out.radii, "width": width, "height": height,
            "n_cameras": int(cam_from_world.shape[0]), "gaussian_ids": None}
    return out.rgb, info


class ViewGeometry:
    """Poses and calibrations of the training views as the renderer takes them.

    The fixed geometry of an NVS run; :class:`colmap_vggtgs.splat.refine.JointGeometry`
    optimises them. ``cam_from_world(i)`` [1, 4, 4], ``calib(i)`` [1, 9] on ``device``.
    """

    def __init__(self, views: Sequence[SplatView], device: torch.device) -> None:
        self.T = torch.as_tensor(np.stack([v.cam_from_world for v in views]), dtype=torch.float32, device=device)
        self.K = torch.as_tensor(np.stack([v.camera.params() for v in views]), dtype=torch.float32, device=device)

    def cam_from_world(self, i: int) -> torch.Tensor:
        return self.T[i:i + 1]

    def calib(self, i: int) -> torch.Tensor:
        return self.K[i:i + 1]

    def step(self, step: int) -> None:
        """Called after every iteration's backward pass (optimise here, if anything)."""


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="it", leave=False, dynamic_ncols=True,
                disable=not (enabled and sys.stderr.isatty()))


def train_splats(views: Sequence[SplatView], init: Gaussians, settings: SplatTrainSettings, device,
                 *, geometry: Optional[ViewGeometry] = None, scene_scale: Optional[float] = None,
                 progress: bool = False, desc: str = "3DGS") -> TrainedSplats:
    """Optimise ``init`` (world frame of the views) against the training ``views``.

    Args:
        views: training views (all must have the same image size as their camera).
        init: initial Gaussians (e.g. :func:`gaussians_from_points`); ``sh_rest`` is padded to
            ``settings.sh_degree``.
        settings: see :class:`SplatTrainSettings`.
        device: where to train.
        geometry: the views' poses and calibration (default: fixed, :class:`ViewGeometry`).
        scene_scale: the 3DGS scene extent (default :func:`.dataset.camera_extent` of the views).
        progress: show a tqdm bar (only on a terminal).

    Returns:
        :class:`TrainedSplats` with the Gaussians on the CPU.

    Raises:
        OptimizationError: the loss became non-finite.
    """
    from gsplat.strategy import DefaultStrategy
    from gsplat.strategy.ops import reset_opa

    settings.validate()
    device = torch.device(device)
    renderer = resolve_renderer(settings.renderer, device)
    if not views:
        raise InputError("no training views")
    if renderer == "gsplat" and any(np.any(v.camera.dist() != 0) for v in views):
        raise InputError("the gsplat renderer takes pinhole cameras: train on the undistorted model")
    rng = np.random.default_rng(settings.seed)
    geometry = geometry or ViewGeometry(views, device)
    scene_scale = float(scene_scale if scene_scale is not None else camera_extent([v.cam_from_world for v in views]))
    images = [v.image.to(device) for v in views]

    params = params_from_gaussians(init, settings.sh_degree, device)
    lr = {"means": settings.lr_means * scene_scale, "scales": settings.lr_scales, "quats": settings.lr_quats,
          "opacities": settings.lr_opacities, "sh0": settings.lr_sh0, "shN": settings.lr_shN}
    # one Adam per tensor, as DefaultStrategy expects (it rewrites each one's state on densification)
    optimizers = {k: torch.optim.Adam([{"params": [params[k]], "lr": lr[k], "name": k}], eps=1e-15)
                  for k in PARAM_NAMES}
    strategy = DefaultStrategy(prune_opa=settings.prune_opa, grow_grad2d=settings.grow_grad2d,
                               grow_scale3d=settings.grow_scale3d, prune_scale3d=settings.prune_scale3d,
                               refine_start_iter=settings.refine_start, refine_stop_iter=settings.refine_stop,
                               reset_every=settings.reset_every or 10 ** 9, refine_every=settings.refine_every)
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state(scene_scale=scene_scale)
    num_init = len(init)
    log.info("%s: training %d Gaussians on %d views (%dx%d) for %d iterations on %s (%s renderer), "
             "scene scale %.4g", desc, num_init, len(views), *views[0].size, settings.iters, device, renderer,
             scene_scale)

    history: list[float] = []
    running = 0.0
    order: list[int] = []
    bar = _progress(settings.iters, desc, progress)
    t0 = time.perf_counter()
    # the strategy's splits draw from torch's generator: seed a private copy of it
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(settings.seed)
        try:
            for step in range(settings.iters):
                if not order:
                    order = rng.permutation(len(views)).tolist()
                i = order.pop()
                sh_degree = min(settings.sh_start + step // settings.sh_degree_interval, settings.sh_degree)
                gt = images[i]
                rgb, info = render_params(params, geometry.cam_from_world(i), geometry.calib(i), gt.shape[1],
                                          gt.shape[0], sh_degree, renderer, near=settings.near, far=settings.far,
                                          projection=settings.projection)
                densifying = settings.densify and step < settings.refine_stop
                if densifying:
                    strategy.step_pre_backward(params, optimizers, state, step, info)
                loss = _loss(rgb, gt[None], settings.lambda_dssim)
                # checked every CHECK_EVERY iterations: a per-iteration test would sync the GPU each time
                if step % CHECK_EVERY == 0 and not torch.isfinite(loss):
                    raise OptimizationError(f"{desc}: the training loss became {loss.item()} at iteration {step}")
                loss.backward()
                t = min(step / settings.lr_means_decay_steps, 1.0)
                optimizers["means"].param_groups[0]["lr"] = lr["means"] * settings.lr_means_final_factor ** t
                for opt in optimizers.values():
                    opt.step()
                    opt.zero_grad(set_to_none=True)
                geometry.step(step)
                # at the cap the strategy is skipped altogether: no growth, and its statistics keep their length
                if densifying and (settings.max_gaussians <= 0 or len(params["means"]) < settings.max_gaussians):
                    strategy.step_post_backward(params, optimizers, state, step, info, packed=False)
                if (settings.densify and settings.reset_every > 0 and step > 0 and step % settings.reset_every == 0
                        and step < settings.refine_stop):
                    reset_opa(params=params, optimizers=optimizers, state=state, value=settings.prune_opa * 2.0)
                running = running + loss.detach()
                if (step + 1) % LOG_EVERY == 0 or step + 1 == settings.iters:
                    n = (step % LOG_EVERY) + 1
                    mean = float(running) / n
                    if not np.isfinite(mean):
                        raise OptimizationError(f"{desc}: the training loss became {mean} by iteration {step}")
                    history.append(mean)
                    log.debug("%s it %d: loss %.5f, %d Gaussians, SH %d", desc, step + 1, mean,
                              len(params["means"]), sh_degree)
                    running = 0.0
                bar.update(1)
                if step % 50 == 0 and not bar.disable:
                    bar.set_postfix(loss=f"{float(loss.detach()):.4f}", n=len(params["means"]))
        finally:
            bar.close()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    seconds = time.perf_counter() - t0
    g = gaussians_from_params({k: v.detach().cpu() for k, v in params.items()}).detach()
    sh_final = min(settings.sh_start + (settings.iters - 1) // settings.sh_degree_interval, settings.sh_degree)
    log.info("%s: %d Gaussians after %d iterations in %.1f s", desc, len(g), settings.iters, seconds)
    return TrainedSplats(gaussians=g, sh_degree=sh_final, iters=settings.iters, train_seconds=seconds,
                         device=str(device), renderer=renderer, num_init=num_init, scene_scale=scene_scale,
                         loss_history=history)


def _loss(rgb: torch.Tensor, gt: torch.Tensor, lambda_dssim: float) -> torch.Tensor:
    """3DGS's (1 - lambda) L1 + lambda (1 - SSIM) of [1, H, W, 3] images."""
    from ..mapping.losses import ssim_map

    l1 = (rgb - gt).abs().mean()
    if lambda_dssim == 0:
        return l1
    return (1 - lambda_dssim) * l1 + lambda_dssim * (1 - ssim_map(rgb, gt).mean())


@torch.no_grad()
def evaluate_splats(gaussians: Gaussians, sh_degree: int, views: Sequence[SplatView], device, *,
                    renderer: str = "auto", projection: str = "auto", near: float = 0.01,
                    far: float = 1e10, calib_override: Optional[np.ndarray] = None) -> SplatEvaluation:
    """PSNR / SSIM of ``gaussians`` rendered at each view's pose and camera against its image.

    ``calib_override`` [9]: render every view through this calibration instead (a refined shared
    camera at the views' size)."""
    device = torch.device(device)
    renderer = resolve_renderer(renderer, device)
    params = {k: v.to(device) for k, v in params_from_gaussians(gaussians, max(sh_degree, 0), "cpu").items()}
    out = []
    for v in views:
        T = torch.as_tensor(v.cam_from_world, dtype=torch.float32, device=device)[None]
        cal = v.camera.params() if calib_override is None else np.asarray(calib_override, dtype=np.float64)
        if renderer == "gsplat" and np.any(cal[4:] != 0):
            raise InputError(f"view {v.name} has a distorted camera: evaluate with the project renderer")
        calib = torch.as_tensor(cal, dtype=torch.float32, device=device)[None]
        gt = v.image.to(device)[None]
        rgb, _ = render_params(params, T, calib, gt.shape[2], gt.shape[1], sh_degree, renderer, near=near, far=far,
                               projection=projection)
        out.append(ViewMetrics(v.name, float(psnr(rgb, gt)[0]), float(ssim(rgb, gt)[0])))
    return SplatEvaluation(out)
