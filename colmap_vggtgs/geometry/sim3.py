"""Sim(3) transforms (numpy, float64) and Umeyama alignment."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Sim3:
    """x_b = s R x_a + t for a transform named ``b_from_a``."""

    s: float = 1.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.s = float(self.s)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)

    @classmethod
    def identity(cls) -> "Sim3":
        return cls()

    @classmethod
    def from_matrix(cls, M: np.ndarray) -> "Sim3":
        M = np.asarray(M, dtype=np.float64)
        sR = M[:3, :3]
        s = np.cbrt(np.linalg.det(sR))
        return cls(s, sR / s, M[:3, 3])

    def matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.s * self.R
        M[:3, 3] = self.t
        return M

    def inverse(self) -> "Sim3":
        Rinv = self.R.T
        return Sim3(1.0 / self.s, Rinv, -(Rinv @ self.t) / self.s)

    def __matmul__(self, other: "Sim3") -> "Sim3":
        return Sim3(self.s * other.s, self.R @ other.R, self.s * (self.R @ other.t) + self.t)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Transform points [..., 3]."""
        # a contiguous R^T: NumPy's matmul with a transposed 3x3 view is 4x slower on [N, 3]
        return self.s * (np.asarray(x) @ np.ascontiguousarray(self.R.T)) + self.t

    def apply_cov(self, cov: np.ndarray) -> np.ndarray:
        """Transform covariances [..., 3, 3]: s^2 R S R^T."""
        return self.s ** 2 * (self.R @ cov @ self.R.T)

    def transform_cam_from_world(self, cam_from_local: np.ndarray) -> np.ndarray:
        """Given a camera pose in frame a (``cam_from_a``, [..., 4, 4] rigid), return its
        rigid pose in frame b for this ``b_from_a``: the camera keeps its rotation and
        its centre moves; translation is rescaled by s."""
        T = np.array(cam_from_local, dtype=np.float64, copy=True)
        R_ca = T[..., :3, :3]
        t_ca = T[..., :3, 3]
        R_cb = R_ca @ self.R.T
        # centre_a = -R_ca^T t_ca ; centre_b = s R centre_a + t
        center_a = -np.einsum("...ji,...j->...i", R_ca, t_ca)
        center_b = self.apply(center_a)
        out = np.zeros_like(T)
        out[..., :3, :3] = R_cb
        out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_cb, center_b)
        out[..., 3, 3] = 1
        return out

    def to_dict(self) -> dict:
        return {"s": self.s, "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Sim3":
        return cls(d["s"], np.array(d["R"]), np.array(d["t"]))


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares ``dst_from_src`` with dst ~ s R src + t (Umeyama 1991).

    ``src``, ``dst``: [N, 3] corresponding points, N >= 3.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"expected two [N, 3] arrays of equal shape, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"umeyama needs at least 3 correspondences, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    if with_scale:
        var_s = (xs ** 2).sum() / len(src)
        s = float(np.trace(np.diag(D) @ S) / var_s) if var_s > 0 else 1.0
    else:
        s = 1.0
    t = mu_d - s * R @ mu_s
    return Sim3(s, R, t)
