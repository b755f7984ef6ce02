"""Weights-free prior: pycolmap structure-from-motion inside one window (CPU, offline).

Per window:

1. the window's images are written as PNG (working resolution) into a temporary folder;
2. SIFT extraction with one shared camera (``CameraMode.SINGLE``, model from the
   settings, focal prior 1.2 * max(W, H), as COLMAP does without EXIF);
3. matching: exhaustive inside the window (``colmap_exhaustive``; S <= ~27 frames is
   affordable), else sequential;
3b. focal self-calibration: when enough verified pairs are homographies of a rotating
   camera (hand-held video often is), the focal length is estimated from them
   (:func:`focal_from_homographies`) and replaces the 1.2 * max(W, H) guess as a prior;
   in low-parallax windows incremental SfM otherwise drifts to a wrong focal length;
4. incremental mapping; the reconstruction with the most registered images (then
   points) is kept; when fewer than 80 % of the frames register, the mapping is re-run
   on the same matches with COLMAP's stricter initialisation and the self-calibrated
   focal held fixed (it rescues most poorly registered windows: docs/experiments.md);
4b. when the kept model's focal departs from the self-calibrated one by more than 25 %,
   it is bundle-adjusted again with that focal fixed (same registration; see
   :meth:`ColmapFrontend._refix_focal`): the low-parallax focal / baseline trade-off
   otherwise gives the submap a camera path far too long for its depth;
5. conversion to a :class:`WindowPrior`:

   * ``cam_from_world`` window-local: the first *registered* frame is the identity;
   * K from the COLMAP camera (COLMAP's +0.5 pixel convention converted to OpenCV by
     :meth:`Camera.from_colmap`); the prior's shared camera has zero distortion as
     every frontend's (the COLMAP radial estimate is logged, not passed on);
   * sparse z-depth: every triangulated point is written at the pixels where it is
     observed (its keypoint, splatted to a ``splat x splat`` neighbourhood, nearest
     depth wins); ``valid`` marks those pixels;
   * confidence per observation ``sqrt(track length) / (1 + reprojection error px)``;
   * the window unit is normalised so that the median valid depth is 1.

Partial registration: frames COLMAP could not register are *dropped* from the prior
(``prior.frame_indices`` lists the frames kept, in window order) and logged; the
pipeline treats them as non-keyframes. When the window's first frame is among them,
the prior is anchored at the first registered frame (and the overlap with the previous
window is lost: the pipeline should check ``prior.frame_indices[0]``). No model with
at least two registered frames and ``min_points3D`` points raises :class:`FrontendError`.

Concurrency: :meth:`ColmapFrontend.submit` runs windows on a pool of threads
(``frontend.colmap_workers``; pycolmap releases the interpreter lock while COLMAP works), so
the pipeline computes the next windows' priors while the current window's BA runs. The
result of every window is the one that calls to :meth:`~ColmapFrontend.infer` in submission
order would give: the only state shared between windows, the sequence's self-calibrated
focal lengths, is kept in submission order (:class:`_FocalBoard`), and each window's own
COLMAP work is single-threaded in deterministic mode.
"""

from __future__ import annotations

import logging
import os
import tempfile
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
from scipy.optimize import minimize_scalar

from ..camera import Camera
from ..config import FrontendSettings
from ..errors import FrontendError
from ..sfm.workspace import quiet_colmap
from ..types import Frame, WindowPrior
from .base import Frontend, build_prior, check_window

logger = logging.getLogger(__name__)

FOCAL_PRIOR_FACTOR = 1.2  # COLMAP's default focal guess without EXIF: 1.2 * max(W, H)
RANSAC_SEED = 0  # two-view geometry RANSAC (COLMAP's default, -1, is a new seed every run)
REFIX_BA_ITERATIONS = 300  # Ceres iterations per re-adjustment at a fixed focal (see _refix_focal)
REFIX_MAX_ERROR_PX = 4.0  # points reprojecting worse after it are removed
# A window whose best model has a focal this many times away from the self-calibrated one
# (after the re-adjustment) fails: such submaps' camera paths do not fit their depth, and the
# chain of submaps inherits that (docs/experiments.md).
MAX_FOCAL_DEPARTURE = 2.0
# frontend.colmap_workers = 0: the cores less one (this process) and ``reserved_cores`` (BA
# worker processes), at most this many
MAX_AUTO_WORKERS = 12


class _FocalBoard:
    """Every window's self-calibrated focal in submission order, shared by concurrent windows.

    Window ``t`` publishes its own estimate (or None) as soon as its matching is done, then
    reads the estimates of windows ``<= t``, waiting for the earlier ones; the earlier
    windows were submitted first and publish before they wait on anything, so the wait ends.
    A window that fails before its estimate publishes None (see ``ColmapFrontend._infer_ticket``).
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._next = 0
        self._entries: dict[int, tuple[Optional[tuple[int, int]], Optional[float]]] = {}
        self._closed = False

    def reserve(self) -> int:
        with self._cond:
            t, self._next = self._next, self._next + 1
            return t

    def publish(self, ticket: int, size: Optional[tuple[int, int]], focal: Optional[float]) -> None:
        """First call per ticket wins (a failing window publishes None in a finally)."""
        with self._cond:
            if ticket not in self._entries:
                self._entries[ticket] = (size, focal)
                self._cond.notify_all()

    def sequence(self, ticket: int, size: tuple[int, int]) -> list[float]:
        """The estimates of windows ``<= ticket`` since the last change of image size, in order."""
        def ready() -> bool:
            return all(t in self._entries for t in range(ticket + 1))

        with self._cond:
            self._cond.wait_for(lambda: self._closed or ready())
            if not ready():
                raise FrontendError("colmap frontend: stopped before an earlier window finished")
            out = []
            for t in range(ticket, -1, -1):
                sz, f = self._entries[t]
                if sz != size:
                    break
                if f is not None:
                    out.append(f)
            return out[::-1]

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()




class ColmapFrontend(Frontend):
    """pycolmap SfM per window (see the module docstring)."""

    name = "colmap"
    concurrent = True  # submit() runs windows on a thread pool

    def __init__(self, settings: Optional[FrontendSettings] = None, splat: int = 3,
                 num_threads: int = -1, workdir: Optional[Path] = None,
                 fix_self_calibrated_focal: bool = False, relaxed_init: bool = True,
                 min_registered_fraction: float = 0.8, max_retries: int = 2, min_points3D: int = 100,
                 refix_focal_departure: Optional[float] = None):
        """``splat``: odd side of the square each observation's depth is written to;
        ``workdir``: keep COLMAP's files there, one sub-folder per window (None: a temporary folder);
        ``fix_self_calibrated_focal``: hold the homography focal fixed in COLMAP's BA
        (it registered fewer frames with worse rotations on real data, so it is off);
        ``relaxed_init``: accept initial pairs with >= 50 inliers and >= 4 deg
        triangulation angle (COLMAP: 100 and 16, tuned for photo collections);
        ``min_registered_fraction`` / ``max_retries``: when fewer frames register, the
        mapping is re-run (same features and matches) with the other initialisation rule,
        then with the focal length fixed at the self-calibrated value, up to
        ``max_retries`` times; the run registering most frames (then most points) wins;
        ``min_points3D``: models with fewer triangulated points do not count (their
        sparse depth could not initialise a map);
        ``refix_focal_departure``: when the SfM focal departs from the self-calibrated focal
        by more than this fraction, the model is re-adjusted with that focal fixed
        (:meth:`_refix_focal`; 0 turns it off; None: ``settings.colmap_refix_focal``)."""
        self.settings = settings or FrontendSettings()
        if splat < 1 or splat % 2 == 0:
            raise ValueError(f"splat must be a positive odd number, got {splat}")
        self.splat = splat
        self.num_threads = num_threads
        self.workdir = workdir  # keep the COLMAP files there (debugging); None: a temp folder
        self.last_timings: dict[str, float] = {}
        self.fix_self_calibrated_focal = fix_self_calibrated_focal
        self.min_registered_fraction = min_registered_fraction
        self.max_retries = max_retries
        self.min_points3D = min_points3D
        self.relaxed_init = relaxed_init
        self.refix_focal_departure = (self.settings.colmap_refix_focal if refix_focal_departure is None
                                      else refix_focal_departure)
        # extraction, matching, mapping and the re-adjustment single-threaded: COLMAP's results
        # then do not depend on thread scheduling (with threads, even the image ids follow the
        # order in which extraction finishes)
        self.deterministic = bool(self.settings.colmap_deterministic)
        self._board = _FocalBoard()  # the sequence's self-calibrated focals, in window order
        self._local = threading.local()  # per-window state: ticket, self-calibrated focal
        self._pool: Optional[ThreadPoolExecutor] = None
        self._busy_lock = threading.Lock()
        self._busy_seconds = 0.0  # summed wall time of every window's prior (all threads)
        self.reserved_cores = 0  # cores kept busy elsewhere (BA worker processes); see workers

    @property
    def focal_prior(self) -> Optional[float]:
        """The current window's self-calibrated focal (px), None before or without one."""
        return getattr(self._local, "focal_prior", None)

    @focal_prior.setter
    def focal_prior(self, value: Optional[float]) -> None:
        self._local.focal_prior = value

    @property
    def busy_seconds(self) -> float:
        """Summed wall time of every window's prior (all threads)."""
        return self._busy_seconds

    @property
    def capacity(self) -> int:
        """Windows :meth:`submit` runs at the same time (:attr:`workers`)."""
        return self.workers

    @property
    def workers(self) -> int:
        """Windows :meth:`submit` runs at the same time."""
        n = int(self.settings.colmap_workers)
        if n > 0:
            return n
        if not self.deterministic:  # each window already uses every core
            return 1
        return max(1, min(MAX_AUTO_WORKERS, (os.cpu_count() or 2) - 1 - int(self.reserved_cores)))

    # ------------------------------------------------------------------
    def infer(self, frames: list[Frame], images: np.ndarray) -> WindowPrior:
        """Prior for one window; ``images`` [S, H, W, 3] float32 in [0, 1]."""
        return self._infer_ticket(self._board.reserve(), frames, images)

    def submit(self, frames: list[Frame], images: np.ndarray) -> "Future[WindowPrior]":
        """:meth:`infer` on the thread pool; the result is the one that calls to :meth:`infer`
        in the order of the submissions would give (see the module docstring)."""
        ticket = self._board.reserve()  # in the caller's thread: submission order is window order
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="colmap-window")
        return self._pool.submit(self._infer_ticket, ticket, frames, images)

    def close(self) -> None:
        """Stop the pool: windows not started are cancelled, running ones finish."""
        self._board.close()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def _infer_ticket(self, ticket: int, frames: list[Frame], images: np.ndarray) -> WindowPrior:
        t0 = time.perf_counter()
        self._local.ticket = ticket
        self.focal_prior = None
        shape = np.shape(images)
        size = (int(shape[2]), int(shape[1])) if len(shape) == 4 else None  # check_window rejects others
        try:
            S, H, W = check_window(frames, images, min_frames=2)
            if self.workdir is not None:
                work = Path(self.workdir) / f"window_{ticket:03d}"
                work.mkdir(parents=True, exist_ok=True)
                return self._run(frames, images, work)
            with tempfile.TemporaryDirectory(prefix="colmap_vggtgs_") as tmp:
                return self._run(frames, images, Path(tmp))
        finally:
            self._board.publish(ticket, size, None)  # no-op when the window published its estimate
            with self._busy_lock:
                self._busy_seconds += time.perf_counter() - t0

    # ------------------------------------------------------------------
    def _run(self, frames: list[Frame], images: np.ndarray, work: Path) -> WindowPrior:
        import pycolmap

        with quiet_colmap():
            return self._run_colmap(pycolmap, frames, images, work)

    def _run_colmap(self, pycolmap, frames: list[Frame], images: np.ndarray, work: Path) -> WindowPrior:
        S, H, W = images.shape[:3]
        s = self.settings
        timings: dict[str, float] = {}
        t = time.perf_counter()
        image_dir = work / "images"
        image_dir.mkdir(exist_ok=True)
        local_names = [f"{i:04d}.png" for i in range(S)]  # frame names may hold sub-folders
        for name, img in zip(local_names, images):
            u8 = np.clip(np.round(np.asarray(img) * 255.0), 0, 255).astype(np.uint8)
            if not cv2.imwrite(str(image_dir / name), cv2.cvtColor(u8, cv2.COLOR_RGB2BGR)):
                raise FrontendError(f"colmap frontend: cannot write temporary image {image_dir / name}")
        db_path = work / "database.db"
        if db_path.exists():
            db_path.unlink()

        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = s.colmap_camera_model
        reader.default_focal_length_factor = FOCAL_PRIOR_FACTOR
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = self._threads
        extraction.use_gpu = False
        extraction.sift.max_num_features = s.colmap_max_features
        pycolmap.extract_features(db_path, image_dir, image_names=local_names,
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
        timings["extract"] = time.perf_counter() - t

        t = time.perf_counter()
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = self._threads
        matching.use_gpu = False
        # Two-view RANSAC draws a fresh random seed per run unless given one; the registration
        # of weak windows then changes from run to run (docs/experiments.md).
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.random_seed = RANSAC_SEED
        if s.colmap_exhaustive:
            pycolmap.match_exhaustive(db_path, matching_options=matching, verification_options=verification,
                                      device=pycolmap.Device.cpu)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = 10
            pycolmap.match_sequential(db_path, matching_options=matching, pairing_options=pairing,
                                      verification_options=verification,
                                      device=pycolmap.Device.cpu)
        timings["match"] = time.perf_counter() - t
        self.focal_prior = None
        focal_fixed = self._set_focal_prior(pycolmap, db_path, W, H)

        t = time.perf_counter()
        # Attempts: the configured one first; if it leaves many frames unregistered, the
        # other initialisation rule and (when self-calibrated) a fixed focal length.
        attempts = [(self.relaxed_init, focal_fixed and self.fix_self_calibrated_focal)]
        for alt in [(not self.relaxed_init, focal_fixed), (self.relaxed_init, focal_fixed)]:
            if alt not in attempts:
                attempts.append(alt)
        attempts = attempts[: 1 + max(0, self.max_retries)]
        target = int(np.ceil(self.min_registered_fraction * S))
        rec, errors = None, []
        for k, (relaxed, fix_focal) in enumerate(attempts):
            try:
                cand = self._map(pycolmap, db_path, image_dir, work / f"sparse{k}", S, relaxed, fix_focal)
            except Exception as e:  # pycolmap raises plain RuntimeError/ValueError
                errors.append(str(e))
                continue
            if cand is not None and (rec is None or self._rank(cand) > self._rank(rec)):
                rec = cand
            n_reg = 0 if rec is None else rec.num_reg_images()
            if n_reg >= target and self._focal_plausible(rec):
                break
            if k + 1 < len(attempts):
                logger.info("colmap frontend: %d/%d frames registered; retrying the mapping with "
                            "relaxed_init=%s, fixed focal=%s", n_reg, S, *attempts[k + 1])
        timings["map"] = time.perf_counter() - t
        self.last_timings = timings
        logger.debug("colmap frontend: window %s..%s: features %.1f s, matching %.1f s, mapping %.1f s (%d run(s))",
                     frames[0].name, frames[-1].name, timings["extract"], timings["match"], timings["map"],
                     k + 1)
        if rec is None:
            why = f" ({'; '.join(errors)})" if errors else ""
            raise FrontendError(
                f"colmap frontend: no reconstruction for the window {frames[0].name}..{frames[-1].name} "
                f"({S} frames): no model with >= 2 registered frames and >= {self.min_points3D} "
                f"triangulated points (too few matches, blur, or too little parallax){why}")
        if self.focal_prior is not None and self.refix_focal_departure > 0:
            rec = self._refix_focal(pycolmap, rec)
        if s.colmap_max_depth_ratio > 0:
            dropped = drop_depth_outliers(rec, s.colmap_max_depth_ratio)
            if dropped:
                by_local = dict(zip(local_names, (f.name for f in frames)))
                logger.warning("colmap frontend: %d frame(s) whose points lie over %gx off the window's median "
                               "depth dropped from the model (misregistered; tracked as non-keyframes): %s",
                               len(dropped), s.colmap_max_depth_ratio,
                               ", ".join(by_local.get(n, n) for n in sorted(dropped)))
        n_min = max(2, int(np.ceil(s.colmap_min_registered * S)))
        if rec.num_reg_images() < n_min:
            # A barely registered window's submap has a camera path far too long for its depth,
            # and the scale of every later submap follows it (docs/experiments.md).
            raise FrontendError(
                f"colmap frontend: only {rec.num_reg_images()} of {S} frames of the window "
                f"{frames[0].name}..{frames[-1].name} registered (need {n_min}, "
                f"frontend.colmap_min_registered={s.colmap_min_registered:g}): too little parallax or texture")
        if not self._focal_plausible(rec):
            raise FrontendError(
                f"colmap frontend: the window {frames[0].name}..{frames[-1].name} only reconstructs with a focal "
                f"length of {_focal(rec):.0f} px, more than {MAX_FOCAL_DEPARTURE:g}x away from the "
                f"self-calibrated {self.focal_prior:.0f} px: its camera path and depth would not fit the others")
        return self._to_prior(rec, frames, images, local_names)

    @property
    def _threads(self) -> int:
        """COLMAP's thread count: 1 in deterministic mode."""
        return 1 if self.deterministic else self.num_threads

    def _focal_departure(self, rec) -> float:
        """|log(model focal / self-calibrated focal)|."""
        return abs(float(np.log(_focal(rec) / self.focal_prior)))

    def _focal_plausible(self, rec) -> bool:
        """False when the model's focal is more than MAX_FOCAL_DEPARTURE x from the prior."""
        if rec is None or self.focal_prior is None:
            return rec is not None
        return self._focal_departure(rec) <= np.log(MAX_FOCAL_DEPARTURE)

    def _rank(self, rec) -> tuple[bool, int, int]:
        """Models with a plausible focal first, then more registered frames, then more points."""
        return (self._focal_plausible(rec),) + _rank(rec)

    # ------------------------------------------------------------------
    def _refix_focal(self, pycolmap, rec):
        """Re-adjust a model whose SfM focal departs from the self-calibrated focal.

        With little parallax, focal length and baseline trade off in SfM: a window can end at a
        focal far from the true one with camera paths too long for their depth, and the submap
        chain inherits that scale (docs/experiments.md). Both solutions reproject equally well, so the model is bundle-adjusted again with the focal fixed at
        the self-calibrated value (same registration and tracks; points that end above
        ``REFIX_MAX_ERROR_PX`` are removed and the adjustment repeated). The re-adjusted model
        is kept when its mean reprojection error stays within 2x of the original.
        """
        f_sfm = _focal(rec)
        f0 = self.focal_prior
        if self._focal_departure(rec) <= np.log(1.0 + self.refix_focal_departure):
            return rec
        err0 = rec.compute_mean_reprojection_error()
        new = pycolmap.Reconstruction(rec)
        for c in new.cameras.values():
            params = np.array(c.params, dtype=np.float64)
            for k in c.focal_length_idxs():
                params[k] = f0
            c.params = params
        opts = pycolmap.BundleAdjustmentOptions()
        opts.refine_focal_length = False
        opts.refine_principal_point = False
        opts.refine_extra_params = True
        opts.ceres.solver_options.max_num_iterations = REFIX_BA_ITERATIONS
        opts.print_summary = False
        if self.deterministic:
            opts.ceres.solver_options.num_threads = 1
        try:
            for _ in range(2):
                config = pycolmap.BundleAdjustmentConfig()
                for image_id in new.reg_image_ids():
                    config.add_image(image_id)
                # fixed gauge: without it the normal equations are singular and Ceres logs
                # a failed Cholesky factorisation at every rejected step
                config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
                pycolmap.create_default_bundle_adjuster(opts, config, new).solve()
                new.update_point_3d_errors()
                bad = [k for k, p in new.points3D.items() if not np.isfinite(p.error) or p.error > REFIX_MAX_ERROR_PX]
                for k in bad:
                    new.delete_point3D(k)
        except Exception as e:  # keep the mapped model rather than fail the window
            logger.warning("colmap frontend: re-adjusting with the focal fixed at %.1f px failed (%s); keeping "
                           "the SfM focal %.1f px", f0, e, f_sfm)
            return rec
        err1 = new.compute_mean_reprojection_error()
        if new.num_points3D() < self.min_points3D or not np.isfinite(err1) or err1 > 2.0 * max(err0, 0.25):
            logger.warning("colmap frontend: SfM focal %.1f px departs from the self-calibrated %.1f px, and the "
                           "model re-adjusted at %.1f px does not fit (%.2f px vs %.2f px, %d points); keeping it",
                           f_sfm, f0, f0, err1, err0, new.num_points3D())
            return rec
        logger.warning("colmap frontend: SfM focal %.1f px departed from the self-calibrated %.1f px (low parallax); "
                       "re-adjusted with the focal fixed: reprojection %.2f -> %.2f px, %d -> %d points",
                       f_sfm, f0, err0, err1, rec.num_points3D(), new.num_points3D())
        return new

    # ------------------------------------------------------------------
    def _map(self, pycolmap, db_path: Path, image_dir: Path, out_dir: Path, S: int,
             relaxed: bool, fix_focal: bool):
        """One incremental-mapping run; the best model with 3D points, or None."""
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = self._threads
        opts.min_model_size = min(3, S)
        opts.multiple_models = True
        opts.extract_colors = False
        opts.random_seed = 0
        opts.mapper.random_seed = 0
        opts.triangulation.random_seed = 0
        if relaxed:
            # Short windows of small-baseline video: accept weaker initial pairs than the
            # defaults (100 inliers, 16 deg), which are tuned for photo collections.
            opts.mapper.init_min_num_inliers = 50
            opts.mapper.init_min_tri_angle = 4.0
        if fix_focal:
            # Low parallax: SfM cannot separate focal length from depth and may drift.
            opts.ba_refine_focal_length = False
            opts.mapper.abs_pose_refine_focal_length = False
        out_dir.mkdir(exist_ok=True)
        recs = pycolmap.incremental_mapping(db_path, image_dir, out_dir, options=opts)
        recs = [r for r in recs.values() if r.num_points3D() >= self.min_points3D and r.num_reg_images() >= 2]
        return max(recs, key=self._rank) if recs else None

    # ------------------------------------------------------------------
    def _set_focal_prior(self, pycolmap, db_path: Path, W: int, H: int) -> bool:
        """Replace COLMAP's 1.2 * max(W, H) focal guess by a self-calibrated one when the
        window is rotation-dominated (hand-held video often is): there the focal length
        is nearly unobservable for incremental SfM, which then drifts to nonsense, but the
        pairwise homographies H ~ K R K^-1 determine it (see :func:`focal_from_homographies`)."""
        db = pycolmap.Database.open(str(db_path))
        try:
            _, geoms = db.read_two_view_geometries()
            hs = [np.asarray(g.H) for g in geoms
                  if len(g.inlier_matches) >= 50 and int(g.config) in (_PANORAMIC, _PLANAR_OR_PANORAMIC)]
            f = focal_from_homographies(hs, W, H)
            # one camera per sequence: the median over the windows so far is steadier than one
            # window's estimate (docs/experiments.md), and it stands in for windows
            # without rotation-dominated pairs
            ticket = self._local.ticket  # set by _infer_ticket, the only caller's caller
            self._board.publish(ticket, (W, H), f)
            focals = self._board.sequence(ticket, (W, H))
            if not focals:
                logger.debug("colmap frontend: %d rotation-like pairs, keeping the default focal prior", len(hs))
                return False
            f_own, f = f, float(np.median(focals))
            n = len(focals)
            if f_own is None:
                how = f"from {n} earlier window(s) ({len(hs)} rotation-like pairs here)"
            else:
                how = f"from {len(hs)} rotation-dominated pairs"
                if n > 1:
                    how += f" ({f_own:.1f} px); median of {n} windows"
            for cam in db.read_all_cameras():
                params = np.array(cam.params, dtype=np.float64)
                for k in cam.focal_length_idxs():
                    params[k] = f
                cam.params = params
                cam.has_prior_focal_length = True
                db.update_camera(cam)
            logger.info("colmap frontend: focal prior %.1f px %s", f, how)
            self.focal_prior = f
            return True
        finally:
            db.close()

    # ------------------------------------------------------------------
    def _to_prior(self, rec, frames: list[Frame], images: np.ndarray, local_names: list[str]) -> WindowPrior:
        S, H, W = images.shape[:3]
        by_name = {img.name: img for img in rec.images.values() if img.has_pose}
        keep = [i for i, n in enumerate(local_names) if n in by_name]
        dropped = [frames[i].name for i in range(S) if i not in keep]
        if len(keep) < 2:
            raise FrontendError(
                f"colmap frontend: only {len(keep)} of {S} frames registered in the window "
                f"{frames[0].name}..{frames[-1].name}; need at least 2 (too little texture or parallax)")
        if dropped:
            logger.warning("colmap frontend: %d of %d frames not registered, dropped from the window: %s",
                           len(dropped), S, ", ".join(dropped))
        if keep[0] != 0:
            logger.warning("colmap frontend: the window's first frame %s is unregistered; the prior is "
                           "anchored at %s", frames[0].name, frames[keep[0]].name)

        n = len(keep)
        T = np.zeros((n, 4, 4))
        Ks = np.zeros((n, 3, 3))
        depth = np.full((n, H, W), np.inf, np.float32)
        conf = np.zeros((n, H, W), np.float32)
        r = self.splat // 2
        offsets = np.arange(-r, r + 1)
        dy, dx = np.meshgrid(offsets, offsets, indexing="ij")
        dy, dx = dy.ravel(), dx.ravel()
        cam_params = {}
        for j, i in enumerate(keep):
            img = by_name[local_names[i]]
            pose = img.cam_from_world()
            T[j, :3, :4] = pose.matrix()
            T[j, 3, 3] = 1.0
            cam = rec.cameras[img.camera_id]
            if cam.width != W or cam.height != H:
                raise FrontendError(f"colmap frontend: camera is {cam.width}x{cam.height}, images {W}x{H}")
            ocv = Camera.from_colmap(cam.model.name, W, H, list(cam.params))
            cam_params[img.camera_id] = (cam.model.name, list(cam.params))
            Ks[j] = ocv.K()
            # Observations with a 3D point: keypoint (COLMAP pixel convention) and z-depth.
            xy, z, c = [], [], []
            R, t = T[j, :3, :3], T[j, :3, 3]
            for p2d in img.points2D:
                if not p2d.has_point3D():
                    continue
                p3d = rec.points3D[p2d.point3D_id]
                zc = float(R[2] @ p3d.xyz + t[2])
                if zc <= 0:
                    continue
                xy.append(p2d.xy)
                z.append(zc)
                err = p3d.error if p3d.has_error() else 1.0
                c.append(np.sqrt(p3d.track.length()) / (1.0 + max(err, 0.0)))
            if not xy:
                continue
            xy = np.asarray(xy) - 0.5  # COLMAP -> OpenCV pixel centres
            z, c = np.asarray(z, np.float32), np.asarray(c, np.float32)
            px = np.round(xy[:, 0]).astype(int)[:, None] + dx[None]
            py = np.round(xy[:, 1]).astype(int)[:, None] + dy[None]
            zz = np.broadcast_to(z[:, None], px.shape).ravel()
            cc = np.broadcast_to(c[:, None], px.shape).ravel()
            px, py = px.ravel(), py.ravel()
            ok = (px >= 0) & (px < W) & (py >= 0) & (py < H)
            px, py, zz, cc = px[ok], py[ok], zz[ok], cc[ok]
            # Nearest depth wins where splats overlap (occlusion boundaries).
            np.minimum.at(depth[j], (py, px), zz)
            win = zz == depth[j, py, px]
            conf[j, py[win], px[win]] = cc[win]
        valid = np.isfinite(depth)
        depth = np.where(valid, depth, 0.0).astype(np.float32)
        if not valid.any():
            raise FrontendError("colmap frontend: the reconstruction has no triangulated points")
        # Normalise the arbitrary SfM unit: median sparse depth 1.
        unit = float(np.median(depth[valid]))
        T[:, :3, 3] /= unit
        depth /= unit
        conf = np.where(valid, conf, 1e-6)
        for cid, (model, params) in cam_params.items():
            logger.info("colmap frontend: %d/%d frames registered, %d points, camera %s %s",
                        n, S, rec.num_points3D(), model, np.round(params, 4).tolist())
        kept_frames = [frames[i] for i in keep]
        prior = build_prior(kept_frames, np.asarray(images)[keep], T, Ks, depth, conf, valid, source=self.name)
        return prior


def frame_depths(rec) -> dict[int, float]:
    """Median camera z-depth of the 3D points each registered image observes (image id -> depth)."""
    out = {}
    for image_id in rec.reg_image_ids():
        img = rec.images[image_id]
        row_z = img.cam_from_world().matrix()[2]  # z_cam = row_z . (x, y, z, 1)
        xyz = [rec.points3D[p.point3D_id].xyz for p in img.points2D if p.has_point3D()]
        if xyz:
            out[image_id] = float(np.median(np.asarray(xyz) @ row_z[:3] + row_z[3]))
    return out


def drop_depth_outliers(rec, max_ratio: float) -> list[str]:
    """Deregister images whose points sit at a depth ``max_ratio`` x off the window's median.

    SfM can register frames "inside" the scene, whose points lie far nearer than the other
    frames see them and whose poses are centimetres off (docs/experiments.md); as keyframes they
    carry floaters into the submap and the alignment. Dropped here,
    they become non-keyframes and are tracked against the submap instead (so a real close-up
    dropped by mistake still gets a pose). Returns the names.
    """
    depths = frame_depths(rec)
    if len(depths) < 3:
        return []
    ref = float(np.median(list(depths.values())))
    if not ref > 0:
        return []
    bad = [i for i, d in depths.items() if not d > 0 or abs(np.log(d / ref)) > np.log(max_ratio)]
    if len(depths) - len(bad) < 2:
        return []
    names = [rec.images[i].name for i in bad]
    for i in bad:
        rec.deregister_frame(rec.images[i].frame_id)
    return names


def _rank(rec) -> tuple[int, int]:
    return (rec.num_reg_images(), rec.num_points3D())


def _focal(rec) -> float:
    cam = next(iter(rec.cameras.values()))
    return float(np.mean([cam.params[k] for k in cam.focal_length_idxs()]))


# pycolmap TwoViewGeometry.config values of pairs explained by a homography.
_PANORAMIC = 5
_PLANAR_OR_PANORAMIC = 6


def focal_from_homographies(homographies: list[np.ndarray], width: int, height: int,
                            min_pairs: int = 3, max_residual: float = 0.05,
                            min_rotation_deg: float = 2.0) -> Optional[float]:
    """Focal length (px) of a rotating camera from inter-image homographies.

    For a camera rotating about its centre, H = K R K^-1 (COLMAP pixel convention here;
    principal point assumed at the image centre, square pixels), so for the right f the
    matrix M = K^-1 H K, scaled to unit determinant, is a rotation. Per pair f minimises
    ||M M^T - I||; pairs whose best residual exceeds ``max_residual`` (not a rotation:
    translation with a planar scene) or whose rotation is below ``min_rotation_deg``
    (f unobservable) are ignored. Returns the median over the remaining pairs, or None
    when fewer than ``min_pairs`` remain.
    """
    C = np.array([[1.0, 0.0, width / 2.0], [0.0, 1.0, height / 2.0], [0.0, 0.0, 1.0]])
    C_inv = np.linalg.inv(C)
    size = max(width, height)

    def normalized(f: float, Hc: np.ndarray) -> np.ndarray:
        K = np.diag([f, f, 1.0])
        M = np.diag([1.0 / f, 1.0 / f, 1.0]) @ Hc @ K
        det = np.linalg.det(M)
        return M / np.cbrt(det) if det > 0 else M * np.inf

    focals = []
    for Hm in homographies:
        Hc = C_inv @ np.asarray(Hm, dtype=np.float64) @ C
        if not np.all(np.isfinite(Hc)) or np.linalg.det(Hc) <= 0:
            continue
        def residual(log_f: float) -> float:
            M = normalized(float(np.exp(log_f)), Hc)
            return float(np.linalg.norm(M @ M.T - np.eye(3)))

        res = minimize_scalar(residual, bounds=(np.log(0.2 * size), np.log(5.0 * size)), method="bounded")
        f = float(np.exp(res.x))
        if not np.isfinite(res.fun) or res.fun > max_residual:
            continue
        M = normalized(f, Hc)
        angle = np.degrees(np.arccos(np.clip((np.trace(M) - 1.0) / 2.0, -1.0, 1.0)))
        if angle < min_rotation_deg:
            continue
        focals.append(f)
    if len(focals) < min_pairs:
        return None
    return float(np.median(focals))
