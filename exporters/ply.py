"""3D Gaussian Splatting PLY (the original 3DGS attribute layout), writer and reader.

Vertex properties, all float32, binary little-endian, in this order::

    x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 f_rest_0 .. f_rest_{3K-1} opacity
    scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3

* ``f_rest`` is channel-major as in 3DGS (``features_rest.transpose(1, 2).flatten(1)``):
  all K higher-order coefficients of R, then those of G, then B; K = (degree + 1)^2 - 1.
* The degree written is 3 by default (K = 15, 45 ``f_rest``) whatever degree was fitted,
  the coefficients above the fitted degree zero: the original 3DGS ``GaussianModel.load_ply``
  asserts exactly ``3 * ((max_sh_degree + 1)^2 - 1)`` of them at its default ``sh_degree=3``,
  and gsplat and the viewers take the degree from the count.
* ``opacity`` is the logit, ``scale_*`` the log standard deviations, ``rot_*`` a unit
  quaternion (w, x, y, z); normals are zero (3DGS writes zeros too).
* Means are in the frame of the Gaussians passed in (the COLMAP world frame for
  ``OUT/gaussians.ply``), so the PLY overlays the COLMAP model.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from colmap_vggtgs.errors import ExportError
from colmap_vggtgs.io.atomic import staging
from colmap_vggtgs.types import Gaussians


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float64).numpy()


def gaussian_ply_attributes(num_rest: int) -> list[str]:
    """Property names for K = ``num_rest`` higher-order SH coefficients per channel."""
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(3 * num_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


PLY_SH_DEGREE = 3  # what the original 3DGS and the viewers read at their defaults


def write_gaussians_ply(path: str | os.PathLike, gaussians_world: Gaussians, sh_degree: int = PLY_SH_DEGREE) -> Path:
    """Write ``gaussians_world`` (N Gaussians) to ``path`` atomically. Returns the path.

    ``sh_degree``: the SH degree of the file (0..3): coefficients the Gaussians do not have are
    zero, those above it are left out. Non-finite Gaussians are dropped (a trainer would crash
    on them).
    """
    if sh_degree not in (0, 1, 2, 3):
        raise ExportError(f"the PLY's SH degree must be 0..3, got {sh_degree!r}")
    from plyfile import PlyData, PlyElement

    g = gaussians_world
    n = len(g)
    means = _np(g.means).reshape(n, 3)
    quats = _np(g.quats).reshape(n, 4)
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    quats = quats / np.where(norm > 1e-12, norm, 1.0)
    quats[norm[:, 0] <= 1e-12] = (1.0, 0.0, 0.0, 0.0)
    rest = _np(g.sh_rest)
    fitted = rest.shape[1] if rest.ndim == 3 else 0
    K = (sh_degree + 1) ** 2 - 1
    padded = np.zeros((n, K, 3))
    padded[:, :min(K, fitted)] = rest.reshape(n, fitted, 3)[:, :K]
    rest = padded.transpose(0, 2, 1).reshape(n, 3 * K)  # channel-major
    cols = [means, np.zeros((n, 3)), _np(g.sh_dc).reshape(n, 3), rest,
            _np(g.opacity_logits).reshape(n, 1), _np(g.log_scales).reshape(n, 3), quats]
    data = np.concatenate(cols, axis=1)
    finite = np.isfinite(data).all(1)
    data = data[finite].astype(np.float32)
    names = gaussian_ply_attributes(K)
    if data.shape[1] != len(names):
        raise ExportError(f"internal error: {data.shape[1]} columns for {len(names)} PLY properties")
    arr = np.empty(len(data), dtype=[(nm, "<f4") for nm in names])
    for i, nm in enumerate(names):
        arr[nm] = data[:, i]
    path = Path(path)
    with staging(path) as tmp:
        PlyData([PlyElement.describe(arr, "vertex")], text=False, byte_order="<").write(str(tmp))
    return path


def read_gaussians_ply(path: str | os.PathLike) -> Gaussians:
    """Read a 3DGS PLY back into Gaussians (float32 tensors; quats wxyz as stored)."""
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"].data
    names = v.dtype.names
    col = lambda *ks: torch.as_tensor(np.stack([v[k] for k in ks], 1).astype(np.float32))  # noqa: E731
    rest_names = sorted((k for k in names if k.startswith("f_rest_")), key=lambda k: int(k[7:]))
    n = len(v)
    if len(rest_names) % 3:
        raise ExportError(f"{path}: {len(rest_names)} f_rest properties is not a multiple of 3")
    K = len(rest_names) // 3
    if K:
        rest = np.stack([v[k] for k in rest_names], 1).astype(np.float32).reshape(n, 3, K).transpose(0, 2, 1)
    else:
        rest = np.zeros((n, 0, 3), np.float32)
    return Gaussians(
        means=col("x", "y", "z"), quats=col("rot_0", "rot_1", "rot_2", "rot_3"),
        log_scales=col("scale_0", "scale_1", "scale_2"),
        opacity_logits=torch.as_tensor(np.asarray(v["opacity"], dtype=np.float32)),
        sh_dc=col("f_dc_0", "f_dc_1", "f_dc_2"), sh_rest=torch.as_tensor(np.ascontiguousarray(rest)))
