"""The final adjustment of a sparse model: poses, points and one shared camera together.

The camera is refined in COLMAP's RADIAL model (one focal length, principal point, k1, k2):

* one focal length: sensors have square pixels, and a free aspect ratio trades against the
  poses in a bundle adjustment of a few views (see docs/experiments.md, photo sets);
* no tangential terms: p1, p2 are nearly a principal-point shift and make it unidentifiable;
* the principal point is estimated where the geometry supports it. A free-point adjustment
  gives its estimate and covariance; a Gaussian prior at the image centre (standard deviation
  ``principal_point_prior`` of the longer side, the spread of real lenses) is combined with it
  (``(S^-1 + P^-1)^-1 (S^-1 pp + P^-1 c)``), so a well-observed point keeps its estimate and a
  poorly observed one (a narrow field of view, one viewing direction) stays near the centre. An
  estimate more than three prior sigmas off the centre is taken for a degeneracy (the
  covariance of a free adjustment is optimistic) and the centre is kept. The point is then held
  there while everything else is adjusted again.

The written camera is COLMAP ``OPENCV`` with fx = fy and p1 = p2 = 0 (:func:`opencv_camera`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Literal, Optional

import numpy as np

from ..camera import Camera

log = logging.getLogger(__name__)

PrincipalPointMode = Literal["auto", "on", "off"]
IMPLAUSIBLE_SIGMAS = 3.0  # a principal point this many prior sigmas off the centre is not believed


@dataclass
class AdjustSettings:
    """How the final adjustment treats the camera and the tracks."""

    principal_point: PrincipalPointMode = "auto"  # auto: estimate with a prior at the centre; on: free; off: centre
    principal_point_prior: float = 0.02  # prior standard deviation of the principal point (fraction of the longer side)
    rounds: int = 2  # re-triangulate, filter and adjust this many times after the calibration
    filter_max_reprojection_error: float = 4.0  # drop observations beyond this after each adjustment (px)
    filter_min_tri_angle: float = 1.5  # ... and points seen under a smaller triangulation angle (deg)
    max_iterations: int = 100  # Ceres iterations per adjustment
    loss_scale: float = 1.0  # soft-L1 robust loss scale (px): matches a few px off weigh less than under squares
    threads: int = 0  # Ceres threads (0: every core)

    @classmethod
    def from_settings(cls, settings, **kw) -> "AdjustSettings":
        """The fields of ``settings`` (e.g. a :class:`~colmap_vggtgs.config.SfMSettings`) that
        name one of these, with ``kw`` on top."""
        names = {f for f in cls.__dataclass_fields__}
        return cls(**{**{k: getattr(settings, k) for k in names if hasattr(settings, k)}, **kw})

    def validate(self) -> None:
        from ..errors import ConfigError

        if self.principal_point not in ("auto", "on", "off"):
            raise ConfigError(f"principal_point must be auto, on or off, got {self.principal_point!r}")
        if not (self.principal_point_prior > 0 and np.isfinite(self.principal_point_prior)):
            raise ConfigError("principal_point_prior must be a finite number > 0")
        if self.rounds < 0 or self.max_iterations < 1:
            raise ConfigError("rounds must be >= 0 and max_iterations >= 1")
        if not (self.loss_scale > 0 and np.isfinite(self.loss_scale)):
            raise ConfigError("loss_scale must be a finite number > 0")


@dataclass
class AdjustReport:
    """What :func:`adjust_model` did."""

    camera_before: list[float]  # COLMAP params before (its model)
    camera_after: list[float]  # RADIAL params after
    principal_point_free: Optional[list[float]] = None  # the free-point estimate (COLMAP pixels)
    principal_point_std: Optional[list[float]] = None  # its standard deviations (px)
    principal_point: Optional[list[float]] = None  # the value kept (COLMAP pixels)
    reprojection_error_before: float = 0.0
    reprojection_error_after: float = 0.0
    points_before: int = 0
    points_after: int = 0
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def to_radial(rec) -> None:
    """Turn the reconstruction's cameras into RADIAL (f, cx, cy, k1, k2), keeping what the
    current model knows (a SIMPLE_RADIAL's k, an OPENCV's mean focal and k1, k2)."""
    import pycolmap

    for cid, cam in list(rec.cameras.items()):
        name = cam.model.name
        if name == "RADIAL":
            continue
        p = list(cam.params)
        if name in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL"):
            f, cx, cy = p[:3]
            k1 = p[3] if name == "SIMPLE_RADIAL" else 0.0
            params = [f, cx, cy, k1, 0.0]
        elif name in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
            fx, fy, cx, cy = p[:4]
            k1, k2 = (p[4], p[5]) if len(p) > 4 else (0.0, 0.0)
            params = [0.5 * (fx + fy), cx, cy, k1, k2]
        else:
            raise ValueError(f"cannot convert camera model {name} to RADIAL")
        rec.cameras[cid] = pycolmap.Camera(model="RADIAL", width=cam.width, height=cam.height, params=params,
                                           camera_id=cid)


def opencv_camera(rec) -> Camera:
    """The reconstruction's (first) camera as our OPENCV-convention :class:`Camera`."""
    cam = next(iter(rec.cameras.values()))
    return Camera.from_colmap(cam.model.name, int(cam.width), int(cam.height), list(cam.params))


def _ba_options(settings: AdjustSettings, *, principal_point: bool, threads: int):
    import pycolmap

    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = True
    ba.refine_extra_params = True
    ba.refine_principal_point = bool(principal_point)
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
    ba.ceres.loss_function_scale = float(settings.loss_scale)
    ba.ceres.solver_options.max_num_iterations = int(settings.max_iterations)
    ba.ceres.solver_options.num_threads = int(threads)
    return ba


def _config(rec):
    import pycolmap

    cfg = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        cfg.add_image(image_id)
    # a fixed gauge: the covariance of a free-gauge problem is rank-deficient
    cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    return cfg


def _observation_sigma(rec) -> float:
    """Per-coordinate standard deviation of the reprojection residuals (px)."""
    err = np.array([p.error for p in rec.points3D.values() if p.has_error()])
    if not len(err):
        return 1.0
    return float(np.sqrt(np.mean(err ** 2) / 2.0))


def estimate_principal_point(rec, settings: AdjustSettings, threads: int) -> tuple[np.ndarray, np.ndarray]:
    """Adjust with the principal point free; return its estimate [2] (COLMAP pixels) and its
    covariance [2, 2] (px^2, scaled by the observed residual spread). The reconstruction keeps
    the free adjustment."""
    import pycolmap

    cam_id = next(iter(rec.cameras))
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(
        _ba_options(settings, principal_point=True, threads=threads), _config(rec), rec)
    adjuster.solve()
    options = pycolmap.BACovarianceOptions()
    options.params = pycolmap.BACovarianceOptionsParams.ALL
    cov = pycolmap.estimate_ba_covariance(options, rec, adjuster)
    pp = np.array(rec.cameras[cam_id].params[1:3], dtype=np.float64)
    if cov is None:
        return pp, np.full((2, 2), np.inf)
    full = cov.get_other_params_cov(rec.cameras[cam_id].params)
    if full is None or full.shape[0] < 3:
        return pp, np.full((2, 2), np.inf)
    sigma2 = _observation_sigma(rec) ** 2
    return pp, np.asarray(full[1:3, 1:3], dtype=np.float64) * sigma2


def combine_with_prior(pp: np.ndarray, cov: np.ndarray, centre: np.ndarray, prior_std: float) -> np.ndarray:
    """The posterior mean of the principal point under a Gaussian prior at ``centre``."""
    if not np.all(np.isfinite(cov)):
        return np.asarray(centre, np.float64)
    P_inv = np.eye(2) / prior_std ** 2
    try:
        S_inv = np.linalg.inv(cov + 1e-12 * np.eye(2))
    except np.linalg.LinAlgError:
        return np.asarray(centre, np.float64)
    return np.linalg.solve(S_inv + P_inv, S_inv @ pp + P_inv @ np.asarray(centre, np.float64))


def adjust_model(rec, settings: AdjustSettings, retriangulate=None, principal_point: bool = True):
    """Adjust ``rec``: camera (RADIAL; principal point as ``settings.principal_point``),
    every registered pose and point, with COLMAP's filtering between rounds.

    ``retriangulate``: ``callable(rec) -> rec`` that completes and merges tracks with the current
    poses (e.g. :func:`pycolmap.triangulate_points` on the run's database), or None.
    """
    import pycolmap

    from .workspace import cpu_threads

    settings.validate()
    threads = settings.threads or cpu_threads()
    cam_id = next(iter(rec.cameras))
    cam0 = rec.cameras[cam_id]
    report = AdjustReport(camera_before=[float(v) for v in cam0.params],
                          camera_after=[], reprojection_error_before=float(rec.compute_mean_reprojection_error()),
                          points_before=int(rec.num_points3D()))
    to_radial(rec)
    W, H = int(cam0.width), int(cam0.height)
    centre = np.array([W / 2.0, H / 2.0])  # COLMAP pixels: the image centre
    # first the camera's focal and distortion with the point where it was (the mapper's)
    pycolmap.bundle_adjustment(rec, _ba_options(settings, principal_point=False, threads=threads))
    _filter(rec, settings)
    if not principal_point:
        report.principal_point = [float(v) for v in rec.cameras[cam_id].params[1:3]]
    elif settings.principal_point == "off":
        params = list(rec.cameras[cam_id].params)
        params[1:3] = centre.tolist()
        rec.cameras[cam_id].params = params
        report.principal_point = centre.tolist()
    else:
        pp, cov = estimate_principal_point(rec, settings, threads)
        report.principal_point_free = pp.tolist()
        report.principal_point_std = np.sqrt(np.clip(np.diag(cov), 0, None)).tolist() \
            if np.all(np.isfinite(cov)) else None
        prior_std = settings.principal_point_prior * max(W, H)
        if settings.principal_point == "on":
            keep = pp
        else:
            keep = combine_with_prior(pp, cov, centre, prior_std)
            if np.any(np.abs(keep - centre) > IMPLAUSIBLE_SIGMAS * prior_std):
                # farther from the centre than lenses put it: a degenerate estimate (its
                # covariance is too optimistic to say so, docs/experiments.md), not a principal point
                report.notes.append(f"principal point estimate ({keep[0]:.1f}, {keep[1]:.1f}) more than "
                                    f"{IMPLAUSIBLE_SIGMAS:g} prior sigmas from the centre: held at the centre")
                keep = centre
        params = list(rec.cameras[cam_id].params)
        params[1:3] = [float(keep[0]), float(keep[1])]
        rec.cameras[cam_id].params = params
        report.principal_point = [float(keep[0]), float(keep[1])]
        log.info("principal point: free estimate (%.1f, %.1f) +- (%s) px, kept (%.1f, %.1f); centre (%.1f, %.1f)",
                 pp[0], pp[1], ", ".join(f"{s:.1f}" for s in (report.principal_point_std or [np.inf, np.inf])),
                 keep[0], keep[1], centre[0], centre[1])
    ba = _ba_options(settings, principal_point=False, threads=threads)
    pycolmap.bundle_adjustment(rec, ba)
    for _ in range(settings.rounds):
        _filter(rec, settings)
        if retriangulate is not None:
            rec = retriangulate(rec) or rec
        pycolmap.bundle_adjustment(rec, ba)
    _filter(rec, settings)
    report.camera_after = [float(v) for v in rec.cameras[cam_id].params]
    report.reprojection_error_after = float(rec.compute_mean_reprojection_error())
    report.points_after = int(rec.num_points3D())
    return rec, report


def _filter(rec, settings: AdjustSettings) -> None:
    import pycolmap

    pycolmap.ObservationManager(rec).filter_all_points3D(settings.filter_max_reprojection_error,
                                                         settings.filter_min_tri_angle)
