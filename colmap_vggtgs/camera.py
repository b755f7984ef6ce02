"""OPENCV radial-tangential camera model (k1, k2, k3, p1, p2).

Conventions (see README "Conventions"):

* Pixels follow OpenCV: the centre of the top-left pixel is (0, 0). COLMAP puts
  it at (0.5, 0.5); :meth:`Camera.to_colmap` / :meth:`Camera.from_colmap` are the
  only places that convert.
* Camera axes: x right, y down, z forward.
* The parameter vector ``theta_cal`` is ordered as in the paper:
  ``(fx, fy, cx, cy, k1, k2, k3, p1, p2)``.

For a camera-frame point ``(x, y, z)``: ``u = x/z, v = y/z, r2 = u^2 + v^2``,
``d = 1 + k1 r2 + k2 r2^2 + k3 r2^3``,
``ud = d u + 2 p1 u v + p2 (r2 + 2 u^2)``,
``vd = d v + p1 (r2 + 2 v^2) + 2 p2 u v``, pixel ``(fx ud + cx, fy vd + cy)``.

The functions below accept torch tensors (differentiable) and are used by the
renderer reference, the synthetic scenes and the evaluation alike.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

CALIB_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2")

# Largest normalised radius^2 ever considered: beyond ~80 degrees off-axis a
# perspective camera model is meaningless for the sensors we target.
MAX_RADIUS2_CAP = 32.0


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with OPENCV radial-tangential distortion.

    Intrinsics are in pixels at ``width x height`` with the OpenCV pixel
    convention (top-left pixel centre at (0, 0)).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0) or not all(math.isfinite(v) for v in self.params()):
            raise ValueError(f"camera parameters must be finite with positive focal, got {self.params()}")

    # -- parameter access -------------------------------------------------
    def params(self) -> np.ndarray:
        """[9] float64 ``(fx, fy, cx, cy, k1, k2, k3, p1, p2)``."""
        return np.array([getattr(self, n) for n in CALIB_NAMES], dtype=np.float64)

    @classmethod
    def from_params(cls, width: int, height: int, params: Sequence[float]) -> "Camera":
        p = [float(v) for v in params]
        if len(p) != 9:
            raise ValueError(f"expected 9 calibration values {CALIB_NAMES}, got {len(p)}")
        return cls(int(width), int(height), *p)

    @classmethod
    def from_K(cls, width: int, height: int, K: np.ndarray, dist: Sequence[float] = ()) -> "Camera":
        """From a 3x3 K (OpenCV convention) and optional (k1, k2, k3, p1, p2)."""
        K = np.asarray(K, dtype=np.float64)
        d = list(dist) + [0.0] * (5 - len(dist))
        return cls(int(width), int(height), K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d)

    def K(self) -> np.ndarray:
        """[3, 3] float64 intrinsic matrix (OpenCV pixel convention)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def dist(self) -> np.ndarray:
        """[5] ``(k1, k2, k3, p1, p2)`` in the paper's order."""
        return np.array([self.k1, self.k2, self.k3, self.p1, self.p2], dtype=np.float64)

    def opencv_dist(self) -> np.ndarray:
        """[5] ``(k1, k2, p1, p2, k3)``, the order cv2 functions expect."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=np.float64)

    def replace(self, **kw) -> "Camera":
        return dataclasses.replace(self, **kw)

    def pinhole(self) -> "Camera":
        """The same intrinsics without distortion."""
        return self.replace(k1=0.0, k2=0.0, k3=0.0, p1=0.0, p2=0.0)

    def scaled(self, width: int, height: int) -> "Camera":
        """Rescale to another image size (pixel-area convention: centres move by half a pixel)."""
        sx, sy = width / self.width, height / self.height
        return self.replace(
            width=int(width), height=int(height), fx=self.fx * sx, fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5,
        )

    # -- COLMAP boundary --------------------------------------------------
    def to_colmap(self, model: str = "OPENCV") -> tuple[str, list[float]]:
        """COLMAP model name and parameter list (COLMAP pixel convention, +0.5)."""
        cx, cy = self.cx + 0.5, self.cy + 0.5
        if model == "OPENCV":
            return model, [self.fx, self.fy, cx, cy, self.k1, self.k2, self.p1, self.p2]
        if model == "FULL_OPENCV":
            return model, [self.fx, self.fy, cx, cy, self.k1, self.k2, self.p1, self.p2,
                           self.k3, 0.0, 0.0, 0.0]
        if model == "PINHOLE":
            return model, [self.fx, self.fy, cx, cy]
        raise ValueError(f"unsupported COLMAP camera model {model!r} (OPENCV, FULL_OPENCV, PINHOLE)")

    @classmethod
    def from_colmap(cls, model: str, width: int, height: int, params: Sequence[float]) -> "Camera":
        """From a COLMAP camera (pixel centre at 0.5). Supports the models we read and write."""
        p = [float(v) for v in params]
        if model == "SIMPLE_PINHOLE":
            f, cx, cy = p
            return cls(width, height, f, f, cx - 0.5, cy - 0.5)
        if model == "PINHOLE":
            fx, fy, cx, cy = p
            return cls(width, height, fx, fy, cx - 0.5, cy - 0.5)
        if model == "SIMPLE_RADIAL":
            f, cx, cy, k = p
            return cls(width, height, f, f, cx - 0.5, cy - 0.5, k1=k)
        if model == "RADIAL":
            f, cx, cy, k1, k2 = p
            return cls(width, height, f, f, cx - 0.5, cy - 0.5, k1=k1, k2=k2)
        if model == "OPENCV":
            fx, fy, cx, cy, k1, k2, p1, p2 = p
            return cls(width, height, fx, fy, cx - 0.5, cy - 0.5, k1, k2, 0.0, p1, p2)
        if model == "FULL_OPENCV":
            fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 = p
            if abs(k4) + abs(k5) + abs(k6) > 0:
                raise ValueError("FULL_OPENCV with rational terms k4..k6 is not supported")
            return cls(width, height, fx, fy, cx - 0.5, cy - 0.5, k1, k2, k3, p1, p2)
        raise ValueError(f"unsupported COLMAP camera model {model!r}")

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height,
                **{n: float(getattr(self, n)) for n in CALIB_NAMES}}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(int(d["width"]), int(d["height"]), *[float(d[n]) for n in CALIB_NAMES])

    # -- convenience wrappers (numpy in, numpy out) -------------------------
    def max_radius2(self) -> float:
        return max_radius2(self.k1, self.k2, self.k3)

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project [N, 3] camera-frame points. Returns pixels [N, 2] and a validity mask [N].

        The maths of :func:`project_points` in NumPy float64 (no torch round trip: the export
        and GNA call it per keyframe on up to 300k points)."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[..., 2]
        valid = z > 1e-6
        zs = np.where(valid, z, 1.0)
        px, py, in_fov = self.project_normalized(p[..., 0] / zs, p[..., 1] / zs)
        return np.stack([px, py], axis=-1), valid & in_fov

    def project_normalized(self, u: np.ndarray, v: np.ndarray, max_radius2: Optional[float] = None
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixels (px, py) of normalised undistorted coordinates (u, v) = (x/z, y/z), and the
        mask of those inside the distortion's monotonic field of view. ``max_radius2``: this
        camera's :meth:`max_radius2`, when the caller already has it (it solves a polynomial)."""
        r2_max = self.max_radius2() if max_radius2 is None else max_radius2
        ud, vd = distort_normalized(u, v, self.k1, self.k2, self.k3, self.p1, self.p2)
        return self.fx * ud + self.cx, self.fy * vd + self.cy, u * u + v * v < r2_max

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Normalised undistorted coordinates [N, 2] (x/z, y/z) of pixels [N, 2]."""
        px = torch.as_tensor(np.asarray(pixels, dtype=np.float64))
        return unproject_pixels(px, torch.as_tensor(self.params())).numpy()

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit ray directions [N, 3] in the camera frame for pixels [N, 2]."""
        xy = self.unproject(pixels)
        d = np.concatenate([xy, np.ones_like(xy[:, :1])], axis=1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)


# ---------------------------------------------------------------------------
# Differentiable maths (torch). ``params`` is [..., 9] in CALIB_NAMES order and
# broadcasts against the point dimensions.
# ---------------------------------------------------------------------------
def _split(params: torch.Tensor):
    return [params[..., i] for i in range(9)]


def distort_normalized(u: torch.Tensor, v: torch.Tensor, k1, k2, k3, p1, p2):
    """Apply radial-tangential distortion to normalised coordinates."""
    r2 = u * u + v * v
    d = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    ud = d * u + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
    vd = d * v + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v
    return ud, vd


def distortion_jacobian(u, v, k1, k2, k3, p1, p2):
    """A = d(ud, vd)/d(u, v) as four tensors (a00, a01, a10, a11)."""
    r2 = u * u + v * v
    d = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dd_dr2 = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    a00 = d + 2 * u * u * dd_dr2 + 2 * p1 * v + 6 * p2 * u
    a01 = 2 * u * v * dd_dr2 + 2 * p1 * u + 2 * p2 * v
    a10 = 2 * u * v * dd_dr2 + 2 * p1 * u + 2 * p2 * v
    a11 = d + 2 * v * v * dd_dr2 + 6 * p1 * v + 2 * p2 * u
    return a00, a01, a10, a11


def max_radius2(k1: float, k2: float, k3: float, cap: float = MAX_RADIUS2_CAP) -> float:
    """Largest r^2 up to which the radial map r -> r d(r) is monotonic.

    d/dr [r (1 + k1 r^2 + k2 r^4 + k3 r^6)] = 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3 with
    s = r^2. Points beyond the first positive root fold back into the image, so
    the renderer culls them and the evaluation ignores them.
    """
    coeffs = [7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0]
    while coeffs and abs(coeffs[0]) < 1e-15:
        coeffs = coeffs[1:]
    best = cap
    if len(coeffs) >= 2:
        for root in np.roots(coeffs):
            if abs(root.imag) < 1e-12 and 0.0 < root.real < best:
                best = float(root.real)
    # A small safety margin: the Jacobian is near-singular right at the root.
    return best * 0.98 if best < cap else cap


def project_points(points_cam: torch.Tensor, params: torch.Tensor, r2_max: float | torch.Tensor,
                   near: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points [..., 3] to pixels [..., 2] (OpenCV convention).

    Returns ``(pixels, valid)`` where ``valid`` is False behind the camera or
    beyond the distortion model's monotonic field of view.
    """
    fx, fy, cx, cy, k1, k2, k3, p1, p2 = _split(params)
    z = points_cam[..., 2]
    valid = z > near
    zs = torch.where(valid, z, torch.ones_like(z))
    u = points_cam[..., 0] / zs
    v = points_cam[..., 1] / zs
    valid = valid & (u * u + v * v < r2_max)
    ud, vd = distort_normalized(u, v, k1, k2, k3, p1, p2)
    return torch.stack([fx * ud + cx, fy * vd + cy], dim=-1), valid


def undistort_normalized(ud: torch.Tensor, vd: torch.Tensor, k1, k2, k3, p1, p2,
                         iterations: int = 30) -> tuple[torch.Tensor, torch.Tensor]:
    """Invert the distortion by Gauss-Newton iterations (converges inside the monotonic FoV)."""
    u, v = ud.clone(), vd.clone()
    for _ in range(iterations):
        eu, ev = distort_normalized(u, v, k1, k2, k3, p1, p2)
        eu, ev = eu - ud, ev - vd
        a00, a01, a10, a11 = distortion_jacobian(u, v, k1, k2, k3, p1, p2)
        det = a00 * a11 - a01 * a10
        det = torch.where(det.abs() < 1e-12, torch.full_like(det, 1e-12), det)
        du = (a11 * eu - a01 * ev) / det
        dv = (-a10 * eu + a00 * ev) / det
        u, v = u - du, v - dv
    return u, v


def unproject_pixels(pixels: torch.Tensor, params: torch.Tensor, iterations: int = 30) -> torch.Tensor:
    """Pixels [..., 2] (OpenCV convention) to undistorted normalised coords [..., 2]."""
    fx, fy, cx, cy, k1, k2, k3, p1, p2 = _split(params)
    ud = (pixels[..., 0] - cx) / fx
    vd = (pixels[..., 1] - cy) / fy
    u, v = undistort_normalized(ud, vd, k1, k2, k3, p1, p2, iterations)
    return torch.stack([u, v], dim=-1)


def pixel_grid(width: int, height: int, stride: int = 1, device=None, dtype=torch.float64) -> torch.Tensor:
    """[H', W', 2] pixel centres (x, y) in OpenCV convention, every ``stride`` pixels."""
    ys = torch.arange(0, height, stride, device=device, dtype=dtype)
    xs = torch.arange(0, width, stride, device=device, dtype=dtype)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], dim=-1)


def backproject_depth(depth: torch.Tensor, params: torch.Tensor, stride: int = 1) -> torch.Tensor:
    """Back-project a z-depth map [H, W] to camera-frame points [H', W', 3] through the model."""
    H, W = depth.shape[-2:]
    grid = pixel_grid(W, H, stride, device=depth.device, dtype=params.dtype)
    xy = unproject_pixels(grid, params)
    z = depth[..., ::stride, ::stride].to(params.dtype)
    return torch.cat([xy * z[..., None], z[..., None]], dim=-1)


def undistort_pixels_np(camera: "Camera", pixels: np.ndarray, tol: float = 1e-10,
                        max_iterations: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised coordinates [N, 2] (float64) of pixels [N, 2], iterated to
    convergence, and a mask [N] of pixels the model maps back inside its monotonic field
    of view (Newton converged and r^2 < max_radius2). Numpy twin of :func:`unproject_pixels`
    for evaluation and ray casting, where a fixed iteration count is not enough."""
    k = (camera.k1, camera.k2, camera.k3, camera.p1, camera.p2)
    pixels = np.asarray(pixels, dtype=np.float64)
    ud = (pixels[:, 0] - camera.cx) / camera.fx
    vd = (pixels[:, 1] - camera.cy) / camera.fy
    u, v = ud.copy(), vd.copy()
    for _ in range(max_iterations):
        eu, ev = distort_normalized(u, v, *k)
        eu, ev = eu - ud, ev - vd
        if np.all(np.abs(eu) + np.abs(ev) < tol):
            break
        a00, a01, a10, a11 = distortion_jacobian(u, v, *k)
        det = a00 * a11 - a01 * a10
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        du = (a11 * eu - a01 * ev) / det
        dv = (-a10 * eu + a00 * ev) / det
        # Damp huge steps (a diverging pixel must not overflow; it is flagged below).
        step = np.maximum(1.0, np.hypot(du, dv) / 0.5)
        u, v = u - du / step, v - dv / step
    eu, ev = distort_normalized(u, v, *k)
    ok = (np.abs(eu - ud) + np.abs(ev - vd) < max(tol, 1e-8)) & (u * u + v * v < camera.max_radius2())
    ok &= np.isfinite(u) & np.isfinite(v)
    return np.stack([u, v], axis=1), ok

