"""Calibration accuracy: projection error (px), ray error (deg), focal error.

As defined in the paper (Calibration validation), at the reference resolution on
a 41 x 31 grid of uniformly spaced sample points spanning the image (pixel
centres from (0, 0) to (W-1, H-1), OpenCV convention):

* projection error: the reference camera's ray through each grid pixel is
  projected through the estimated model; the error is the pixel displacement
  ``|pi_est(ray_ref(p)) - p|``;
* ray error: the angle between the rays the two models back-project through the
  same pixel, ``angle(ray_ref(p), ray_est(p))``;
* relative focal error: ``(|fx_e - fx_r| / fx_r + |fy_e - fy_r| / fy_r) / 2``.

Grid points whose reference ray lies outside the estimated model's monotonic
field of view (``r^2 >= Camera.max_radius2()``), or that either model cannot
back-project (outside its monotonic range), are *failures*: excluded from the
means and reported in ``num_failed``. The estimate is rescaled to the reference
size first when the sizes differ.

``read_calibration_json`` reads ``{"model", "width", "height", "params",
"convention"}`` files ("opencv": top-left pixel centre at (0, 0); "colmap": at
(0.5, 0.5)), also nested under ``"exported"`` as in ``OUT/calibration.json``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Camera, distort_normalized, undistort_pixels_np
from ..errors import EvaluationError

logger = logging.getLogger(__name__)

GRID = (41, 31)

# Index of (cx, cy) in each COLMAP model's parameter list.
_PP_INDEX = {"SIMPLE_PINHOLE": (1, 2), "PINHOLE": (2, 3), "SIMPLE_RADIAL": (1, 2), "RADIAL": (1, 2),
             "OPENCV": (2, 3), "FULL_OPENCV": (2, 3)}
_NUM_PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8,
               "FULL_OPENCV": 12}


@dataclass
class CalibrationErrors:
    proj_err_px: float  # mean over valid grid points
    ray_err_deg: float  # mean over valid grid points
    focal_rel_err: float
    proj_err_max_px: float
    ray_err_max_deg: float
    proj_err_rms_px: float
    num_points: int  # grid points evaluated (41 * 31)
    num_failed_proj: int  # outside the estimate's monotonic FoV
    num_failed_ray: int  # not back-projectable by one of the models
    reference: Camera
    estimate: Camera  # at the reference size

    @property
    def num_failed(self) -> int:
        return max(self.num_failed_proj, self.num_failed_ray)

    def to_dict(self) -> dict:
        return {"calib_proj_err_px": self.proj_err_px, "calib_ray_err_deg": self.ray_err_deg,
                "calib_focal_rel_err": self.focal_rel_err, "calib_proj_err_max_px": self.proj_err_max_px,
                "calib_ray_err_max_deg": self.ray_err_max_deg, "calib_proj_err_rms_px": self.proj_err_rms_px,
                "calib_grid_points": self.num_points, "calib_failed_proj": self.num_failed_proj,
                "calib_failed_ray": self.num_failed_ray,
                "calib_reference": self.reference.to_dict(), "calib_estimate": self.estimate.to_dict()}


def grid_pixels(width: int, height: int, grid: tuple[int, int] = GRID) -> np.ndarray:
    """[gx * gy, 2] uniformly spaced pixel positions spanning the image (OpenCV convention)."""
    xs = np.linspace(0.0, width - 1.0, grid[0])
    ys = np.linspace(0.0, height - 1.0, grid[1])
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def backproject(camera: Camera, pixels: np.ndarray, tol: float = 1e-10,
                max_iterations: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised coordinates [N, 2] of pixels [N, 2] and a mask [N] of
    pixels the model maps back inside its monotonic field of view (Newton
    converged to ``tol`` and r^2 < max_radius2)."""
    return undistort_pixels_np(camera, pixels, tol, max_iterations)


def project_normalized(camera: Camera, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [N, 2] of normalised undistorted points [N, 2] and the mask of those
    inside the model's monotonic field of view."""
    u, v = xy[:, 0], xy[:, 1]
    ud, vd = distort_normalized(u, v, camera.k1, camera.k2, camera.k3, camera.p1, camera.p2)
    px = np.stack([camera.fx * ud + camera.cx, camera.fy * vd + camera.cy], axis=1)
    return px, (u * u + v * v < camera.max_radius2())


def _rays(xy: np.ndarray) -> np.ndarray:
    d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def rescale_to(camera: Camera, width: int, height: int) -> Camera:
    """The camera at another image size (pixel-area convention, see Camera.scaled)."""
    if (camera.width, camera.height) == (width, height):
        return camera
    if abs(camera.width / camera.height - width / height) > 0.01 * width / height:
        logger.warning("estimated calibration is %dx%d but the reference is %dx%d (different aspect); "
                       "rescaling each axis separately", camera.width, camera.height, width, height)
    return camera.scaled(width, height)


def calibration_errors(reference: Camera, estimate: Camera, grid: tuple[int, int] = GRID) -> CalibrationErrors:
    """Projection / ray / focal errors of ``estimate`` against ``reference`` (see module doc)."""
    est = rescale_to(estimate, reference.width, reference.height)
    px = grid_pixels(reference.width, reference.height, grid)
    xy_ref, ok_ref = backproject(reference, px)
    # Projection error: reference rays through the estimated model.
    proj, ok_est_fov = project_normalized(est, xy_ref)
    ok_p = ok_ref & ok_est_fov
    e_proj = np.linalg.norm(proj - px, axis=1)
    # Ray error: both models' rays through the same pixel.
    xy_est, ok_est = backproject(est, px)
    ok_r = ok_ref & ok_est
    ra, rb = _rays(xy_ref), _rays(xy_est)
    # atan2 of |a x b| and a.b: accurate for tiny angles (arccos is not).
    e_ray = np.degrees(np.arctan2(np.linalg.norm(np.cross(ra, rb), axis=1), np.sum(ra * rb, axis=1)))
    n = len(px)
    if not ok_p.any() or not ok_r.any():
        raise EvaluationError("no grid point lies inside both models' fields of view; the estimated "
                              "calibration is unusable")
    if (~ok_p).any() or (~ok_r).any():
        logger.warning("calibration error: %d / %d grid points outside the estimated model's monotonic "
                       "field of view (projection), %d not back-projectable (ray); excluded",
                       int((~ok_p).sum()), n, int((~ok_r).sum()))
    f_rel = 0.5 * (abs(est.fx - reference.fx) / reference.fx + abs(est.fy - reference.fy) / reference.fy)
    return CalibrationErrors(
        proj_err_px=float(e_proj[ok_p].mean()), ray_err_deg=float(e_ray[ok_r].mean()),
        focal_rel_err=float(f_rel), proj_err_max_px=float(e_proj[ok_p].max()),
        ray_err_max_deg=float(e_ray[ok_r].max()), proj_err_rms_px=float(np.sqrt(np.mean(e_proj[ok_p] ** 2))),
        num_points=int(n), num_failed_proj=int((~ok_p).sum()), num_failed_ray=int((~ok_r).sum()),
        reference=reference, estimate=est)


# ---------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------
def camera_from_calibration_dict(d: dict, source: str = "calibration") -> Camera:
    """A :class:`Camera` from ``{"model", "width", "height", "params", "convention"}``."""
    if "exported" in d and isinstance(d["exported"], dict):
        d = d["exported"]
    missing = [k for k in ("model", "width", "height", "params", "convention") if k not in d]
    if missing:
        raise EvaluationError(f"{source}: missing key(s) {', '.join(missing)}; expected "
                              '{"model", "width", "height", "params", "convention": "opencv"|"colmap"}')
    model = str(d["model"]).upper()
    if model not in _PP_INDEX:
        raise EvaluationError(f"{source}: unsupported camera model {d['model']!r}; use one of "
                              f"{', '.join(_PP_INDEX)}")
    params = [float(p) for p in d["params"]]
    if len(params) != _NUM_PARAMS[model]:
        raise EvaluationError(f"{source}: model {model} takes {_NUM_PARAMS[model]} parameters, "
                              f"got {len(params)}")
    conv = str(d["convention"]).lower()
    if conv not in ("opencv", "colmap"):
        raise EvaluationError(f"{source}: convention must be 'opencv' or 'colmap', got {d['convention']!r}")
    if conv == "opencv":  # to COLMAP's pixel convention, which from_colmap expects
        ix, iy = _PP_INDEX[model]
        params[ix] += 0.5
        params[iy] += 0.5
    try:
        return Camera.from_colmap(model, int(d["width"]), int(d["height"]), params)
    except ValueError as e:
        raise EvaluationError(f"{source}: {e}") from e


def read_calibration_json(path) -> Camera:
    """Read a CALIB.json (see module doc). Raises :class:`EvaluationError`."""
    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"calibration file {path} does not exist")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise EvaluationError(f"calibration file {path} is not valid JSON: {e}") from e
    if not isinstance(d, dict):
        raise EvaluationError(f"calibration file {path} must hold a JSON object")
    return camera_from_calibration_dict(d, str(path))


def read_estimated_camera(out_dir) -> tuple[Camera, str]:
    """The estimated camera of a run folder: the first camera of ``OUT/sparse/0``
    (pycolmap), else ``OUT/calibration.json``. Returns ``(camera, where)``."""
    out_dir = Path(out_dir)
    sparse = out_dir / "sparse" / "0"
    if (sparse / "cameras.bin").is_file() or (sparse / "cameras.txt").is_file():
        try:
            import pycolmap

            rec = pycolmap.Reconstruction(str(sparse))
            if len(rec.cameras):
                cid = min(rec.cameras.keys())
                cam = rec.cameras[cid]
                model = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
                return Camera.from_colmap(model, int(cam.width), int(cam.height), list(cam.params)), str(sparse)
        except (ImportError, ValueError, RuntimeError) as e:
            logger.warning("cannot read the camera of %s (%s); trying calibration.json", sparse, e)
    calib = out_dir / "calibration.json"
    if calib.is_file():
        return read_calibration_json(calib), str(calib)
    raise EvaluationError(f"no estimated calibration in {out_dir}: expected sparse/0/cameras.bin or "
                          "calibration.json")
