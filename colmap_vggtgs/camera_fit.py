"""One camera for the sequence: pick the consensus of the submaps, refit to a COLMAP model.

Each submap refines its own copy of the shared calibration. The exported model
has one camera, so :func:`consensus_camera` picks the submap camera that agrees
best with all others (the medoid under the median symmetric projection difference on a
41x31 grid, robust to a minority of badly observed windows), and :func:`refit_camera` refits
it with a parameter held at zero (k3 for COLMAP's OPENCV model) by least squares
on the projections of rays across the whole image, so the exported camera maps
rays to the same pixels as the refined one.
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
from scipy.optimize import least_squares

from .camera import CALIB_NAMES, Camera

log = logging.getLogger(__name__)


def _grid_rays(camera: Camera, nx: int = 41, ny: int = 31) -> np.ndarray:
    """Normalised undistorted coordinates [M, 2] of a grid of pixels of ``camera``."""
    xs = np.linspace(0, camera.width - 1, nx)
    ys = np.linspace(0, camera.height - 1, ny)
    px = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    return camera.unproject(px), px


def projection_difference(a: Camera, b: Camera, grid=None) -> float:
    """Mean pixel distance between projecting a's grid rays through a and through b (same size);
    ``grid``: a's ``_grid_rays`` when already computed."""
    xy, px = _grid_rays(a) if grid is None else grid
    pts = np.concatenate([xy, np.ones_like(xy[:, :1])], 1)
    uv, valid = b.project(pts)
    if not valid.any():
        return float("inf")
    return float(np.linalg.norm(uv[valid] - px[valid], axis=1).mean())


def consensus_camera(cameras: Sequence[Camera]) -> Camera:
    """The medoid of the submap cameras (all at the same size).

    The distance between two cameras is the symmetric projection difference (a's grid rays
    through b plus b's through a: one direction alone lets a narrow-field camera look close to
    every other, as its rays all lie near the axis), and each camera's cost is the median of
    its distances to the others, so that a minority of badly observed windows cannot pick it.
    """
    if len(cameras) == 1:
        return cameras[0]
    n = len(cameras)
    grids = [_grid_rays(c) for c in cameras]  # the unprojection (iterative) once per camera
    d = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i != j:
                d[i, j] = projection_difference(cameras[i], cameras[j], grids[i])
    sym = d + d.T
    cost = np.array([np.median(np.delete(sym[i], i)) for i in range(n)])
    best = int(np.argmin(cost))
    log.info("shared camera: submap %d's calibration agrees best with the others (median symmetric "
             "difference %.2f px)", best, cost[best])
    return cameras[best]


def refit_camera(camera: Camera, hold_zero: Sequence[str] = ("k3",)) -> tuple[Camera, float]:
    """Refit ``camera`` with the named parameters fixed at 0. Returns (camera, rms px)."""
    hold = [n for n in hold_zero if abs(getattr(camera, n)) > 0]
    if not hold:
        return camera, 0.0
    xy, px = _grid_rays(camera, 61, 46)
    r2_max = camera.max_radius2()
    keep = (xy ** 2).sum(1) < r2_max
    xy, px = xy[keep], px[keep]
    free = [n for n in CALIB_NAMES if n not in hold_zero]
    x0 = np.array([getattr(camera, n) for n in free])
    scale = np.array([camera.fx if n in ("fx", "fy", "cx", "cy") else 1.0 for n in free])

    def residual(x):
        vals = dict(zip(free, x * scale))
        vals.update({n: 0.0 for n in hold_zero})
        fx, fy, cx, cy = vals["fx"], vals["fy"], vals["cx"], vals["cy"]
        u, v = xy[:, 0], xy[:, 1]
        r2 = u * u + v * v
        d = 1 + r2 * (vals["k1"] + r2 * (vals["k2"] + r2 * vals["k3"]))
        ud = d * u + 2 * vals["p1"] * u * v + vals["p2"] * (r2 + 2 * u * u)
        vd = d * v + vals["p1"] * (r2 + 2 * v * v) + 2 * vals["p2"] * u * v
        return np.concatenate([fx * ud + cx - px[:, 0], fy * vd + cy - px[:, 1]])

    sol = least_squares(residual, x0 / scale, method="lm")
    vals = dict(zip(free, sol.x * scale))
    vals.update({n: 0.0 for n in hold_zero})
    out = Camera(camera.width, camera.height, *[float(vals[n]) for n in CALIB_NAMES])
    rms = float(np.sqrt(np.mean(sol.fun ** 2)))
    log.info("refit the shared camera with %s = 0: rms %.3f px over the image", ", ".join(hold), rms)
    return out, rms
