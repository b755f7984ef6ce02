"""Settings: nested dataclasses whose defaults are the paper's values.

``Settings.from_preset("default")`` gives the named preset a run starts from (``default``:
budgets and working size chosen on real data, docs/experiments.md; ``accurate``: ``default`` plus the global
keyframe bundle adjustment; ``paper``: the dataclass defaults); ``settings.merged(dict)``
applies overrides (from ``--config file.yaml`` or CLI flags) with validation;
``settings.to_yaml()`` is what a run writes to ``OUT/config.yaml``.
Each field's comment is its documentation.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal, Optional, get_args

from .errors import ConfigError

log = logging.getLogger(__name__)

# The modes of the settings; the CLI derives its choices from these.
PresetName = Literal["default", "accurate", "paper"]
DeviceName = Literal["auto", "cpu", "cuda"]  # a Settings.device may also name one GPU: "cuda:K"
UserFrontendKind = Literal["auto", "vggt", "colmap"]
FrontendKind = Literal[UserFrontendKind, "synthetic"]  # "synthetic": ground-truth priors (tests)
ColmapCameraModel = Literal["SIMPLE_RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE", "RADIAL"]
PoseRefinement = Literal["auto", "on", "off"]
RenderBackend = Literal["auto", "gsplat", "torch", "torch-ops"]
LoopLoss = Literal["huber", "cauchy"]
TrackingOptimizer = Literal["adam", "lbfgs"]
ExportCameraModel = Literal["OPENCV", "FULL_OPENCV"]
InputKind = Literal["auto", "photos", "video"]
PrincipalPointMode = Literal["auto", "on", "off"]


@dataclass
class InputSettings:
    max_size: int = 640  # longest side of the working resolution (px); 0 keeps the input size
    video_fps: Optional[float] = None  # decode videos at this rate (None: every frame)
    stride: int = 1  # keep every n-th frame of a folder or video
    max_frames: int = 0  # stop after this many frames (0: all)
    allow_mixed_sizes: bool = False  # resize frames of other sizes to the first frame's size
    # photos: one global SfM registers every image (sfm section); video: keyframes, windows,
    # submaps chained in time; auto: decided from capture times, size and motion (input_kind.py)
    kind: InputKind = "auto"

    def validate(self) -> None:
        _check_choice(self.kind, InputKind, "input.kind")
        _check(self.max_size >= 0, "input.max_size must be >= 0")
        _check(self.stride >= 1, "input.stride must be >= 1")
        _check(self.video_fps is None or self.video_fps > 0, "input.video_fps must be > 0")
        _check(self.max_frames >= 0, "input.max_frames must be >= 0")
        _check_numbers(self, "input.")


@dataclass
class KeyframeSettings:
    tau_disp: float = 30.0  # new keyframe when mean LK l1 displacement exceeds this (px at 640x480)
    min_tracks: int = 10  # ... or when fewer valid tracks remain
    reference_width: int = 640  # displacements are measured at this image width
    max_corners: int = 400  # Shi-Tomasi corners tracked from each keyframe
    track_width: int = 320  # LK runs at this image width (displacements rescaled); 0: input width
    fb_max_error: float = 1.0  # forward-backward LK error (px at track_width) of a valid track
    last_frame_fraction: float = 0.5  # last frame is a keyframe if it moved >= this * tau_disp

    def validate(self) -> None:
        _check(self.tau_disp > 0, "keyframes.tau_disp must be > 0")
        _check(self.min_tracks >= 1, "keyframes.min_tracks must be >= 1")
        _check(self.max_corners >= self.min_tracks, "keyframes.max_corners must be >= min_tracks")
        _check(self.track_width >= 0, "keyframes.track_width must be >= 0")
        _check(self.fb_max_error > 0, "keyframes.fb_max_error must be > 0")
        _check(self.reference_width >= 1, "keyframes.reference_width must be >= 1")
        _check(self.last_frame_fraction >= 0, "keyframes.last_frame_fraction must be >= 0")
        _check_numbers(self, "keyframes.")


@dataclass
class WindowSettings:
    size: int = 24  # S: new keyframes per submap window
    overlap: int = 1  # O: keyframes shared with the previous window (paper: 1; 3 was worse, docs/experiments.md)
    min_tail: int = 3  # a last window with fewer new keyframes is merged into the previous one

    def validate(self) -> None:
        _check(self.min_tail >= 1, "windows.min_tail must be >= 1")
        _check(self.size >= 2, "windows.size must be >= 2")
        _check(1 <= self.overlap < self.size,
               f"windows.overlap must be >= 1 and below windows.size ({self.size}), got {self.overlap}")


@dataclass
class FrontendSettings:
    kind: FrontendKind = "auto"  # auto: vggt when weights resolve, else colmap
    vggt_weights: Optional[str] = None  # path to model.pt / model.safetensors of facebook/VGGT-1B
    vggt_chunk: int = 8  # frames per DPT head chunk
    colmap_camera_model: ColmapCameraModel = "SIMPLE_RADIAL"  # shared camera model in the COLMAP frontend
    colmap_max_features: int = 4096  # SIFT features per image
    colmap_exhaustive: bool = True  # exhaustive matching inside each window (else sequential)
    # re-adjust a window's SfM model with the sequence's self-calibrated focal fixed when its
    # own focal departs from it by more than this fraction (0: never)
    colmap_refix_focal: float = 0.25
    # single-threaded COLMAP (extraction, matching, mapping): the same input gives the same result
    # (multi-threaded COLMAP registers weak windows differently from run to run)
    colmap_deterministic: bool = True
    # a window whose best model registers fewer than this fraction of its frames fails (its
    # frames become non-keyframes, tracked against the neighbouring submaps)
    colmap_min_registered: float = 0.4
    # frames of a window's model whose 3D points lie more than this factor off the window's median
    # depth are dropped from it (misregistered: they become non-keyframes; 0: keep them); the
    # factor separates good from misregistered frames on real data (docs/experiments.md)
    colmap_max_depth_ratio: float = 10.0
    # compute the next windows' priors while the current window's BA runs (frontends that can:
    # the COLMAP frontend); the results are those of the one-by-one order
    overlap: bool = True
    # windows whose COLMAP SfM runs at the same time with overlap (each single-threaded when
    # deterministic); 0: the CPU cores less one and less the BA worker processes, at most 12
    colmap_workers: int = 0

    def validate(self) -> None:
        _check_choice(self.kind, FrontendKind, "frontend.kind", shown=UserFrontendKind)
        _check_choice(self.colmap_camera_model, ColmapCameraModel, "frontend.colmap_camera_model")
        _check(0.0 <= self.colmap_refix_focal, "frontend.colmap_refix_focal must be >= 0")
        _check(0.0 <= self.colmap_min_registered <= 1.0, "frontend.colmap_min_registered must be in [0, 1]")
        _check(self.colmap_max_depth_ratio == 0 or self.colmap_max_depth_ratio > 1,
               "frontend.colmap_max_depth_ratio must be > 1 (0: off)")
        _check(self.colmap_workers >= 0, "frontend.colmap_workers must be >= 0 (0: automatic)")
        _check(self.vggt_chunk >= 1, "frontend.vggt_chunk must be >= 1")
        _check(self.colmap_max_features >= 1, "frontend.colmap_max_features must be >= 1")
        _check_numbers(self, "frontend.")


@dataclass
class BASettings:
    iterations: int = 550  # joint BA iterations per submap
    lambda_dssim: float = 0.2  # DSSIM mixing weight in L_rgb
    lambda_depth: float = 0.3  # depth-prior weight
    lambda_iso: float = 10.0  # isotropy weight
    tau_depth: float = 0.03  # relative-depth dead zone
    depth_huber: float = 1.0  # Huber joint of the depth residual (relative units; 0: the paper's plain square, unbounded)
    c_max: float = 5.0  # cap of the median-normalised confidence
    eps: float = 1e-6  # numerical stabiliser of the depth term
    black_threshold: float = 0.02  # pixels darker than this in every channel are border, not image
    init_stride: int = 8  # pixel stride of the Gaussian initialisation from depth
    init_scale_factor: float = 0.1  # initial Gaussian scale / nearest-neighbour distance (paper: 0.1)
    views_per_iter: int = 0  # frames rendered per iteration (0: all frames of the window)
    s_k: float = 2.0  # range of k1, k2, k3 (k = s_k tanh(rho))
    s_p: float = 0.05  # range of p1, p2
    # refine the window's poses (frame 0 stays fixed): on | off | auto (off for the COLMAP
    # frontend's priors, which SfM has already bundle-adjusted on SIFT reprojection, and which the
    # photometric refinement moved away from the ground truth: docs/experiments.md; on for
    # VGGT's feed-forward poses, as in the paper)
    refine_poses: PoseRefinement = "auto"
    optimize_calibration: bool = True  # refine focal lengths and principal point
    optimize_distortion: bool = True  # refine k1, k2, k3, p1, p2
    optimize_exposure: bool = True  # per-frame affine exposure
    exposure_stabilized: bool = False  # fix a_1 = b_1 = 0 (brightness reference)
    lr_means: float = 1.6e-4  # times the scene scale (median prior depth of the window)
    lr_quats: float = 1e-3
    lr_scales: float = 5e-3
    lr_opacities: float = 5e-2
    lr_colors: float = 2.5e-3
    lr_pose: float = 1e-3
    lr_focal: float = 1e-3  # on log focal
    lr_pp: float = 1e-1  # on the principal point (px)
    lr_dist: float = 2e-3  # on rho
    lr_exposure: float = 1e-2
    weight_decay: float = 0.01  # AdamW weight decay (Gaussians only)
    anchor_gaussians: bool = False  # Gaussians follow their host frame's pose and the calibration (ba.py); needs init_scale_factor ~0.3
    densify_from: int = 100  # first densification iteration
    densify_until: int = 450  # last densification iteration
    densify_every: int = 100
    densify_grad_threshold: float = 2e-4  # mean image-space gradient norm (normalised coords)
    prune_opacity: float = 0.005
    max_gaussians: int = 400_000
    sh_degree: int = 0  # SH degree of the colours (0: view-independent DC only)
    densify_percent_dense: float = 0.01  # clone below / split above this max scale (x scene scale)
    prune_scale: float = 0.1  # prune Gaussians whose max scale exceeds this (x scene scale)
    seed: int = 0  # view sampling and split noise (combined with the submap index)
    nan_lr_factor: float = 0.5  # learning rates are multiplied by this after a reverted step
    max_nan_reverts: int = 20  # stop the BA (status "degenerate") after this many reverts
    render_backend: RenderBackend = "auto"  # auto: gsplat on CUDA, torch elsewhere
    render_tile_size: int = 0  # rasterizer tile edge (px); 0: the backend default (16 gsplat, 32 C++ CPU, 4 torch-ops)
    # BA worker processes on this machine, sharing its GPU (a submap BA iteration is bound by
    # the host's kernel launches, not by the GPU). 0: automatic (runtime.executors.AUTO_GPU_PROCESSES
    # on CUDA, in process on the CPU); 1: in process. Ignored with --workers / --ray-address.
    processes: int = 0

    def validate(self) -> None:
        _check(self.iterations >= 0, "ba.iterations must be >= 0")
        _check_choice(self.refine_poses, PoseRefinement, "ba.refine_poses")
        _check(self.processes >= 0, "ba.processes must be >= 0 (0: automatic, 1: in process)")
        _check(0.0 <= self.lambda_dssim <= 1.0, "ba.lambda_dssim must be in [0, 1]")
        _check(self.depth_huber >= 0, "ba.depth_huber must be >= 0 (0: plain square)")
        _check(self.init_stride >= 1, "ba.init_stride must be >= 1")
        _check(self.init_scale_factor > 0, "ba.init_scale_factor must be > 0")
        _check(self.s_k > 0 and self.s_p > 0, "ba.s_k and ba.s_p must be > 0")
        _check(self.sh_degree in (0, 1, 2, 3), "ba.sh_degree must be 0..3")
        _check_choice(self.render_backend, RenderBackend, "ba.render_backend")
        _check(self.views_per_iter >= 0, "ba.views_per_iter must be >= 0")
        _check(0 < self.nan_lr_factor <= 1, "ba.nan_lr_factor must be in (0, 1]")
        _check(min(self.lambda_depth, self.lambda_iso, self.tau_depth, self.weight_decay) >= 0,
               "ba.lambda_depth, ba.lambda_iso, ba.tau_depth and ba.weight_decay must be >= 0")
        _check(self.c_max > 0 and self.eps > 0, "ba.c_max and ba.eps must be > 0")
        _check(0 <= self.black_threshold < 1, "ba.black_threshold must be in [0, 1)")
        _check(min(self.densify_from, self.densify_until, self.densify_every) >= 0,
               "ba.densify_from, ba.densify_until and ba.densify_every must be >= 0 (densify_every 0: never)")
        _check(self.densify_grad_threshold >= 0 and self.densify_percent_dense > 0 and self.prune_scale > 0,
               "ba.densify_grad_threshold must be >= 0, ba.densify_percent_dense and ba.prune_scale > 0")
        _check(0 <= self.prune_opacity < 1, "ba.prune_opacity must be in [0, 1)")
        _check(self.max_gaussians >= 1, "ba.max_gaussians must be >= 1")
        _check(self.max_nan_reverts >= 1, "ba.max_nan_reverts must be >= 1")
        _check(self.render_tile_size >= 0, "ba.render_tile_size must be >= 0 (0: the backend's default)")
        _check_seed(self.seed, "ba.seed")
        _check_numbers(self, "ba.")


@dataclass
class GNASettings:
    enabled: bool = True  # refine consecutive-submap scale with Gaussian-native alignment
    min_opacity: float = 0.3  # keep Gaussians at least this opaque
    max_gaussians: int = 4000  # subsample each side to at most this many
    scale_quantile: float = 0.95  # drop Gaussians whose extent exceeds this quantile
    k_neighbors: int = 8  # nearest reference centres per source Gaussian
    eps: float = 1e-4  # covariance stabiliser (normalised units^2)
    tau_schedule: tuple = (0.3, 0.1, 0.03)  # annealed bandwidths (normalised units)
    lambda_det: float = 0.5  # weight of the log-determinant term
    lambda_sp: float = 0.1  # weight of the spacing prior
    max_log_scale_step: float = 0.3  # |u - log s0| bound for sequential alignment
    verify_max_log_scale: float = 0.7  # |u - log s0| search range for loop verification (no keep-if-better)
    iterations_per_stage: int = 40  # max bounded-Brent evaluations per fixed-neighbourhood solve
    refresh_rounds: int = 4  # a stage is re-solved with refreshed neighbourhoods until u moves < u_tol
    u_tol: float = 1e-4  # convergence tolerance on u = log s
    min_selected: int = 50  # GNA fails (success=False) with fewer selected Gaussians on either side
    inlier_mahalanobis: float = 9.0  # a Gaussian "has a counterpart" if its best d^T S^-1 d is at most this
    # Loop verification: GNA "succeeds" when both hold at s* (worse direction, weighted); the
    # thresholds sit between same-scene and other-scene values measured (docs/experiments.md).
    # share of Gaussians with a counterpart (an overlap exists; the colour check rejects other scenes)
    min_inlier_fraction: float = 0.10
    # a sequential join whose Gaussians (almost) never find a counterpart has no evidence behind
    # it: it is re-made by a feature bridge between the submaps' nearest keyframes when one holds
    min_join_fraction: float = 0.02
    min_color_correlation: float = 0.15  # luminance correlation of the counterpart pairs (the same scene)

    def validate(self) -> None:
        _check(self.k_neighbors >= 1, "gna.k_neighbors must be >= 1")
        _check(self.refresh_rounds >= 1, "gna.refresh_rounds must be >= 1")
        _check(self.max_log_scale_step > 0 and self.verify_max_log_scale > 0, "gna scale bounds must be > 0")
        _check(len(self.tau_schedule) >= 1, "gna.tau_schedule needs at least one bandwidth")
        _check(0 <= self.min_inlier_fraction <= 1, "gna.min_inlier_fraction must be in [0, 1]")
        _check(0 <= self.min_join_fraction <= 1, "gna.min_join_fraction must be in [0, 1]")
        _check(-1 <= self.min_color_correlation <= 1, "gna.min_color_correlation must be in [-1, 1]")
        _check(0 <= self.min_opacity <= 1, "gna.min_opacity must be in [0, 1]")
        _check(0 < self.scale_quantile <= 1, "gna.scale_quantile must be in (0, 1]")
        _check(self.max_gaussians >= 1 and self.iterations_per_stage >= 1 and self.min_selected >= 1,
               "gna.max_gaussians, gna.iterations_per_stage and gna.min_selected must be >= 1")
        _check(self.eps > 0 and self.u_tol > 0 and self.inlier_mahalanobis > 0,
               "gna.eps, gna.u_tol and gna.inlier_mahalanobis must be > 0")
        _check(self.lambda_det >= 0 and self.lambda_sp >= 0, "gna.lambda_det and gna.lambda_sp must be >= 0")
        _check(all(isinstance(t, (int, float)) and not isinstance(t, bool) and t > 0 for t in self.tau_schedule),
               f"gna.tau_schedule must hold bandwidths > 0, got {list(self.tau_schedule)!r}")
        _check_numbers(self, "gna.")


@dataclass
class LoopSettings:
    enabled: bool = True
    tau_r: float = 1.05  # retrieval distance threshold
    tau_L: float = 1000.0  # accept only if the GNA loss L* is at most this (paper value; with GNA's scene-radius
    # normalisation L* is about -8 for a true overlap and +16 for another scene, so here it only catches
    # diverged runs: GNA "success" (gna.min_inlier_fraction, gna.min_color_correlation) rejects wrong scenes)
    tau_s: float = 0.20  # ... and |log(s*/s0)| at most this
    max_rotation_deg: float = 90.0  # reject bridges that disagree more with the sequential chain
    min_submap_gap: int = 2  # never match against the immediate predecessor
    # PnP inliers a gap link (successive submaps without a shared keyframe) needs from the feature
    # bridge before pose continuity is used instead; below the loop bridges' 30 because the submaps
    # are neighbours in time (docs/experiments.md)
    gap_min_inliers: int = 20

    def validate(self) -> None:
        _check(self.tau_s > 0 and self.tau_L > 0, "loops.tau_s and loops.tau_L must be > 0")
        _check(self.min_submap_gap >= 2, "loops.min_submap_gap must be >= 2")
        _check(self.gap_min_inliers >= 6, "loops.gap_min_inliers must be >= 6 (PnP needs them)")
        _check(self.tau_r > 0 and self.max_rotation_deg > 0, "loops.tau_r and loops.max_rotation_deg must be > 0")
        _check_numbers(self, "loops.")


@dataclass
class PoseGraphSettings:
    prior_weight: float = 1e6  # strong prior on the first node
    loop_huber: float = 0.1  # robust loss scale on loop edges (on the weighted 7-vector residual)
    loop_loss: LoopLoss = "huber"
    max_iterations: int = 100  # Ceres iterations per re-linearisation
    outer_iterations: int = 10  # re-linearisations (fold increments into the nodes, solve again)
    translation_weight: float = 1.0  # information of the residual's translation part (submap units^-2)
    rotation_weight: float = 1.0  # ... rotation part (rad^-2)
    scale_weight: float = 1.0  # ... log-scale part

    def validate(self) -> None:
        _check_choice(self.loop_loss, LoopLoss, "pose_graph.loop_loss")
        _check(self.prior_weight > 0 and self.loop_huber > 0, "pose_graph weights must be > 0")
        _check(self.outer_iterations >= 1, "pose_graph.outer_iterations must be >= 1")
        _check(self.max_iterations >= 1, "pose_graph.max_iterations must be >= 1")
        _check(min(self.translation_weight, self.rotation_weight, self.scale_weight) > 0,
               "pose_graph translation, rotation and scale weights must be > 0")
        _check_numbers(self, "pose_graph.")


@dataclass
class GlobalBASettings:
    """Global keyframe bundle adjustment after the pose graph (not in the paper): SIFT tracks
    across all keyframes, with the shared focal length and distortion, re-anchor the rigid
    submaps. Opt-in for its time: it takes minutes on a long sequence (docs/benchmarks.md)."""

    enabled: bool = False  # opt-in (--set global_ba.enabled=true)
    neighbours: int = 10  # match each keyframe with this many following keyframes
    # ... and with up to this many later ones that see the same scene (revisits; docs/experiments.md)
    covisible_pairs: int = 20
    covisible_overlap: float = 0.5  # ... each seeing at least this share of the other's view
    max_features: int = 4096  # SIFT features per keyframe (at the input resolution)
    rounds: int = 3  # bundle adjustment rounds (each: adjust, filter, re-triangulate, adjust, filter)
    loss_scale: float = 1.0  # soft-L1 loss scale (px)
    # Ceres iterations per adjustment (fewer rounds of fewer iterations failed the synthetic
    # drift test: docs/experiments.md)
    max_iterations: int = 100
    function_tolerance: float = 0.0  # ... stop earlier at this relative cost change (0: COLMAP's default, never)
    filter_max_reprojection_error: float = 4.0  # drop observations beyond this after each adjustment (px)
    filter_min_tri_angle: float = 1.5  # ... and points seen under a smaller triangulation angle (deg)
    initial_tolerance: float = 3.0  # first triangulation: COLMAP's track thresholds times this
    # seeded RANSAC, single-threaded adjustment: far less run-to-run spread than threaded Ceres, but
    # not bitwise repeatable on every run (docs/experiments.md)
    deterministic: bool = True
    min_keyframes: int = 8  # run only with at least this many keyframes
    min_registered: float = 0.5  # keep the result only if this share of keyframes was adjusted
    max_reprojection_error: float = 2.0  # ... and the final mean reprojection error is at most this (px)
    # refine the shared focal length and distortion (COLMAP OPENCV: k1, k2, p1, p2; the run's k3 is
    # refit away, the principal point stays) with the keyframe poses (better on a full sequence:
    # docs/experiments.md)
    refine_calibration: bool = True
    # keep every pose on its submap's re-anchored transform; off, the keyframes take their
    # adjusted poses and the other frames follow them (tracking.follow_keyframes); the Gaussians
    # stay rigid either way
    rigid_submaps: bool = False
    # register the keyframes that no submap holds (a failed window's, dropped ones) into the
    # adjustment by absolute pose, so they are posed by the tracks and the frames near them follow
    # them (tracking.follow_keyframes); off, those frames follow the adjusted keyframes on either
    # side. Opt-in: better on a synthetic failed window, worse on real motion blur (docs/experiments.md)
    register_unheld_keyframes: bool = False

    def validate(self) -> None:
        _check(self.neighbours >= 1 and self.max_features >= 100 and self.rounds >= 1,
               "global_ba.neighbours and rounds must be >= 1, max_features >= 100")
        _check(self.loss_scale > 0 and self.filter_max_reprojection_error > 0 and self.initial_tolerance >= 1,
               "global_ba.loss_scale and filter_max_reprojection_error must be > 0, initial_tolerance >= 1")
        _check(0 < self.min_registered <= 1 and self.min_keyframes >= 3,
               "global_ba.min_registered must be in (0, 1], min_keyframes >= 3")
        _check(self.covisible_pairs >= 0 and 0 < self.covisible_overlap <= 1,
               "global_ba.covisible_pairs must be >= 0 and covisible_overlap in (0, 1]")
        _check(self.max_iterations >= 1 and self.function_tolerance >= 0,
               "global_ba.max_iterations must be >= 1 and function_tolerance >= 0")
        _check(self.filter_min_tri_angle >= 0 and self.max_reprojection_error > 0,
               "global_ba.filter_min_tri_angle must be >= 0 and max_reprojection_error > 0")
        _check_numbers(self, "global_ba.")


@dataclass
class TrackingSettings:
    enabled: bool = True  # estimate every non-keyframe's pose (else interpolate)
    iterations: int = 90  # SE(3) refinement iterations per frame
    lr_pose: float = 4e-3  # Adam step on the rotation (rad)
    lr_translation: float = 3e-3  # Adam step on the translation, as a fraction of the median rendered depth
    pyramid_levels: int = 1  # coarse-to-fine: iterations split over this many resolutions (factor 2; 1: full resolution only)
    optimizer: TrackingOptimizer = "adam"  # adam: iterations = steps; lbfgs: iterations = function evaluations
    lr_final_factor: float = 0.1  # learning rates decay exponentially to this fraction
    batch_size: int = 16  # frames per render call
    optimize_exposure: bool = True  # per-frame affine exposure (a, b), initialised from the previous keyframe
    lr_exposure: float = 1e-2
    min_alpha: float = 0.5  # photometric loss only where the submap covers the pixel
    black_threshold: float = 0.02  # pixels darker than this in every channel are border, not image
    render_backend: RenderBackend = "auto"  # rasterizer; auto: gsplat on CUDA, torch on CPU

    def validate(self) -> None:
        _check(self.iterations >= 0, "tracking.iterations must be >= 0")
        _check_choice(self.render_backend, RenderBackend, "tracking.render_backend")
        _check(self.batch_size >= 1, "tracking.batch_size must be >= 1")
        _check(0 < self.lr_final_factor <= 1, "tracking.lr_final_factor must be in (0, 1]")
        _check_choice(self.optimizer, TrackingOptimizer, "tracking.optimizer")
        _check(self.pyramid_levels >= 1, "tracking.pyramid_levels must be >= 1")
        _check(0 <= self.min_alpha <= 1, "tracking.min_alpha must be in [0, 1]")
        _check(0 <= self.black_threshold < 1, "tracking.black_threshold must be in [0, 1)")
        _check_numbers(self, "tracking.")


@dataclass
class ExportSettings:
    camera_model: ExportCameraModel = "OPENCV"  # OPENCV (k3 held at 0) or FULL_OPENCV (keeps k3)
    text: bool = False  # also write the COLMAP model as text
    copy_images: bool = False  # copy frames into OUT/images instead of linking
    per_submap_cameras: bool = False  # one COLMAP camera per submap instead of one shared
    undistorted: bool = True  # write OUT/undistorted for the original 3DGS code
    max_points: int = 100_000  # cap on points3D (Gaussian-centre points, when measured tracks are off or fail)
    min_point_opacity: float = 0.5
    # points3D of a video from measured tracks: SIFT on every frame, matched with the neighbouring
    # keyframes, triangulated with the final poses and camera (held); off: Gaussian centres
    measured_tracks: bool = True
    track_features: int = 4096  # SIFT features per frame for the tracks (at the input resolution)
    track_neighbours: int = 5  # each keyframe matched with this many following keyframes
    track_partners: int = 2  # each other frame matched with this many keyframes on either side

    def validate(self) -> None:
        _check_choice(self.camera_model, ExportCameraModel, "export.camera_model")
        _check(self.max_points >= 0, "export.max_points must be >= 0")
        _check(0 <= self.min_point_opacity <= 1, "export.min_point_opacity must be in [0, 1]")
        _check_numbers(self, "export.")
        _check(self.track_features >= 100 and self.track_neighbours >= 1 and self.track_partners >= 1,
               "export.track_features must be >= 100, track_neighbours and track_partners >= 1")


@dataclass
class SfMSettings:
    """Photo collections (``input.kind`` photos): one COLMAP SfM over every photo, then the final
    adjustment of the camera (one focal, k1, k2, the principal point under a prior at the image
    centre) with every pose and point (colmap_vggtgs/sfm)."""

    max_image_size: int = 3200  # longest side SIFT and the SfM work at (px; COLMAP's own cap); 0: the input size
    max_features: int = 8192  # SIFT features per photo (COLMAP's default)
    exhaustive_up_to: int = 30  # match all pairs up to this many photos, else retrieval pairs
    retrieval_neighbours: int = 20  # ... each photo with its this many most similar ones (VLAD)
    sequential_neighbours: int = 3  # ... and with its neighbours in file order
    camera_model: ColmapCameraModel = "SIMPLE_RADIAL"  # the mapper's model (COLMAP's default), refined as RADIAL after
    min_registered: float = 0.5  # fail when fewer than this share of the photos registers in one model
    principal_point: PrincipalPointMode = "auto"  # auto: estimated under a prior at the centre; on: free; off: centre
    principal_point_prior: float = 0.02  # standard deviation of that prior (fraction of the longer side)
    rounds: int = 2  # re-triangulate, filter and adjust this many times after the calibration
    filter_max_reprojection_error: float = 4.0  # drop observations beyond this after each adjustment (px)
    filter_min_tri_angle: float = 1.5  # ... and points seen under a smaller triangulation angle (deg)
    max_iterations: int = 100  # Ceres iterations per adjustment
    loss_scale: float = 1.0  # soft-L1 robust loss scale of the adjustment (px)

    def validate(self) -> None:
        _check_numbers(self, "sfm.")
        _check(self.loss_scale > 0, "sfm.loss_scale must be > 0")
        _check(self.max_image_size >= 0 and self.max_features >= 100,
               "sfm.max_image_size must be >= 0 and sfm.max_features >= 100")
        _check(self.exhaustive_up_to >= 2 and self.retrieval_neighbours >= 1 and self.sequential_neighbours >= 0,
               "sfm.exhaustive_up_to must be >= 2, retrieval_neighbours >= 1, sequential_neighbours >= 0")
        _check_choice(self.camera_model, ColmapCameraModel, "sfm.camera_model")
        _check(0 < self.min_registered <= 1, "sfm.min_registered must be in (0, 1]")
        _check_choice(self.principal_point, PrincipalPointMode, "sfm.principal_point")
        _check(0 < self.principal_point_prior < 1, "sfm.principal_point_prior must be in (0, 1)")
        _check(self.rounds >= 0 and self.max_iterations >= 1, "sfm.rounds must be >= 0, max_iterations >= 1")
        _check(self.filter_max_reprojection_error > 0 and self.filter_min_tri_angle >= 0,
               "sfm.filter_max_reprojection_error must be > 0 and filter_min_tri_angle >= 0")


@dataclass
class Settings:
    """All settings of a run. Field defaults are the paper's; runs start from a preset (PRESETS)."""

    preset: PresetName = "default"
    device: str = "auto"  # a DeviceName, or "cuda:K"
    seed: int = 0
    input: InputSettings = field(default_factory=InputSettings)
    keyframes: KeyframeSettings = field(default_factory=KeyframeSettings)
    windows: WindowSettings = field(default_factory=WindowSettings)
    frontend: FrontendSettings = field(default_factory=FrontendSettings)
    ba: BASettings = field(default_factory=BASettings)
    gna: GNASettings = field(default_factory=GNASettings)
    loops: LoopSettings = field(default_factory=LoopSettings)
    pose_graph: PoseGraphSettings = field(default_factory=PoseGraphSettings)
    global_ba: GlobalBASettings = field(default_factory=GlobalBASettings)
    sfm: SfMSettings = field(default_factory=SfMSettings)
    tracking: TrackingSettings = field(default_factory=TrackingSettings)
    export: ExportSettings = field(default_factory=ExportSettings)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        _check(self.device in get_args(DeviceName) or self.device.startswith("cuda:"),
               f"device must be {_either(DeviceName)}, got {self.device!r}")
        _check_seed(self.seed, "seed")
        for f in fields(self):
            v = getattr(self, f.name)
            if is_dataclass(v):
                _check_numbers(v, f.name + ".")  # also sections without a validate() of their own
                if hasattr(v, "validate"):
                    v.validate()

    # -- construction ---------------------------------------------------------
    @classmethod
    def from_preset(cls, name: PresetName = "default") -> "Settings":
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
        s = cls()
        s = s.merged(PRESETS[name])
        s.preset = name
        return s

    def merged(self, overrides: dict[str, Any]) -> "Settings":
        """A copy with nested overrides applied, e.g. ``{"ba": {"iterations": 100}}``."""
        d = self.to_dict()
        _deep_update(d, overrides, path="")
        return Settings.from_dict(d)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Settings":
        return _build(cls, d, "")

    @classmethod
    def from_yaml(cls, path: str | Path, base: Optional["Settings"] = None) -> "Settings":
        import yaml

        try:
            data = yaml.safe_load(Path(path).read_text()) or {}
        except OSError as e:
            raise ConfigError(f"cannot read config file {path}: {e.strerror}") from e
        except UnicodeDecodeError as e:
            raise ConfigError(f"config file {path} is not a text file (no UTF-8 at byte {e.start})") from e
        except yaml.YAMLError as e:
            raise ConfigError(f"config file {path} is not valid YAML: {e}") from e
        if not isinstance(data, dict):
            raise ConfigError(f"config file {path} must hold a mapping, found {type(data).__name__}")
        base = base or cls.from_preset(data.get("preset", "default"))
        return base.merged(data)

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(dataclasses.asdict(self))

    def to_yaml(self) -> str:
        import yaml

        return yaml.safe_dump(self.to_dict(), sort_keys=False)


# The default preset departs from the paper's BA and tracking budgets and working size: faster
# and more accurate on real data (docs/experiments.md).
PRESETS: dict[str, dict[str, Any]] = {
    "default": {
        "input": {"max_size": 320},
        "ba": {"iterations": 160, "views_per_iter": 4, "init_stride": 4, "densify_from": 40,
               "densify_until": 120, "densify_every": 40},
        # the non-keyframes of a submap in one render call: a GPU tracking iteration at 320 px costs
        # about the same for 8 or 64 frames (the CPU settings keep 8)
        "tracking": {"iterations": 30, "batch_size": 64},
    },
    "paper": {},  # the paper's hyper-parameters (the dataclass defaults): 640 px, 550 BA iterations
}
# ``accurate``: the default preset plus the global keyframe BA (not in the paper), Ceres on every
# core, and the non-keyframes interpolated between the adjusted keyframes instead of tracked
# against the rigid submaps, which the adjusted keyframes have left (docs/experiments.md)
PRESETS["accurate"] = {**PRESETS["default"],
                       "global_ba": {"enabled": True, "deterministic": False},
                       "tracking": {**PRESETS["default"]["tracking"], "enabled": False}}


# CPU-appropriate settings applied when the run is on the CPU (--device cpu, or --device auto
# on a machine without a GPU), for every key the user did not set explicitly (a preset's
# values are not the user's: --preset paper on a CPU still runs CPU-sized). They are the
# default preset's budgets, sized for the 2-core CPU first (docs/benchmarks.md), with the
# CPU's tracking batch (the CPU renders frame after frame: a bigger batch saves it nothing).
CPU_AUTO = {**PRESETS["default"], "tracking": {**PRESETS["default"]["tracking"], "batch_size": 8}}


def adapt_settings_for_cpu(settings: Settings, user_keys: set[tuple[str, str]]) -> Settings:
    """``settings`` with :data:`CPU_AUTO` applied to every ``(section, key)`` not in ``user_keys``."""
    ov: dict[str, dict] = {}
    for section, values in CPU_AUTO.items():
        for k, v in values.items():
            if (section, k) not in user_keys:
                ov.setdefault(section, {})[k] = v
    if not ov:
        return settings
    log.info("running on the CPU: using CPU settings %s (override any with --set or --config)",
             ", ".join(f"{s}.{k}={v}" for s, d in ov.items() for k, v in d.items()))
    return settings.merged(ov)


def settings_for_device(settings: Settings, device_type: str,
                        user_keys: Optional[set[tuple[str, str]]] = None) -> Settings:
    """The settings a run on ``device_type`` ("cpu", "cuda") uses: on the CPU, with
    ``settings.device == "auto"`` or for a CLI run (``user_keys`` given: the keys the user set),
    :func:`adapt_settings_for_cpu`; otherwise ``settings`` unchanged (library callers who pass
    explicit settings with device "cpu" and no ``user_keys`` get exactly those)."""
    if device_type == "cpu" and (settings.device == "auto" or user_keys is not None):
        return adapt_settings_for_cpu(settings, user_keys or set())
    return settings


def parse_set_items(items, default_section: Optional[str] = None) -> dict[str, dict[str, Any]]:
    """``--set SECTION.KEY=VALUE`` strings (VALUE read as YAML) -> ``{section: {key: value}}``.

    ``default_section``: the section of items written as plain ``KEY=VALUE``.
    Raises ConfigError on an item without ``=`` or without a section.
    """
    import yaml

    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if "." not in key and default_section:
            key = f"{default_section}.{key}"
        if not sep or "." not in key:
            raise ConfigError(f"--set expects SECTION.KEY=VALUE, got {item!r}")
        section, _, name = key.partition(".")
        try:
            out.setdefault(section, {})[name] = yaml.safe_load(raw)
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML ({e})") from e
    return out


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


# numpy's legacy seeding (np.random.seed) takes 0 .. 2**32 - 1
MAX_SEED = 2**32 - 1


def _check_seed(seed: int, name: str) -> None:
    _check(not isinstance(seed, bool) and isinstance(seed, int) and 0 <= seed <= MAX_SEED,
           f"{name} must be an integer in 0..{MAX_SEED}, got {seed!r}")


def _check_numbers(section, prefix: str) -> None:
    """Every number of a settings section is finite (a NaN passes every ``<`` / ``>`` check and an
    infinity most of them), and every learning rate (``lr_*``) is >= 0."""
    for f in fields(section):
        v = getattr(section, f.name)
        values = v if isinstance(v, (tuple, list)) else (v,)
        for x in values:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                continue
            _check(math.isfinite(x), f"{prefix}{f.name} must be a finite number, got {x!r}")
            if f.name.startswith("lr_"):
                _check(x >= 0, f"{prefix}{f.name} is a learning rate and must be >= 0, got {x!r}")


def _either(choices) -> str:
    """``"a, b or c"`` for a Literal."""
    names = list(get_args(choices))
    return ", ".join(names[:-1]) + " or " + names[-1] if len(names) > 1 else names[0]


def _check_choice(value: str, choices, name: str, shown=None) -> None:
    """ConfigError unless ``value`` is one of the Literal ``choices`` (``shown``: those the message names)."""
    _check(value in get_args(choices), f"{name} must be {_either(shown or choices)}, got {value!r}")


def _to_plain(v):
    if isinstance(v, dict):
        return {k: _to_plain(x) for k, x in v.items()}
    if isinstance(v, tuple):
        return [_to_plain(x) for x in v]
    return v


# Settings that no longer exist, each with why: a config file that still names one (an older
# run's OUT/config.yaml given to --config) loads with a warning instead of failing.
RETIRED_SETTINGS = {
    "export.final_calibration_iterations": "it was never used (the export takes the consensus of the "
                                           "submaps' calibrations)",
}


def _deep_update(d: dict, upd: dict, path: str) -> None:
    for k, v in upd.items():
        key = f"{path}{k}"
        if key in RETIRED_SETTINGS:
            log.warning("ignoring the retired setting %s: %s", key, RETIRED_SETTINGS[key])
            continue
        if k not in d:
            raise ConfigError(f"unknown setting {key!r}")
        if isinstance(d[k], dict):
            if not isinstance(v, dict):
                raise ConfigError(f"setting {key!r} is a section; expected a mapping, got {v!r}")
            _deep_update(d[k], v, key + ".")
        else:
            d[k] = v


def _build(cls, d: dict, path: str):
    kwargs = {}
    names = {f.name: f for f in fields(cls)}
    for k, v in d.items():
        if k not in names:
            raise ConfigError(f"unknown setting {path + k!r}")
        f = names[k]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if is_dataclass(default):
            if not isinstance(v, dict):
                raise ConfigError(f"setting {path + k!r} is a section; expected a mapping")
            kwargs[k] = _build(type(default), v, path + k + ".")
        else:
            kwargs[k] = _coerce(v, default, path + k)
    try:
        obj = cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"bad settings for {path or 'root'}: {e}") from e
    if path:
        _check_numbers(obj, path)
        if hasattr(obj, "validate"):
            obj.validate()
    return obj


def _coerce(v, default, key: str):
    if default is None or v is None:
        return v
    if isinstance(default, bool):
        if not isinstance(v, bool):
            raise ConfigError(f"setting {key!r} must be true or false, got {v!r}")
        return v
    if isinstance(default, int):
        if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                or int(v) != v):
            raise ConfigError(f"setting {key!r} must be an integer, got {v!r}")
        return int(v)
    if isinstance(default, float):
        if isinstance(v, str):  # YAML 1.1 (PyYAML) reads "1e-3" (no dot) as a string
            try:
                return float(v)
            except ValueError:
                pass
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"setting {key!r} must be a number, got {v!r}")
        return float(v)
    if isinstance(default, tuple):
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"setting {key!r} must be a list, got {v!r}")
        return tuple(v)
    if isinstance(default, str) and isinstance(v, bool):  # YAML 1.1 reads on / off (and yes / no) as booleans
        return "on" if v else "off"
    if isinstance(default, str) and not isinstance(v, str):
        raise ConfigError(f"setting {key!r} must be a string, got {v!r}")
    return v
