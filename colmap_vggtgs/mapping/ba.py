"""Submap joint bundle adjustment with camera self-calibration (paper: "Joint Bundle Adjustment").

One window prior in, one :class:`~colmap_vggtgs.types.SubmapResult` out:

1. Gaussians from the prior depth (:func:`.init.init_gaussians_from_prior`);
2. AdamW over the Gaussians (weight decay on them only), the poses (left-multiplicative
   SE(3) increments, first pose fixed; all fixed for SfM priors, see :func:`refines_poses`),
   per-frame affine exposure ``I' = exp(a) I + b`` applied to the observed image, and the
   shared camera (log focal, additive principal point, bounded ``k_j = s_k tanh(rho)``,
   ``p_j = s_p tanh(rho)``), each with its own learning rate;

   The exposures leave one affine gauge free (a map ``c' = g c + h`` renders as well with every
   frame's exposure moved to match), so they are anchored: ``a`` and ``b`` have zero mean over the
   window (the window's mean exposure is the identity), and the map reproduces the photos as they
   are on average. Unanchored, all exposures drifted dark together on real footage (gains
   0.57-0.66, offsets down to -0.25: a dark target is a cheap fit of the pixels the Gaussians
   cover only partly, over the black background) and the map followed them, exported at half
   the photos' brightness with few opaque Gaussians (issue 33). Holding one frame at
   ``a = b = 0`` (``ba.exposure_stabilized``) did not hold the others: they drifted together
   and that frame's photo was fitted worst (TUM fr3 office, ``examples/colour_fidelity.py``).
3. objective ``L_rgb + lambda_depth L_depth + lambda_iso L_iso`` (:mod:`.losses`);
4. periodic clone / split / prune (:mod:`.densify`);
5. after the last iteration: the expected depth of every frame and, per Gaussian, the number
   of frames that see it.

Numerical guard: each iteration whose loss and parameters are finite first stores a copy of
all parameters and their optimizer moments. A non-finite loss or parameter restores the copy of
the previous iteration (undoing the step that led there), a non-finite gradient skips the step;
both multiply every learning rate by ``nan_lr_factor`` and are logged. After
``max_nan_reverts`` such events the BA stops at the last good state with status "degenerate".
A step that produces a non-finite parameter is caught by the next iteration's check (every
projection culls a Gaussian with a non-finite mean, covariance or opacity, so that render is
harmless) or, after the last iteration, by :func:`run_submap_ba`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Callable, Optional

import numpy as np
import torch

from ..camera import Camera, distort_normalized, unproject_pixels
from ..config import BASettings
from ..errors import OptimizationError
from ..render.parameterization import CalibrationParameters, PoseParameters
from ..types import Gaussians, SubmapResult, WindowPrior
from .densify import GAUSSIAN_FIELDS, GradientStats, densify_and_prune
from .gaussian_init import init_gaussians_from_prior
from .losses import (apply_exposure, depth_loss, iso_loss, normalized_confidence, rgb_loss,
                     valid_image_mask)

logger = logging.getLogger(__name__)

COVERED_ALPHA = 0.5  # SubmapResult.depth is 0 where the final rendered alpha is below this
ANCHOR_UNDISTORT_ITERS = 10  # Gauss-Newton steps when re-lifting anchored Gaussians
FINAL_RENDER_BATCH = 8  # views per render call when producing the final depth / observations


@dataclass
class LossTerms:
    total: float
    rgb: float
    depth: float
    iso: float


@dataclass
class _Snapshot:
    tensors: dict[str, torch.Tensor]  # group name -> parameter data
    moments: dict[str, dict[str, torch.Tensor]]  # group name -> optimizer state tensors


class SubmapBA:
    """The optimisation state of one submap; :func:`run_submap_ba` drives it.

    Exposed for tests and tools: :meth:`step` runs one iteration, :meth:`result` packs the
    current state into a :class:`SubmapResult`.
    """

    def __init__(self, prior: WindowPrior, settings: BASettings, device: torch.device | str,
                 index: int = 0) -> None:
        settings.validate()
        self.settings = settings
        self.prior = prior
        self.index = index
        self.device = torch.device(device)
        S, H, W = _check_prior(prior)
        self.S, self.H, self.W = S, H, W
        dev = self.device

        t0 = time.perf_counter()
        self.images = torch.as_tensor(prior.images, dtype=torch.float32, device=dev)  # [S, H, W, 3]
        valid = torch.as_tensor(prior.valid, dtype=torch.bool, device=dev)
        depth = torch.as_tensor(prior.depth, dtype=torch.float32, device=dev)
        self.prior_depth = torch.where(valid & torch.isfinite(depth), depth, torch.zeros_like(depth))
        conf = None if prior.confidence is None else torch.as_tensor(prior.confidence, dtype=torch.float32,
                                                                       device=dev)
        self.conf_tilde = normalized_confidence(conf, self.prior_depth, settings.c_max, settings.eps)
        self.image_mask = valid_image_mask(self.images, settings.black_threshold)  # V^I, [S, H, W]

        g, host = init_gaussians_from_prior(prior, prior.camera, settings.init_stride, dev, return_host=True,
                                            scale_factor=settings.init_scale_factor)
        # host frame of every Gaussian (the frame it was back-projected from); see _anchored_means
        self.host = host
        if settings.sh_degree > 0:
            K = (settings.sh_degree + 1) ** 2 - 1
            g.sh_rest = torch.zeros(len(g), K, 3, dtype=torch.float32, device=dev)
        self.num_init = len(g)
        d = self.prior_depth[self.prior_depth > 0]
        # Scene scale: median prior depth (window units); scales the mean learning rate and
        # the clone/split/prune size thresholds, as the camera extent does in 3DGS.
        self.scene_scale = float(d.median()) if d.numel() else 1.0

        self.params: dict[str, torch.nn.Parameter] = {
            f: torch.nn.Parameter(getattr(g, f).detach().clone().contiguous()) for f in GAUSSIAN_FIELDS}
        self.calib = CalibrationParameters(prior.camera, s_k=settings.s_k, s_p=settings.s_p,
                                           optimize_intrinsics=settings.optimize_calibration,
                                           optimize_distortion=settings.optimize_distortion,
                                           device=dev)
        T0 = torch.as_tensor(np.asarray(prior.cam_from_world, dtype=np.float64), device=dev)
        self.refine_poses = refines_poses(settings, prior)
        self.poses = PoseParameters(T0, fixed=(0,) if self.refine_poses else range(S))
        if not self.refine_poses:  # no pose gradients at all: the renderer skips them
            self.poses.xi.requires_grad_(False)
        # exposure: frame 0 is fixed at (0, 0) in the stabilised variant
        n_exp = S - 1 if settings.exposure_stabilized else S
        self.exp_a = torch.nn.Parameter(torch.zeros(n_exp, device=dev), requires_grad=settings.optimize_exposure)
        self.exp_b = torch.nn.Parameter(torch.zeros(n_exp, device=dev), requires_grad=settings.optimize_exposure)

        s = settings
        wd = s.weight_decay
        lrs = {"means": s.lr_means * self.scene_scale, "quats": s.lr_quats, "log_scales": s.lr_scales,
               "opacity_logits": s.lr_opacities, "sh_dc": s.lr_colors, "sh_rest": s.lr_colors / 20.0}
        # every Gaussian tensor has a group (even an empty sh_rest) so densification and the
        # guard keep them all the same length
        groups = [{"params": [self.params[f]], "lr": lrs[f], "weight_decay": wd, "name": "gs." + f}
                  for f in GAUSSIAN_FIELDS]
        if S > 1 and self.refine_poses:
            groups.append({"params": [self.poses.xi], "lr": s.lr_pose, "weight_decay": 0.0, "name": "pose"})
        for grp in self.calib.param_groups(s.lr_focal, s.lr_pp, s.lr_dist):
            groups.append({**grp, "weight_decay": 0.0, "name": "calib." + grp.get("name", "?")})
        if s.optimize_exposure and n_exp > 0:
            groups.append({"params": [self.exp_a], "lr": s.lr_exposure, "weight_decay": 0.0, "name": "exp_a"})
            groups.append({"params": [self.exp_b], "lr": s.lr_exposure, "weight_decay": 0.0, "name": "exp_b"})
        # fused: one kernel per group and step instead of one per moment update and tensor
        self.optimizer = torch.optim.AdamW(groups, eps=1e-15, fused=True)
        self.stats = GradientStats(self.num_init, dev)
        self.rng = np.random.default_rng((s.seed, index))
        self.split_generator = torch.Generator(device=dev).manual_seed(int(s.seed) * 1000003 + index)
        self.tile_size = s.render_tile_size or None  # None: the renderer's per-backend default
        self.iteration = 0
        self.loss_history: list[float] = []
        self.term_history: list[LossTerms] = []
        self.nan_reverts = 0
        self._snapshot: Optional[_Snapshot] = None
        self.init_time = time.perf_counter() - t0

    # -- current state --------------------------------------------------------
    def gaussians(self, anchored: bool = False) -> Gaussians:
        p = self.params
        means = self._anchored_means() if anchored else p["means"]
        return Gaussians(means, p["quats"], p["log_scales"], p["opacity_logits"], p["sh_dc"], p["sh_rest"])

    def _anchored_means(self) -> torch.Tensor:
        """World means [N, 3] whose value equals ``params["means"]`` but whose derivatives also
        carry each Gaussian along with its host frame's pose and the intrinsics.

        A Gaussian back-projected from host frame h at pixel u and depth z keeps (u, z) fixed
        when the calibration or T_h changes (the host-frame, inverse-depth-style parameterisation
        of direct methods such as DSO). Without it every frame's own Gaussians pin that frame's
        pose and the shared intrinsics to their initial values: an 8 % focal change must otherwise
        be followed by lateral moves of ~8 % of every Gaussian's offset from the optical axis,
        hundreds of iterations at the means' learning rate.
        """
        X = self.params["means"]
        if not self.settings.anchor_gaussians or self.S < 1 or X.shape[0] == 0:
            return X
        if self.host.shape[0] != X.shape[0]:
            self.host = self._assign_hosts(X.detach())
        T = self.poses().to(torch.float32)[self.host]  # [N, 4, 4] live host poses
        k = self.calib()
        X_live = _carry_means(X.detach(), k.detach(), T.detach(), k, T)
        return X + (X_live - X_live.detach())

    @torch.no_grad()
    def _anchor_state(self):
        if not self.settings.anchor_gaussians or self.params["means"].shape[0] == 0:
            return None
        if self.host.shape[0] != self.params["means"].shape[0]:
            self.host = self._assign_hosts(self.params["means"].detach())
        return self.calib().clone(), self.poses().to(torch.float32)[self.host].clone()

    @torch.no_grad()
    def _follow_anchors(self, before) -> None:
        """After a step: move every Gaussian with its host pose and the intrinsics (fixed host
        pixel and depth), the state change that the anchored gradients assumed."""
        if before is None:
            return
        k0, T0 = before
        k1, T1 = self._anchor_state()
        X = self.params["means"]
        X.copy_(_carry_means(X, k0, T0, k1, T1))

    @torch.no_grad()
    def _assign_hosts(self, X: torch.Tensor) -> torch.Tensor:
        """[N] host frame per Gaussian: the frame that sees it closest to the optical axis."""
        T = self.poses().to(torch.float32)
        xc = torch.einsum("sij,nj->sni", T[:, :3, :3], X) + T[:, None, :3, 3]
        z = xc[..., 2]
        r = torch.where(z > 1e-6, (xc[..., :2] / z.clamp(min=1e-6)[..., None]).norm(dim=-1),
                        torch.full_like(z, float("inf")))
        return r.argmin(0)

    def exposure(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(a, b), each [S]."""
        if self.settings.exposure_stabilized:
            z = torch.zeros(1, device=self.device)
            return torch.cat([z, self.exp_a]), torch.cat([z, self.exp_b])
        return self.exp_a, self.exp_b  # zero mean over the window: _anchor_exposure

    def camera(self):
        """The current calibration as a Camera; frozen groups keep the prior's exact values
        (no float32 round trip)."""
        c = self.calib.to_camera(self.W, self.H)
        p = self.prior.camera
        if not self.settings.optimize_calibration:
            c = c.replace(fx=p.fx, fy=p.fy, cx=p.cx, cy=p.cy)
        if not self.settings.optimize_distortion:
            c = c.replace(k1=p.k1, k2=p.k2, k3=p.k3, p1=p.p1, p2=p.p2)
        return c

    def cam_from_world(self) -> torch.Tensor:
        """[S, 4, 4] float64 current poses (submap frame)."""
        return self.poses()

    def _groups(self):
        return [(grp["name"], grp["params"][0], grp) for grp in self.optimizer.param_groups]

    # -- one iteration --------------------------------------------------------
    def _select_views(self) -> torch.Tensor:
        k = self.settings.views_per_iter
        if k <= 0 or k >= self.S:
            return torch.arange(self.S, device=self.device)
        return torch.as_tensor(np.sort(self.rng.choice(self.S, size=k, replace=False)), device=self.device)

    def compute_loss(self, views: torch.Tensor):
        """Render ``views`` and evaluate the objective.

        Returns (loss, terms, render output); ``terms`` is a detached [4] tensor (total, rgb,
        depth, iso) on the device, read by :meth:`step` into a :class:`LossTerms`.
        """
        from ..render import render

        s = self.settings
        T = self.poses()[views].to(torch.float32)
        calib = self.calib()
        out = render(self.gaussians(anchored=True), T, calib, self.W, self.H, sh_degree=s.sh_degree,
                     backend=s.render_backend, tile_size=self.tile_size)
        a, b = self.exposure()
        observed = apply_exposure(self.images[views], a[views], b[views])  # paper: I' = exp(a) I + b
        l_rgb = rgb_loss(out.rgb, observed, self.image_mask[views], s.lambda_dssim)
        l_depth = depth_loss(out.depth, out.alpha, self.prior_depth[views], self.conf_tilde[views],
                             s.tau_depth, s.eps, s.depth_huber).loss
        l_iso = iso_loss(self.params["log_scales"])
        loss = l_rgb + s.lambda_depth * l_depth + s.lambda_iso * l_iso
        # the terms stay on the device: step() reads them in its one synchronisation
        terms = torch.stack([loss, l_rgb, l_depth, l_iso]).detach().float()
        return loss, terms, out

    def step(self) -> LossTerms:
        """One optimisation iteration (render, loss, guard, AdamW step, densification).

        The guard reads the device once per iteration: the loss terms together with the
        finiteness of every parameter (as the previous step left them) and of every gradient.
        """
        s = self.settings
        self.iteration += 1
        it = self.iteration
        views = self._select_views()
        self.optimizer.zero_grad(set_to_none=True)
        loss, terms_t, out = self.compute_loss(views)
        loss.backward()
        groups = self._groups()
        with_grad = [(name, p) for name, p, _ in groups if p.grad is not None]
        flags = _finite_flags([p for _, p, _ in groups] + [p.grad for _, p in with_grad])
        vals = torch.cat([terms_t, flags.to(terms_t.dtype)]).tolist()  # the one read per iteration
        terms = LossTerms(*vals[:4])
        params_ok = all(v > 0.5 for v in vals[4:4 + len(groups)])
        if not math.isfinite(terms.total) or not params_ok:
            # the previous step led here: restore the state from before it
            what = f"loss {terms.total}" if not math.isfinite(terms.total) else "parameters"
            self._revert(f"non-finite {what} at iteration {it}")
            self._record(terms)
            return terms
        bad = [name for (name, _), ok in zip(with_grad, vals[4 + len(groups):]) if ok < 0.5]
        if bad:
            self.optimizer.zero_grad(set_to_none=True)
            self._lower_lr(f"non-finite gradient of {', '.join(bad)} at iteration {it}; step skipped")
            self._record(terms)
            return terms
        # finite loss and parameters: the state to go back to
        self._take_snapshot()
        if out.means2d.grad is not None and it <= s.densify_until:
            self.stats.accumulate(out.means2d.grad, out.radii, self.W, self.H)
        before = self._anchor_state()
        self.optimizer.step()
        self._anchor_exposure()
        self._follow_anchors(before)
        if s.densify_every > 0 and s.densify_from <= it <= s.densify_until and it % s.densify_every == 0:
            if not self._params_finite():  # densification must not copy a non-finite Gaussian
                self._revert(f"non-finite parameters after the step of iteration {it}")
                self._record(terms)
                return terms
            rep = densify_and_prune(self.params, self.optimizer, self.stats, self.scene_scale,
                                    s.densify_grad_threshold, s.densify_percent_dense, s.prune_opacity,
                                    s.prune_scale, s.max_gaussians, self.split_generator)
            logger.debug("submap %d it %d: cloned %d, split %d, pruned %d -> %d Gaussians", self.index, it,
                         rep.cloned, rep.split, rep.pruned, rep.total)
            if rep.total == 0:
                raise OptimizationError(f"submap {self.index}: every Gaussian was pruned at iteration {it} "
                                        "(check the prior depth and the prune_opacity setting)")
        self._record(terms)
        return terms

    @torch.no_grad()
    def _anchor_exposure(self) -> None:
        """Take the mean off the exposures after each step (the window's mean exposure is the
        identity: see the module docstring). On the values after the step, not on the gradient:
        AdamW normalises each frame's step, so a gradient with its common part removed turns the
        frames' small differences into full-size steps (relative exposures 3-6x noisier on a
        synthetic window without exposure changes, and a failed window's frames tracked worse),
        while the free steps with their common part removed after change nothing but the gauge."""
        if self.settings.exposure_stabilized or not self.settings.optimize_exposure or self.exp_a.numel() == 0:
            return
        self.exp_a.sub_(self.exp_a.mean())
        self.exp_b.sub_(self.exp_b.mean())

    def check_final_state(self) -> None:
        """After the last iteration: undo a last step that left a non-finite parameter."""
        if self._snapshot is not None and not self._params_finite():
            self._revert(f"non-finite parameters after the step of iteration {self.iteration}")

    def _record(self, terms: LossTerms) -> None:
        self.loss_history.append(terms.total)
        self.term_history.append(terms)

    # -- numerical guard ------------------------------------------------------
    def _params_finite(self) -> bool:
        return bool(_finite_flags([p for _, p, _ in self._groups()]).all())

    def _take_snapshot(self) -> None:
        """Copy every parameter and optimizer moment into the snapshot: one multi-tensor copy
        into the previous snapshot's buffers while the shapes stay (between densifications),
        fresh clones otherwise."""
        srcs, dsts, fresh = [], [], False
        snap = self._snapshot
        tensors, moments = {}, {}
        for name, p, _ in self._groups():
            st = self.optimizer.state.get(p, {})
            old_t = snap.tensors.get(name) if snap is not None else None
            old_m = snap.moments.get(name, {}) if snap is not None else {}
            if (old_t is None or old_t.shape != p.shape or old_m.keys() != st.keys()
                    or any(torch.is_tensor(v) and (not torch.is_tensor(old_m[k]) or old_m[k].shape != v.shape
                                                   or old_m[k].dtype != v.dtype) for k, v in st.items())):
                fresh = True
                break
            tensors[name] = old_t
            srcs.append(p.detach())
            dsts.append(old_t)
            moments[name] = {}
            for k, v in st.items():
                if torch.is_tensor(v):
                    srcs.append(v)
                    dsts.append(old_m[k])
                moments[name][k] = old_m[k] if torch.is_tensor(v) else v
        if fresh:
            tensors, moments = {}, {}
            for name, p, _ in self._groups():
                tensors[name] = p.detach().clone()
                st = self.optimizer.state.get(p, {})
                moments[name] = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in st.items()}
        else:
            by_dtype: dict = {}
            for d, x in zip(dsts, srcs):
                by_dtype.setdefault((d.dtype, d.device), ([], []))
                by_dtype[(d.dtype, d.device)][0].append(d)
                by_dtype[(d.dtype, d.device)][1].append(x)
            for ds, xs in by_dtype.values():
                torch._foreach_copy_(ds, xs)
        self._snapshot = _Snapshot(tensors, moments)

    def _revert(self, why: str) -> None:
        snap = self._snapshot
        if snap is None:
            raise OptimizationError(f"submap {self.index}: {why} before any finite iteration "
                                    "(the prior or the initial Gaussians are invalid)")
        with torch.no_grad():
            for name, p, grp in self._groups():
                data = snap.tensors[name]
                if data.shape == p.shape:
                    p.data.copy_(data)
                    st = self.optimizer.state.get(p)
                    if st is not None:
                        st.clear()
                        st.update({k: (v.clone() if torch.is_tensor(v) else v) for k, v in snap.moments[name].items()})
                else:  # densification changed the shapes since the snapshot: swap the tensor
                    new = torch.nn.Parameter(data.clone(), requires_grad=p.requires_grad)
                    self.optimizer.state.pop(p, None)
                    if snap.moments[name]:
                        self.optimizer.state[new] = {k: (v.clone() if torch.is_tensor(v) else v)
                                                     for k, v in snap.moments[name].items()}
                    grp["params"][0] = new
                    if name.startswith("gs."):
                        self.params[name[3:]] = new
        n = self.params["means"].shape[0]
        if self.stats.grad_sum.shape[0] != n:
            self.stats.reset(n)
        self.optimizer.zero_grad(set_to_none=True)
        self._lower_lr(why + "; reverted to the previous iteration")

    def _lower_lr(self, why: str) -> None:
        self.nan_reverts += 1
        f = self.settings.nan_lr_factor
        for grp in self.optimizer.param_groups:
            grp["lr"] *= f
        logger.warning("submap %d: %s; learning rates x%.3g (event %d of at most %d)", self.index, why, f,
                       self.nan_reverts, self.settings.max_nan_reverts)

    # -- outputs ----------------------------------------------------------------
    @torch.no_grad()
    def render_final(self) -> tuple[np.ndarray, torch.Tensor]:
        """Expected depth [S, H, W] (0 where alpha < COVERED_ALPHA) and per-Gaussian
        observation counts [N] (frames with radii > 0)."""
        from ..render import render

        T = self.poses().to(torch.float32)
        calib = self.calib()
        g = self.gaussians()
        depth = np.zeros((self.S, self.H, self.W), np.float32)
        obs = torch.zeros(len(g), dtype=torch.int32, device=self.device)
        for i0 in range(0, self.S, FINAL_RENDER_BATCH):
            sl = slice(i0, min(self.S, i0 + FINAL_RENDER_BATCH))
            out = render(g, T[sl], calib, self.W, self.H, sh_degree=self.settings.sh_degree,
                         backend=self.settings.render_backend, tile_size=self.tile_size)
            d = torch.where(out.alpha >= COVERED_ALPHA, out.depth, torch.zeros_like(out.depth))
            depth[sl] = d.cpu().numpy()
            obs += (out.radii > 0).all(-1).sum(0).to(torch.int32)
        return depth, obs

    def result(self, timings: dict[str, float] | None = None, status: str = "ok", message: str = "") -> SubmapResult:
        depth, obs = self.render_final()
        g = self.gaussians().detach().to("cpu")
        g.observations = obs.cpu()
        a, b = self.exposure()
        exposure = torch.stack([a, b], -1).detach().cpu().numpy().astype(np.float64)
        return SubmapResult(
            index=self.index,
            frame_indices=list(self.prior.frame_indices),
            names=list(self.prior.names),
            cam_from_world=self.cam_from_world().detach().cpu().numpy().astype(np.float64),
            camera=self.camera(),
            gaussians=g,
            exposure=exposure,
            depth=depth,
            prior_camera=self.prior.camera,
            loss_history=list(self.loss_history),
            timings=dict(timings or {}),
            status=status,
            message=message,
        )


#: Frontends whose window poses come out of a reprojection bundle adjustment already.
SFM_PRIOR_SOURCES = ("colmap", "sfm")


def refines_poses(settings: BASettings, prior: WindowPrior) -> bool:
    """Whether the BA refines the window's poses: ``settings.refine_poses`` on / off, and for
    auto, every prior except SfM's (:data:`SFM_PRIOR_SOURCES`).

    The COLMAP frontend's poses minimise the SIFT reprojection error of the window's tracks; the
    photometric refinement at the default 320 px working size moved them away from the ground
    truth (docs/experiments.md), while the Gaussians and the calibration still gain from the
    joint optimisation. VGGT's feed-forward poses are what the
    paper's BA refines.
    """
    if settings.refine_poses != "auto":
        return settings.refine_poses == "on"
    return prior.source not in SFM_PRIOR_SOURCES


def _finite_flags(tensors: list[torch.Tensor]) -> torch.Tensor:
    """[len(tensors)] bool on the device: each tensor is all finite (no synchronisation).

    One multi-tensor L1 norm per dtype (a NaN or an infinity makes the norm non-finite; a
    finite tensor's L1 norm overflows only past 3e38), instead of one check per tensor.
    """
    if not tensors:
        return torch.ones(0, dtype=torch.bool)
    out: list = [None] * len(tensors)
    by_dtype: dict = {}
    for i, t in enumerate(tensors):
        by_dtype.setdefault(t.dtype, []).append(i)
    for idx in by_dtype.values():
        norms = torch._foreach_norm([tensors[i] for i in idx], 1)
        for i, n in zip(idx, norms):
            out[i] = n
    return torch.isfinite(torch.stack([n.float() for n in out]))


def _carry_means(X: torch.Tensor, k_from: torch.Tensor, T_from: torch.Tensor, k_to: torch.Tensor,
                 T_to: torch.Tensor) -> torch.Tensor:
    """World points [N, 3] moved so that their pixel and depth in their host cameras stay the
    same when the host poses change from ``T_from`` to ``T_to`` [N, 4, 4] (cam_from_world) and
    the calibration from ``k_from`` to ``k_to`` [9] (fx, fy, cx, cy, k1, k2, k3, p1, p2).

    Points that cannot be carried keep their position (and get no anchoring derivative): behind
    their host camera, or at a host pixel whose undistortion under ``k_to`` does not converge
    (outside the distortion model's monotonic field of view). The undistortion is first run
    without gradients to find them; when gradients are needed it runs once more, seeing a
    harmless pixel in their place, so no NaN reaches the calibration or pose gradients.
    """
    R0, t0 = T_from[:, :3, :3], T_from[:, :3, 3]
    xc = torch.einsum("nij,nj->ni", R0, X) + t0
    z = xc[:, 2:3]
    in_front = z[:, 0] > 1e-6
    zs = torch.where(in_front[:, None], z, torch.ones_like(z))
    ud, vd = distort_normalized(xc[:, 0] / zs[:, 0], xc[:, 1] / zs[:, 0], *k_from[4:9])
    u = torch.stack([ud, vd], -1) * k_from[:2] + k_from[2:4]  # host pixel
    with torch.no_grad():
        kd = k_to.detach()
        xn = unproject_pixels(u.detach(), kd, iterations=ANCHOR_UNDISTORT_ITERS)
        ru, rv = distort_normalized(xn[:, 0], xn[:, 1], *kd[4:9])
        back = torch.stack([ru, rv], -1) * kd[:2] + kd[2:4]
        ok = in_front & torch.isfinite(back).all(-1) & ((back - u.detach()).abs().amax(-1) < 1e-2)
    if torch.is_grad_enabled() and any(t.requires_grad for t in (X, k_from, T_from, k_to, T_to)):
        # the differentiable pass, with a harmless pixel in place of the uncarriable ones
        u = torch.where(ok[:, None], u, k_to[2:4].detach().expand_as(u))
        xn = unproject_pixels(u, k_to, iterations=ANCHOR_UNDISTORT_ITERS)
    zc = torch.where(ok[:, None], z, torch.ones_like(z))
    xc1 = torch.cat([xn * zc, zc], -1)
    R1, t1 = T_to[:, :3, :3], T_to[:, :3, 3]
    moved = torch.einsum("nji,nj->ni", R1, xc1 - t1)
    return torch.where(ok[:, None], moved, X)


def _check_prior(prior: WindowPrior) -> tuple[int, int, int]:
    imgs = np.asarray(prior.images)
    if imgs.ndim != 4 or imgs.shape[-1] != 3:
        raise OptimizationError(f"prior images must be [S, H, W, 3], got {imgs.shape}")
    S, H, W = imgs.shape[:3]
    checks = [("depth", np.shape(prior.depth), (S, H, W)), ("valid", np.shape(prior.valid), (S, H, W)),
              ("cam_from_world", np.shape(prior.cam_from_world), (S, 4, 4))]
    if prior.confidence is not None:
        checks.append(("confidence", np.shape(prior.confidence), (S, H, W)))
    for name, got, want in checks:
        if tuple(got) != want:
            raise OptimizationError(f"prior {name} has shape {tuple(got)}, expected {want}")
    if (prior.camera.width, prior.camera.height) != (W, H):
        raise OptimizationError(f"prior camera is {prior.camera.width}x{prior.camera.height}, images are {W}x{H}")
    if len(prior.names) != S or len(prior.frame_indices) != S:
        raise OptimizationError(f"prior lists {len(prior.names)} names and {len(prior.frame_indices)} indices "
                                f"for {S} frames")
    return S, H, W


def run_submap_ba(prior: WindowPrior, settings: BASettings, device: torch.device | str, index: int = 0,
                  progress: Optional[Callable[[int], object]] = None) -> SubmapResult:
    """Jointly optimise one submap's Gaussians, poses, exposure and shared calibration.

    Args:
        prior: the window prior (S frames at H x W; poses window-local, first frame identity).
        settings: BA settings (iterations, loss weights, learning rates, switches).
        device: where the optimisation runs (CPU: PyTorch rasterizer; CUDA: gsplat).
        index: the submap number (seeds view sampling; stored in the result).
        progress: called with 1 after every iteration (e.g. ``tqdm.update``).

    Returns:
        :class:`SubmapResult` in the submap frame: refined ``cam_from_world`` [S, 4, 4] (frame 0
        unchanged), refined camera, Gaussians (CPU tensors, with per-Gaussian ``observations``),
        exposure [S, 2] (a, b), rendered depth [S, H, W] (0 = alpha < 0.5), the loss of every
        iteration, and ``timings`` (seconds: ``init``, ``optimize``, ``finalize``; ``iterations``,
        ``iterations_per_s``, ``num_gaussians_init``, ``num_gaussians``, ``nan_reverts``).

    Raises:
        OptimizationError: the prior is malformed, or no iteration produced a finite loss.
    """
    ba = SubmapBA(prior, settings, device, index)
    status, message = "ok", ""
    t0 = time.perf_counter()
    for _ in range(settings.iterations):
        terms = ba.step()
        if progress is not None:
            progress(1)
        if ba.iteration % 50 == 0 or ba.iteration == 1:
            logger.debug("submap %d it %d: loss %.5f (rgb %.5f, depth %.5f, iso %.5f), %d Gaussians", index,
                         ba.iteration, terms.total, terms.rgb, terms.depth, terms.iso, len(ba.gaussians()))
        if ba.nan_reverts >= settings.max_nan_reverts:
            status = "degenerate"
            message = (f"stopped after {ba.iteration} iterations: {ba.nan_reverts} non-finite losses or "
                       "gradients (see the log)")
            logger.warning("submap %d: %s", index, message)
            if ba._snapshot is not None and not math.isfinite(terms.total):
                ba._revert("final revert to the last good state")
            break
    ba.check_final_state()
    if ba.device.type == "cuda":
        torch.cuda.synchronize(ba.device)
    t_opt = time.perf_counter() - t0
    t1 = time.perf_counter()
    timings = {"init": ba.init_time, "optimize": t_opt, "iterations": float(ba.iteration),
               "iterations_per_s": ba.iteration / t_opt if t_opt > 0 else 0.0,
               "num_gaussians_init": float(ba.num_init), "num_gaussians": float(len(ba.gaussians())),
               "nan_reverts": float(ba.nan_reverts)}
    res = ba.result(timings, status, message)
    res.timings["finalize"] = time.perf_counter() - t1
    logger.info("submap %d: %d iterations in %.1f s (%.2f it/s), %d -> %d Gaussians, loss %.4f -> %.4f%s", index,
                ba.iteration, t_opt, timings["iterations_per_s"], ba.num_init, len(ba.gaussians()),
                ba.loss_history[0] if ba.loss_history else float("nan"),
                ba.loss_history[-1] if ba.loss_history else float("nan"),
                "" if ba.refine_poses else f"; poses kept as the {prior.source} prior's (ba.refine_poses)")
    return res


def warm_up(device: torch.device | str, settings: BASettings, width: int, height: int) -> float:
    """Run a few iterations of a tiny two-frame BA at the working size on ``device``.

    On CUDA the first BA of a run otherwise pays for the CUDA context, the Triton projection
    kernels' compilation and gsplat's extension load (seconds: docs/benchmarks.md); the pipeline calls
    this on a background thread while it selects keyframes. Global random generators are left
    as they were. Returns the seconds it took.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    S, H, W = 2, int(height), int(width)
    f = 0.9 * max(W, H)
    cam = Camera(W, H, f, f, (W - 1) / 2, (H - 1) / 2)
    T = np.repeat(np.eye(4)[None], S, 0)
    T[1, 0, 3] = 0.05
    prior = WindowPrior(frame_indices=list(range(S)), names=[f"warm_up_{i}" for i in range(S)],
                        images=rng.random((S, H, W, 3), dtype=np.float32), cam_from_world=T,
                        K=np.repeat(cam.K()[None], S, 0), depth=np.full((S, H, W), 2.0, np.float32),
                        confidence=None, valid=np.ones((S, H, W), bool), camera=cam, source="warm-up")
    st = replace(settings, iterations=3, views_per_iter=0, densify_every=0, init_stride=max(settings.init_stride, 8))
    dev = torch.device(device)
    with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
        ba = SubmapBA(prior, st, dev, index=999_999)  # a number no window has, for log lines
        for _ in range(st.iterations):
            ba.step()
        ba.render_final()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
    return time.perf_counter() - t0
