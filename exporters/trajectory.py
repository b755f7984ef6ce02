"""TUM trajectories of the run: ``OUT/trajectory.tum`` (every frame) and ``OUT/keyframes.tum``.

Lines ``t tx ty tz qx qy qz qw`` with the camera-to-world pose (``world_from_cam``), as
evo reads them (``evo_ape tum groundtruth.txt OUT/trajectory.tum -as``). Timestamps are
``Frame.timestamp``. Formatting is the foundation engineer's
:func:`colmap_vggtgs.io.tum.write_tum`; this module adds the pose inversion and atomic writes.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from colmap_vggtgs.errors import ExportError
from colmap_vggtgs.io.atomic import staging
from colmap_vggtgs.io.tum import write_tum
from colmap_vggtgs.types import Frame


def world_from_cam(cam_from_world: np.ndarray) -> np.ndarray:
    """Invert rigid poses [..., 4, 4]."""
    T = np.asarray(cam_from_world, dtype=np.float64)
    R = T[..., :3, :3]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def write_trajectory_tum(path: str | os.PathLike, frames: Sequence[Frame], cam_from_world: np.ndarray) -> Path:
    """Write ``cam_from_world`` [N, 4, 4] (world frame) of ``frames`` [N] as TUM, atomically."""
    T = np.asarray(cam_from_world, dtype=np.float64)
    if T.shape != (len(frames), 4, 4):
        raise ExportError(f"cam_from_world must be [{len(frames)}, 4, 4], got {T.shape}")
    path = Path(path)
    with staging(path) as tmp:
        write_tum(tmp, [f.timestamp for f in frames], world_from_cam(T))
    return path


def write_trajectories(out_dir: str | os.PathLike, frames: Sequence[Frame], cam_from_world: np.ndarray,
                       keyframe_indices: Optional[Sequence[int]] = None) -> tuple[Path, Optional[Path]]:
    """``OUT/trajectory.tum`` for all frames and ``OUT/keyframes.tum`` for ``keyframe_indices``."""
    out_dir = Path(out_dir)
    T = np.asarray(cam_from_world, dtype=np.float64)
    traj = write_trajectory_tum(out_dir / "trajectory.tum", frames, T)
    kf = None
    if keyframe_indices is not None:
        idx = [int(i) for i in keyframe_indices]
        kf = write_trajectory_tum(out_dir / "keyframes.tum", [frames[i] for i in idx], T[idx])
    return traj, kf
